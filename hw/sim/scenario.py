"""Scenarios of the simulated cell: TOML data, seeded, with ground truth.

A scenario file has the tables ``[camera]``, ``[belt]``, ``[tof]`` and
``[stream]`` (all optional, every field has a default documented on the
dataclasses below) and top-level ``name``, ``description``, ``fps`` and
``duration_s``. Objects come from ``[[stream.objects]]`` (explicit) and/or
``[stream.random]`` (generated from the seed). An unknown key is an error that
names the file and the key, so a typo never silently falls back to a default.

World frame = belt frame: x downstream along the belt, y across (to the left
looking downstream), z up from the belt surface; y = 0 on the belt centreline,
x = 0 below the camera centre. An object's reference point is the centre of its
footprint (of its axis-aligned extent before yaw) on the belt; its centre moves
as ``x(t) = spawn_x_m + speed_m_s * (t - t_enter_s)``.
"""

from __future__ import annotations

import dataclasses
import itertools
import re
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tofcell.hw.errors import ConfigError
from tofcell.hw.files import read_text
from tofcell.hw.intrinsics import Intrinsics
from tofcell.hw.settings import from_mapping
from tofcell.hw.sim.shapes import (
    TOOL_SHAPES,
    Shape,
    box_shape,
    extent_along,
    rot_x,
    rot_y,
    rot_z,
    tool_shape,
)


@dataclass(frozen=True)
class CameraConfig:
    """The simulated camera. Lengths in metres, angles in degrees."""

    width: int = 640
    height: int = 480
    fx: float = 525.0
    fy: float = 525.0
    cx: float = 319.5
    cy: float = 239.5
    distortion: tuple[float, ...] = (-0.12, 0.03, 0.0005, -0.0003, 0.0)
    #: camera centre in the world (belt) frame
    position_m: tuple[float, ...] = (0.0, 0.01, 1.0)
    #: rotations about the camera's own x, y, z axes applied to a camera looking
    #: straight down with image columns (u) running downstream
    tilt_deg: tuple[float, ...] = (3.0, -2.0, 2.0)

    def intrinsics(self) -> Intrinsics:
        d = tuple(float(x) for x in self.distortion)
        return Intrinsics(
            self.width,
            self.height,
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            (d[0], d[1], d[2], d[3], d[4]),
        )

    def world_from_camera(self) -> NDArray[np.float64]:
        """4x4 pose of the camera in the world (belt) frame."""
        base = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # columns: cam axes
        rx, ry, rz = self.tilt_deg
        R = base @ rot_x(rx) @ rot_y(ry) @ rot_z(rz)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = self.position_m
        return T


@dataclass(frozen=True)
class BeltConfig:
    """Belt, side rails and floor. Lengths in metres."""

    width_m: float = 0.60
    speed_m_s: float = 0.25
    reflectivity: float = 0.35
    #: the belt surface dips by this much on its centreline (parabolic across y)
    sag_mm: float = 0.5
    rail_height_m: float = 0.06
    rail_width_m: float = 0.04
    #: gap between the belt's edge and the rail's inner face (the floor shows through it)
    rail_gap_m: float = 0.0
    rail_reflectivity: float = 0.6
    #: floor below the belt surface
    floor_depth_m: float = 0.80
    floor_reflectivity: float = 0.25


@dataclass(frozen=True)
class TofConfig:
    """Sensor model.

    Amplitude (counts) of a surface of reflectivity ``rho`` at range ``r`` (m),
    incidence ``theta`` and angle ``alpha`` off the optical axis:
    ``A = amplitude_1m * rho * cos(theta) * cos(alpha)**illumination_falloff / r**2``.
    Range noise (1 sigma): ``sigma_1m_mm * (A_ref / A) ** noise_exponent`` where
    ``A_ref = amplitude_1m * reference_reflectivity`` is the amplitude of the
    reference target at 1 m, normal incidence, on the axis — so at 1 m on such a
    target the noise is exactly ``sigma_1m_mm``; it grows with distance and falls
    with reflectivity. Pixels with ``A < amplitude_min`` are invalid (NaN).
    """

    sigma_1m_mm: float = 1.0
    reference_reflectivity: float = 1.0
    noise_exponent: float = 0.5
    amplitude_1m: float = 2000.0
    amplitude_min: float = 40.0
    illumination_falloff: float = 3.0
    #: probability that a pixel at a depth edge returns a mix of both surfaces
    flying_pixel_share: float = 0.5
    #: range jump to a 4-neighbour that makes a pixel a depth-edge pixel
    depth_edge_m: float = 0.02
    #: multipath: extra range on the belt at the foot of a 0.1 m tall surface of
    #: reflectivity 0.5, decaying with distance as exp(-d / multipath_length_m)
    multipath_mm: float = 1.5
    multipath_length_m: float = 0.06
    #: periodic ("wiggling") range error: wiggle_mm * sin(2 pi r / wiggle_period_m)
    wiggle_mm: float = 0.3
    wiggle_period_m: float = 0.75
    max_range_m: float = 4.0


@dataclass(frozen=True)
class ObjectSpec:
    """One object on the belt (explicit or generated)."""

    kind: str = "box"
    pose: str = ""
    #: box full extents (length, width, height); ignored for tool shapes
    size_m: tuple[float, ...] = (0.30, 0.20, 0.15)
    yaw_deg: float = 0.0
    y_m: float = 0.0
    #: time at which the reference point crosses ``spawn_x_m``
    t_enter_s: float = 0.0
    reflectivity: float = 0.5
    #: member of the tool shape's family (its seed; -1 = the nominal shape)
    variant: int = -1
    #: how far that member's sizes vary from the nominal (0.15 = +-15 %; walls 1.5 times that)
    variation: float = 0.15


@dataclass(frozen=True)
class RandomStream:
    """Objects generated from the seed, one after the other along the belt."""

    count: int = 10
    kinds: tuple[str, ...] = ("box",)
    gap_m: tuple[float, ...] = (0.15, 0.35)
    box_length_m: tuple[float, ...] = (0.12, 0.40)
    box_width_m: tuple[float, ...] = (0.08, 0.28)
    box_height_m: tuple[float, ...] = (0.03, 0.25)
    #: share of box groups that are two boxes touching side by side, heights >= 20 mm apart
    touching_share: float = 0.0
    #: share of box groups that are two boxes touching side by side, heights <= 3 mm apart
    similar_share: float = 0.0
    #: share of boxes that are dark (reflectivity 0.05 .. 0.10)
    dark_share: float = 0.1
    reflectivity: tuple[float, ...] = (0.2, 0.8)
    #: tool shapes are drawn from their families with sizes within 1 +- this (0 = nominal)
    shape_variation: float = 0.0


@dataclass(frozen=True)
class StreamConfig:
    #: seconds of empty belt at the start (for calibration)
    empty_s: float = 2.0
    #: x where objects enter (upstream of the view) and leave (downstream)
    spawn_x_m: float = -1.0
    exit_x_m: float = 1.0
    objects: tuple[ObjectSpec, ...] = ()
    random: RandomStream | None = None


@dataclass(frozen=True)
class Scenario:
    name: str = "default"
    description: str = ""
    fps: float = 30.0
    duration_s: float = 30.0
    camera: CameraConfig = field(default_factory=CameraConfig)
    belt: BeltConfig = field(default_factory=BeltConfig)
    tof: TofConfig = field(default_factory=TofConfig)
    stream: StreamConfig = field(default_factory=StreamConfig)
    source: str = "<defaults>"

    @property
    def n_frames(self) -> int:
        return round(self.duration_s * self.fps)


# ----------------------------------------------------------------------------------------
# TOML loading (the one loader of settings: tofcell.hw.settings.from_mapping)


def load_scenario(name_or_path: str) -> Scenario:
    """Load a scenario by name (a file shipped in ``hw/sim/scenarios/``), by path, or
    a random cell ``random-N`` / ``random-N-320`` (:mod:`tofcell.hw.sim.random_cell`)."""
    m = re.fullmatch(r"random-(\d+)(?:-(640|320))?", name_or_path)
    if m:
        from tofcell.hw.sim.random_cell import random_cell  # it builds on this module

        return random_cell(int(m.group(1)), int(m.group(2) or 640))
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ConfigError(f"scenario file {path} does not exist")
        text, source = read_text(path, "the scenario"), str(path)
    else:
        res = resources.files("tofcell.hw.sim") / "scenarios" / f"{name_or_path}.toml"
        if not res.is_file():
            raise ConfigError(
                f"unknown scenario {name_or_path!r} (shipped: {', '.join(list_scenarios())})"
            )
        text, source = res.read_text(encoding="utf-8"), f"scenarios/{name_or_path}.toml"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: {e}") from None
    if "source" in data:
        raise ConfigError(f"{source}: unknown key 'source' (set by the loader)")
    scenario = from_mapping(Scenario, data, source)
    scenario = dataclasses.replace(scenario, source=source)
    validate(scenario)
    return scenario


def scaled(s: Scenario, factor: int) -> Scenario:
    """The same cell seen by the camera at 1/``factor`` of the resolution (same field
    of view: focal lengths divided, the principal point moved with the pixel grid)."""
    c = s.camera
    cam = dataclasses.replace(
        c,
        width=c.width // factor,
        height=c.height // factor,
        fx=c.fx / factor,
        fy=c.fy / factor,
        cx=(c.cx + 0.5) / factor - 0.5,
        cy=(c.cy + 0.5) / factor - 0.5,
    )
    return dataclasses.replace(s, camera=cam)


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped with tofcell."""
    folder = resources.files("tofcell.hw.sim") / "scenarios"
    return sorted(
        p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml")
    )


def validate(s: Scenario) -> None:
    """Physical sanity checks; errors name the scenario file and field."""
    where = s.source
    if not s.fps > 0:
        raise ConfigError(f"{where}: fps must be > 0")
    if len(s.camera.distortion) != 5:
        raise ConfigError(f"{where}: camera.distortion needs 5 coefficients")
    if len(s.camera.position_m) != 3 or len(s.camera.tilt_deg) != 3:
        raise ConfigError(f"{where}: camera.position_m and camera.tilt_deg need 3 numbers")
    if s.camera.position_m[2] <= s.belt.rail_height_m:
        raise ConfigError(f"{where}: camera.position_m z must be above the rails")
    if not s.belt.width_m > 0:
        raise ConfigError(f"{where}: belt.width_m must be > 0")
    for name in ("reflectivity", "rail_reflectivity", "floor_reflectivity"):
        if not 0 < getattr(s.belt, name) <= 1:
            raise ConfigError(f"{where}: belt.{name} must be in (0, 1]")
    if s.tof.sigma_1m_mm < 0 or s.tof.amplitude_1m <= 0:
        raise ConfigError(f"{where}: tof.sigma_1m_mm must be >= 0 and tof.amplitude_1m > 0")
    for i, o in enumerate(s.stream.objects):
        if o.kind != "box" and o.kind not in TOOL_SHAPES:
            raise ConfigError(
                f"{where}: stream.objects[{i}].kind {o.kind!r} unknown "
                f"(box or {', '.join(TOOL_SHAPES)})"
            )
        if o.kind == "box" and (len(o.size_m) != 3 or min(o.size_m) <= 0):
            raise ConfigError(f"{where}: stream.objects[{i}].size_m needs 3 positive numbers")
    if s.stream.random is not None:
        for k in s.stream.random.kinds:
            if k != "box" and k not in TOOL_SHAPES:
                raise ConfigError(f"{where}: stream.random.kinds has unknown kind {k!r}")


# ----------------------------------------------------------------------------------------
# Placed objects


@dataclass(frozen=True)
class PlacedObject:
    """An object resolved for rendering and ground truth.

    Primitive arrays are in the world orientation (pose and yaw applied), offsets
    relative to the object's reference point on the belt surface.
    """

    id: int
    kind: str
    pose: str
    yaw_deg: float
    y_m: float
    t_enter_s: float
    reflectivity: float
    #: (length, width, height): extents of the posed shape along its own x, y and z
    size_m: tuple[float, float, float]
    prim_kind: NDArray[np.int64]
    prim_R: NDArray[np.float64]  # (n, 3, 3) world_from_primitive
    prim_offset: NDArray[np.float64]  # (n, 3) from the reference point
    prim_params: NDArray[np.float64]  # (n, 3)
    prim_box_centre: NDArray[np.float64]  # (n, 3) bounding box centre, primitive frame
    prim_box_half: NDArray[np.float64]  # (n, 3) bounding box half extents
    #: objects placed together (a touching pair) share a group number; -1 = alone
    group: int = -1
    #: for a touching pair: "step" (heights >= 20 mm apart) or "similar" (<= 3 mm)
    touching: str = ""
    #: member of the tool shape's family (-1 = the nominal shape)
    variant: int = -1

    @property
    def is_box(self) -> bool:
        return self.kind == "box"

    def x_at(self, t_s: float, spawn_x_m: float, speed_m_s: float) -> float:
        return spawn_x_m + speed_m_s * (t_s - self.t_enter_s)

    def truth(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "kind": self.kind,
            "pose": self.pose,
            "is_box": self.is_box,
            "size_m": list(self.size_m),
            "yaw_deg": self.yaw_deg,
            "y_m": self.y_m,
            "t_enter_s": self.t_enter_s,
            "reflectivity": self.reflectivity,
            "group": self.group,
            "touching": self.touching,
            "variant": self.variant,
        }


def place(spec: ObjectSpec, obj_id: int) -> PlacedObject:
    """Pose, set down and yaw one object."""
    if spec.kind == "box":
        L, W, H = (float(v) for v in spec.size_m)
        shape: Shape = box_shape(L, W, H)
        pose = "flat"
    else:
        shape = tool_shape(spec.kind, spec.variant, spec.variation)
        pose = spec.pose or next(iter(shape.poses))
    R_pose = shape.pose_rotation(pose)
    kinds, Rs, centres, params, boxes = [], [], [], [], []
    for p in shape.primitives:
        kinds.append(p.kind)
        Rs.append(R_pose @ p.R)
        centres.append(R_pose @ np.asarray(p.centre, dtype=np.float64))
        params.append(p.params())
        boxes.append(p.local_box())
    lo = np.empty(3)
    hi = np.empty(3)
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = 1.0
        hi[axis] = max(
            c[axis] + extent_along(k, pr, R, e)
            for k, pr, R, c in zip(kinds, params, Rs, centres, strict=True)
        )
        lo[axis] = min(
            c[axis] - extent_along(k, pr, R, -e)
            for k, pr, R, c in zip(kinds, params, Rs, centres, strict=True)
        )
    ref = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    R_yaw = rot_z(spec.yaw_deg)
    prim_R = np.stack([R_yaw @ R for R in Rs])
    prim_offset = np.stack([R_yaw @ (c - ref) for c in centres])
    size = hi - lo
    return PlacedObject(
        id=obj_id,
        kind=spec.kind,
        pose=pose,
        yaw_deg=float(spec.yaw_deg),
        y_m=float(spec.y_m),
        t_enter_s=float(spec.t_enter_s),
        reflectivity=float(spec.reflectivity),
        size_m=(float(size[0]), float(size[1]), float(size[2])),
        prim_kind=np.asarray(kinds, dtype=np.int64),
        prim_R=prim_R,
        prim_offset=prim_offset,
        prim_params=np.asarray(params, dtype=np.float64),
        prim_box_centre=np.asarray([b[0] for b in boxes], dtype=np.float64),
        prim_box_half=np.asarray([b[1] for b in boxes], dtype=np.float64),
        variant=int(spec.variant) if spec.kind != "box" else -1,
    )


def _half_width_y(size_xy: tuple[float, float], yaw_deg: float) -> tuple[float, float]:
    """Half extents (along x, along y) of a yawed rectangle footprint."""
    L, W = size_xy
    c, s = abs(np.cos(np.radians(yaw_deg))), abs(np.sin(np.radians(yaw_deg)))
    return (0.5 * (L * c + W * s), 0.5 * (L * s + W * c))


def generate_objects(s: Scenario, seed: int) -> list[PlacedObject]:
    """All objects of the scenario: explicit ones, then the seeded random stream (its
    ``count`` groups)."""
    objects = [place(spec, i) for i, spec in enumerate(s.stream.objects)]
    r = s.stream.random
    if r is None or r.count <= 0:
        return objects
    for group in itertools.islice(random_groups(s, seed, len(objects)), r.count):
        objects += group
    return objects


def random_groups(s: Scenario, seed: int, first_id: int = 0) -> Iterator[list[PlacedObject]]:
    """The seeded random stream without end, one group (an object, or a touching pair)
    at a time, in the order they come along the belt (``t_enter_s`` increasing);
    object ids from ``first_id``. The first ``count`` groups are the scenario's random
    objects; a live simulated cell takes more (:class:`~tofcell.hw.sim.cell.SimCell`,
    ``endless``). Same (scenario, seed): the same stream."""
    r = s.stream.random
    assert r is not None
    rng = np.random.default_rng(seed)
    v = s.belt.speed_m_s
    half_belt = s.belt.width_m / 2 - 0.02
    cursor = 0.0
    n_groups = 0
    pair_kind = ""
    next_id = first_id
    while True:
        n_groups += 1
        kind = str(rng.choice(list(r.kinds)))
        specs: list[tuple[ObjectSpec, float]] = []  # (spec without t, offset along x)
        if kind == "box":
            u = rng.random()
            refl = _reflectivity(rng, r)
            if u < r.touching_share + r.similar_share:
                similar = u >= r.touching_share
                pair_kind = "similar" if similar else "step"
                yaw = float(rng.uniform(-20, 20))
                la, lb = _u(rng, r.box_length_m), _u(rng, r.box_length_m)
                wb_max = min(r.box_width_m[1], 0.24)
                wa = float(rng.uniform(r.box_width_m[0], wb_max))
                wb = float(rng.uniform(r.box_width_m[0], wb_max))
                ha = float(rng.uniform(r.box_height_m[0] + 0.02, r.box_height_m[1]))
                if similar:
                    hb = ha + float(rng.uniform(-0.003, 0.003))
                else:
                    step = float(rng.uniform(0.02, 0.10))
                    hb = ha - step if ha - step >= r.box_height_m[0] else ha + step
                la, lb = max(la, wa), max(lb, wb)
                R = rot_z(yaw)[:2, :2]
                off_a = R @ np.array([0.0, wa / 2])
                off_b = R @ np.array([0.0, -wb / 2])
                hx = max(_half_width_y((la, wa), yaw)[0], _half_width_y((lb, wb), yaw)[0]) + 0.05
                span_y = (wa + wb) / 2 + 0.05
                y0 = float(rng.uniform(-max(0.0, half_belt - span_y), max(0.0, half_belt - span_y)))
                specs.append(
                    (ObjectSpec("box", "", (la, wa, ha), yaw, y0 + off_a[1], 0, refl), off_a[0])
                )
                specs.append(
                    (
                        ObjectSpec(
                            "box", "", (lb, wb, hb), yaw, y0 + off_b[1], 0, _reflectivity(rng, r)
                        ),
                        off_b[0],
                    )
                )
            else:
                L, W = sorted(
                    (float(_u(rng, r.box_length_m)), float(_u(rng, r.box_width_m))),
                    reverse=True,
                )
                H = float(_u(rng, r.box_height_m))
                yaw = float(rng.uniform(-90, 90))
                hx, hy = _half_width_y((L, W), yaw)
                lim = max(0.0, half_belt - hy)
                specs.append(
                    (
                        ObjectSpec(
                            "box", "", (L, W, H), yaw, float(rng.uniform(-lim, lim)), 0, refl
                        ),
                        0.0,
                    )
                )
        else:
            variant = int(rng.integers(0, 2**31)) if r.shape_variation > 0 else -1
            shape = TOOL_SHAPES[kind]
            pose = str(rng.choice(sorted(shape.poses)))
            yaw = float(rng.uniform(0, 360))
            probe = place(
                ObjectSpec(kind, pose, (0, 0, 0), yaw, 0, 0, 0.5, variant, r.shape_variation), 0
            )
            hx, hy = _half_width_y(probe.size_m[:2], yaw)
            lim = max(0.0, half_belt - hy)
            specs.append(
                (
                    ObjectSpec(
                        kind,
                        pose,
                        (0, 0, 0),
                        yaw,
                        float(rng.uniform(-lim, lim)),
                        0,
                        float(rng.uniform(0.3, 0.7)),
                        variant,
                        r.shape_variation,
                    ),
                    0.0,
                )
            )
        gap = float(_u(rng, r.gap_m))
        cursor += gap + hx
        group: list[PlacedObject] = []
        for spec, dx in specs:
            s_m = cursor - dx
            t_enter = s.stream.empty_s + s_m / v
            placed = place(dataclasses.replace(spec, t_enter_s=t_enter), next_id)
            next_id += 1
            if len(specs) == 2:
                placed = dataclasses.replace(placed, group=n_groups, touching=pair_kind)
            group.append(placed)
        cursor += hx
        yield group


def _u(rng: np.random.Generator, bounds: tuple[float, ...]) -> float:
    """Uniform sample in ``bounds = (low, high)``."""
    return float(rng.uniform(bounds[0], bounds[1]))


def _reflectivity(rng: np.random.Generator, r: RandomStream) -> float:
    if rng.random() < r.dark_share:
        return float(rng.uniform(0.05, 0.10))
    return float(_u(rng, r.reflectivity))
