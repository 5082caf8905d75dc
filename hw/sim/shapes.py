"""Solid shapes of the simulated cell, built from three primitives.

Every shape is a union of closed primitives (oriented box, finite cylinder,
hemispherical shell) in a shape frame with z up. A *pose* rotates the shape
before it is set down on the belt (lowest point at z = 0); a yaw turns it about
the belt normal. All lengths in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tofcell.hw.errors import ConfigError

BOX, CYLINDER, HEMISHELL = 0, 1, 2

Mat3 = NDArray[np.float64]
Vec3 = NDArray[np.float64]


def rot_x(deg: float) -> Mat3:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(deg: float) -> Mat3:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(deg: float) -> Mat3:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Primitive:
    """One closed solid in its shape's frame.

    kind BOX: ``size`` = full extents (x, y, z). CYLINDER: ``size`` = (radius,
    length, 0), axis along local z. HEMISHELL: ``size`` = (outer radius, inner
    radius, 0), the half z >= 0 of a spherical shell, open at z = 0 (inner 0 = solid).
    """

    kind: int
    size: tuple[float, float, float]
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: tuple[tuple[float, ...], ...] = ((1, 0, 0), (0, 1, 0), (0, 0, 1))

    @property
    def R(self) -> Mat3:
        return np.asarray(self.rotation, dtype=np.float64)

    def params(self) -> tuple[float, float, float]:
        """Kernel parameters: box half extents, (r, half length, 0), (r_out, r_in, 0)."""
        if self.kind == BOX:
            return (self.size[0] / 2, self.size[1] / 2, self.size[2] / 2)
        if self.kind == CYLINDER:
            return (self.size[0], self.size[1] / 2, 0.0)
        return (self.size[0], self.size[1], 0.0)

    def local_box(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Bounding box in the primitive's own frame: (centre, half extents)."""
        a, b, c = self.params()
        if self.kind == BOX:
            return (0.0, 0.0, 0.0), (a, b, c)
        if self.kind == CYLINDER:
            return (0.0, 0.0, 0.0), (a, a, b)
        return (0.0, 0.0, a / 2), (a, a, a / 2)


def extent_along(kind: int, params: tuple[float, float, float], R: Mat3, e: Vec3) -> float:
    """Largest ``e . (p - centre)`` over a primitive of world rotation ``R`` (exact)."""
    a, b, _ = params
    local = R.T @ e  # e in primitive coordinates
    if kind == BOX:
        return float(np.abs(local) @ np.asarray(params))
    if kind == CYLINDER:
        az = local[2]
        return float(abs(az) * b + a * np.sqrt(max(0.0, 1.0 - az * az)))
    if local[2] >= 0.0:
        return float(a)
    return float(a * np.sqrt(max(0.0, 1.0 - local[2] ** 2)))


def _box(size: tuple[float, float, float], centre: tuple[float, float, float]) -> Primitive:
    return Primitive(BOX, size, centre)


def _cyl_x(radius: float, length: float, centre: tuple[float, float, float]) -> Primitive:
    """Cylinder with its axis along the shape's x."""
    R = rot_y(90.0)
    return Primitive(CYLINDER, (radius, length, 0.0), centre, tuple(map(tuple, R)))


@dataclass(frozen=True)
class Shape:
    """A named solid with its stable poses (rotations applied before setting down)."""

    name: str
    primitives: tuple[Primitive, ...]
    poses: dict[str, tuple[float, float, float]]  # pose name -> (rx, ry, rz) degrees
    description: str = ""

    def pose_rotation(self, pose: str) -> Mat3:
        if pose not in self.poses:
            raise ConfigError(
                f"shape {self.name!r}: unknown pose {pose!r} (known: {sorted(self.poses)})"
            )
        rx, ry, rz = self.poses[pose]
        return rot_z(rz) @ rot_y(ry) @ rot_x(rx)


def _u_channel() -> Shape:
    L, W, Hw, t, tb = 0.40, 0.10, 0.06, 0.015, 0.015
    return Shape(
        "u_channel",
        (
            _box((L, W, tb), (0.0, 0.0, tb / 2)),
            _box((L, t, Hw), (0.0, W / 2 - t / 2, Hw / 2)),
            _box((L, t, Hw), (0.0, -(W / 2 - t / 2), Hw / 2)),
        ),
        {"open_up": (0, 0, 0), "open_down": (180, 0, 0), "on_side": (90, 0, 0)},
        "U-channel 400x100x60 mm, 15 mm walls, 15 mm base",
    )


def _rod_washers() -> Shape:
    return Shape(
        "rod_washers",
        (
            _cyl_x(0.010, 0.45, (0.0, 0.0, 0.0)),
            _cyl_x(0.030, 0.005, (0.20, 0.0, 0.0)),
            _cyl_x(0.030, 0.005, (-0.20, 0.0, 0.0)),
        ),
        {"lying": (0, 0, 0), "flipped": (180, 0, 0)},
        "20 mm rod 450 mm long with two 60 mm washers 400 mm apart (rod held off the belt)",
    )


def _plate() -> Shape:
    return Shape(
        "plate",
        (_box((0.30, 0.20, 0.006), (0.0, 0.0, 0.003)),),
        {"flat": (0, 0, 0), "flipped": (180, 0, 0)},
        "flat plate 300x200x6 mm",
    )


def _helmet() -> Shape:
    return Shape(
        "helmet",
        (
            Primitive(HEMISHELL, (0.11, 0.10, 0.0), (0.0, 0.0, 0.0)),
            _box((0.06, 0.16, 0.006), (0.12, 0.0, 0.003)),
        ),
        {"upright": (0, 0, 0), "upside_down": (180, 0, 0), "on_side": (90, 0, 0)},
        "hard hat: 110 mm hemispherical shell (10 mm wall) with a 60 mm visor",
    )


def _extrusion() -> Shape:
    L, B, H, tf, tw = 0.50, 0.08, 0.08, 0.010, 0.008
    return Shape(
        "extrusion",
        (
            _box((L, B, tf), (0.0, 0.0, tf / 2)),
            _box((L, B, tf), (0.0, 0.0, H - tf / 2)),
            _box((L, tw, H - 2 * tf), (0.0, 0.0, H / 2)),
        ),
        {"upright": (0, 0, 0), "on_side": (90, 0, 0)},
        "I-profile extrusion 500 mm, 80x80 mm, 10 mm flanges, 8 mm web",
    )


def _formwork_panel() -> Shape:
    L, W, t, rib_w, rib_h = 0.35, 0.25, 0.008, 0.02, 0.03
    return Shape(
        "formwork_panel",
        (
            _box((L, W, t), (0.0, 0.0, rib_h + t / 2)),
            _box((L, rib_w, rib_h), (0.0, W / 2 - rib_w / 2, rib_h / 2)),
            _box((L, rib_w, rib_h), (0.0, -(W / 2 - rib_w / 2), rib_h / 2)),
            _box((rib_w, W - 2 * rib_w, rib_h), (0.0, 0.0, rib_h / 2)),
        ),
        {"face_up": (0, 0, 0), "face_down": (180, 0, 0)},
        "formwork panel 350x250 mm, 8 mm face on 30 mm ribs (edge ribs and a cross rib)",
    )


def _angle_bracket() -> Shape:
    L, leg, t = 0.25, 0.06, 0.008
    return Shape(
        "angle_bracket",
        (
            _box((L, leg, t), (0.0, 0.0, t / 2)),
            _box((L, t, leg), (0.0, leg / 2 - t / 2, leg / 2)),
        ),
        {"leg_down": (0, 0, 0), "apex_up": (135, 0, 0), "leg_up_flipped": (0, 180, 0)},
        "L-angle 250 mm, 60 mm legs, 8 mm thick",
    )


def _pipe() -> Shape:
    return Shape(
        "pipe",
        (_cyl_x(0.045, 0.35, (0.0, 0.0, 0.0)),),
        {"lying": (0, 0, 0)},
        "pipe 90 mm in diameter, 350 mm long",
    )


def _bowl() -> Shape:
    return Shape(
        "bowl",
        (Primitive(HEMISHELL, (0.15, 0.14, 0.0), (0.0, 0.0, 0.0)),),
        {"upside_down": (0, 0, 0), "upright": (180, 0, 0)},
        "mixing bowl: 150 mm hemispherical shell, 10 mm wall",
    )


def _t_bar() -> Shape:
    L, B, H, t = 0.30, 0.10, 0.10, 0.012
    return Shape(
        "t_bar",
        (
            _box((L, B, t), (0.0, 0.0, H - t / 2)),
            _box((L, t, H - t), (0.0, 0.0, (H - t) / 2)),
        ),
        {"flange_down": (180, 0, 0), "on_side": (90, 0, 0)},
        "T-bar 300 mm, 100 mm flange and stem, 12 mm thick",
    )


def box_shape(length: float, width: float, height: float) -> Shape:
    """A cuboid carton of the given full extents."""
    return Shape(
        "box", (_box((length, width, height), (0.0, 0.0, height / 2)),), {"flat": (0, 0, 0)}, "box"
    )


#: Tool shapes by class name (the box is parametric: see :func:`box_shape`).
TOOL_SHAPES: dict[str, Shape] = {
    s.name: s
    for s in (
        _u_channel(),
        _rod_washers(),
        _plate(),
        _helmet(),
        _extrusion(),
        _formwork_panel(),
        _angle_bracket(),
        _pipe(),
        _bowl(),
        _t_bar(),
    )
}

#: The tool classes of the default model (the paper's set of six and the angle); the
#: other shapes stay unseen in training: they measure how often a shape the model was
#: never taught is reported as unknown.
TRAINED_TOOLS: tuple[str, ...] = (
    "u_channel",
    "rod_washers",
    "plate",
    "helmet",
    "extrusion",
    "formwork_panel",
    "angle_bracket",
)
