"""Random cells: a different conveyor cell per seed, to test what was not tuned on.

The fixed cells of ``hw/sim/scenarios/`` are one camera pose, one belt, one noise
level; a pipeline can fit them without anyone noticing. :func:`random_cell` draws a
whole cell from a seed within the ranges below (:data:`RANGES`): the camera's
mounting height, tilt along and across the belt and roll; the belt's width, sag,
speed and reflectivity (the belt not centred in the image); side guides 0-120 mm
high, standing off the belt edge by up to 30 mm; the floor or machine frame beyond;
the lens (field of view chosen so the belt and its guides fit, distortion, principal
point); the sensor (depth noise 1-8 mm at 1 m on a 35 % belt, drawn log-uniformly,
wiggling, mixed pixels, multipath, illumination fall-off). A cell is drawn again
(from the same generator, so still deterministic) until the belt and both guides
are in the image at the height of the guides' tops with a margin.

``load_scenario("random-17")`` is cell 17 at 640x480 with the default mixed stream,
``"random-17-320"`` the same cell at 320x240 (:func:`~tofcell.hw.sim.scenario.scaled`),
so a cell that fails a benchmark can be replayed as ``sim://random-17-320?kinds=box``.
Seeds 0-999 are development cells (constants may be chosen on them); the robustness
benchmark scores held-out cells from :data:`HELD_OUT_FIRST` on.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from tofcell.hw.errors import ConfigError
from tofcell.hw.sim.scenario import (
    BeltConfig,
    CameraConfig,
    RandomStream,
    Scenario,
    StreamConfig,
    TofConfig,
    scaled,
    validate,
)
from tofcell.hw.sim.shapes import TRAINED_TOOLS

#: cells with a seed from here on are held out: no constant is chosen on them
HELD_OUT_FIRST = 1000

#: the ranges cells are drawn from (uniform unless said): name -> (low, high)
RANGES: dict[str, tuple[float, float]] = {
    "camera_height_m": (0.8, 1.6),
    "tilt_along_deg": (-20.0, 20.0),
    "tilt_across_deg": (-20.0, 20.0),
    "roll_deg": (-5.0, 5.0),
    #: where the optical axis meets the belt, from the centreline (the belt off-centre)
    "aim_y_m": (-0.10, 0.10),
    "aim_x_m": (-0.10, 0.10),
    "belt_width_m": (0.45, 0.70),
    "belt_reflectivity": (0.10, 0.70),
    "belt_sag_mm": (0.0, 1.5),
    "belt_speed_m_s": (0.15, 0.40),
    "rail_height_m": (0.0, 0.12),
    "rail_width_m": (0.02, 0.06),
    "rail_gap_m": (0.0, 0.03),
    "rail_reflectivity": (0.10, 0.90),
    "floor_depth_m": (0.30, 1.00),
    "floor_reflectivity": (0.10, 0.60),
    #: the image across the belt spans belt and guides plus this much floor each side
    "view_margin_m": (0.03, 0.20),
    "k1": (-0.25, 0.05),
    "k2": (-0.05, 0.15),
    "p": (-0.001, 0.001),
    #: principal point off the image centre, as a share of the image size
    "principal_offset": (-0.03, 0.03),
    #: depth noise, 1 sigma at 1 m on a 35 % belt (log-uniform)
    "noise_mm": (1.0, 8.0),
    "wiggle_mm": (0.0, 2.0),
    "wiggle_period_m": (0.5, 1.5),
    "flying_pixel_share": (0.2, 1.0),
    "multipath_mm": (0.0, 4.0),
    "multipath_length_m": (0.03, 0.10),
    "illumination_falloff": (1.5, 4.0),
    #: exposure: amplitude of a white target at 1 m, relative to a camera set for the height
    "exposure": (0.7, 1.5),
}

#: the stream of a random cell unless one is given: boxes and the taught tool shapes,
#: the tools drawn from their families (+-15 %)
DEFAULT_STREAM = RandomStream(
    count=20,
    kinds=("box", "box", "box", *TRAINED_TOOLS),
    gap_m=(0.15, 0.40),
    dark_share=0.15,
    shape_variation=0.15,
)

_MAX_DRAWS = 200
#: objects are seen from this far above the belt (the tallest), for the spawn and exit lines
_TALL_M = 0.30
#: the longest object's half length plus a margin: spawned this far outside the view
_SPAWN_MARGIN_M = 0.40
_EDGE_PX = 4


def random_cell(
    cell: int, width: int = 640, stream: RandomStream | None = None, empty_s: float = 2.0
) -> Scenario:
    """Cell ``cell`` at ``width`` x ``width * 3 / 4`` (640 or 320), with ``stream``
    (default :data:`DEFAULT_STREAM`) after ``empty_s`` of empty belt; ``duration_s`` is
    60 s (:func:`duration_for` gives the time a stream takes to pass)."""
    if width not in (640, 320):
        raise ConfigError(f"random cell {cell}: width {width} must be 640 or 320")
    rng = np.random.default_rng([0xCE11, int(cell)])
    for _ in range(_MAX_DRAWS):
        s = _draw(rng, cell, stream or DEFAULT_STREAM, empty_s)
        try:
            seen = _belt_in_view(s)
        except ConfigError:  # a lens whose distortion cannot be inverted over the image
            seen = False
        if seen:
            s = _with_spawn_and_exit(s)
            validate(s)
            return s if width == 640 else scaled(s, 2)
    raise ConfigError(f"random cell {cell}: no draw in {_MAX_DRAWS} puts the belt in view")


def duration_for(s: Scenario, seed: int) -> float:
    """Seconds until the last object of ``s`` (with objects of ``seed``) has left the view."""
    from tofcell.hw.sim.scenario import generate_objects

    objects = generate_objects(s, seed)
    if not objects:
        return s.stream.empty_s
    travel = (s.stream.exit_x_m - s.stream.spawn_x_m) / s.belt.speed_m_s
    return max(o.t_enter_s for o in objects) + travel


def _u(rng: np.random.Generator, name: str) -> float:
    lo, hi = RANGES[name]
    return float(rng.uniform(lo, hi))


def _draw(rng: np.random.Generator, cell: int, stream: RandomStream, empty_s: float) -> Scenario:
    W, H = 640, 480
    h = _u(rng, "camera_height_m")
    belt_w = _u(rng, "belt_width_m")
    rail_h, rail_w, gap = _u(rng, "rail_height_m"), _u(rng, "rail_width_m"), _u(rng, "rail_gap_m")
    across = belt_w + 2 * (gap + rail_w) + 2 * _u(rng, "view_margin_m")
    f = H * h / across  # the belt and guides span the image's height seen straight down
    fx, fy = f * float(rng.uniform(0.99, 1.01)), f
    cx = (W - 1) / 2 + _u(rng, "principal_offset") * W
    cy = (H - 1) / 2 + _u(rng, "principal_offset") * H
    dist = (_u(rng, "k1"), _u(rng, "k2"), _u(rng, "p"), _u(rng, "p"), 0.0)
    # columns (u) run downstream: the camera's x is along the belt, its y across
    tilt = (_u(rng, "tilt_across_deg"), _u(rng, "tilt_along_deg"), _u(rng, "roll_deg"))
    aim = np.array([_u(rng, "aim_x_m"), _u(rng, "aim_y_m"), 0.0])
    probe = CameraConfig(W, H, fx, fy, cx, cy, dist, (0.0, 0.0, h), tilt)
    axis = probe.world_from_camera()[:3, 2]  # optical axis in the world, pointing down
    pos = aim - (h / -axis[2]) * axis
    camera = dataclasses.replace(probe, position_m=tuple(float(v) for v in pos))
    belt = BeltConfig(
        width_m=belt_w,
        speed_m_s=_u(rng, "belt_speed_m_s"),
        reflectivity=_u(rng, "belt_reflectivity"),
        sag_mm=_u(rng, "belt_sag_mm"),
        rail_height_m=rail_h,
        rail_width_m=rail_w,
        rail_gap_m=gap,
        rail_reflectivity=_u(rng, "rail_reflectivity"),
        floor_depth_m=_u(rng, "floor_depth_m"),
        floor_reflectivity=_u(rng, "floor_reflectivity"),
    )
    lo, hi = RANGES["noise_mm"]
    noise = math.exp(float(rng.uniform(math.log(lo), math.log(hi))))
    tof = TofConfig(
        sigma_1m_mm=noise,
        reference_reflectivity=0.35,
        amplitude_1m=2000.0 * h**2 * _u(rng, "exposure"),
        illumination_falloff=_u(rng, "illumination_falloff"),
        flying_pixel_share=_u(rng, "flying_pixel_share"),
        multipath_mm=_u(rng, "multipath_mm"),
        multipath_length_m=_u(rng, "multipath_length_m"),
        wiggle_mm=_u(rng, "wiggle_mm"),
        wiggle_period_m=_u(rng, "wiggle_period_m"),
    )
    return Scenario(
        name=f"random-{cell}",
        description=(
            f"random cell {cell}: camera {h:.2f} m up, tilt {tilt[0]:+.0f}/{tilt[1]:+.0f} deg "
            f"across/along, roll {tilt[2]:+.1f} deg, noise {noise:.1f} mm at 1 m on a 35 % "
            f"belt, guides {1000 * rail_h:.0f} mm"
        ),
        camera=camera,
        belt=belt,
        tof=tof,
        duration_s=60.0,
        stream=StreamConfig(empty_s=empty_s, random=stream),
        source=f"random-{cell}",
    )


def _to_image(s: Scenario, pts_w: NDArray[np.float64]) -> NDArray[np.float64]:
    """Pixel coordinates of world points, NaN behind the camera."""
    T = s.camera.world_from_camera()
    cam = (pts_w - T[:3, 3]) @ T[:3, :3]
    uv = s.camera.intrinsics().project(cam)
    uv[cam[:, 2] <= 1e-3] = np.nan
    return uv


def _belt_in_view(s: Scenario) -> bool:
    """Both guides' outer edges, at the belt and at their tops, within the image over
    +-0.3 m along the belt around the aim point, and at least 0.9 m of belt in view."""
    b, c = s.belt, s.camera
    aim_x = _aim_x(s)
    y_out = b.width_m / 2 + b.rail_gap_m + b.rail_width_m
    pts = np.array(
        [
            [aim_x + dx, sy * y_out, z]
            for dx in (-0.3, 0.0, 0.3)
            for sy in (-1.0, 1.0)
            for z in (0.0, max(b.rail_height_m, 0.0))
        ]
    )
    uv = _to_image(s, pts)
    e = _EDGE_PX
    inside = (
        np.isfinite(uv).all(axis=1)
        & (uv[:, 0] >= e)
        & (uv[:, 0] <= c.width - 1 - e)
        & (uv[:, 1] >= e)
        & (uv[:, 1] <= c.height - 1 - e)
    )
    if not inside.all():
        return False
    x0, x1 = _view_x(s, 0.0)
    return x1 - x0 >= 0.9


def _aim_x(s: Scenario) -> float:
    T = s.camera.world_from_camera()
    axis = T[:3, 2]
    return float(T[0, 3] + (T[2, 3] / -axis[2]) * axis[0])


def _view_x(s: Scenario, z_m: float) -> tuple[float, float]:
    """Extent along the belt (world x) of the image's rays where they cross height ``z_m``
    on the belt (|y| within the belt)."""
    c = s.camera
    T = c.world_from_camera()
    rays = c.intrinsics().normalized_rays()
    d = np.concatenate([rays, np.ones((*rays.shape[:2], 1))], axis=2) @ T[:3, :3].T
    down = d[..., 2] < -1e-6
    t = np.where(down, (z_m - T[2, 3]) / np.where(down, d[..., 2], -1.0), np.nan)
    x = T[0, 3] + t * d[..., 0]
    y = T[1, 3] + t * d[..., 1]
    on = down & (np.abs(y) <= s.belt.width_m / 2)
    if not on.any():
        return (0.0, 0.0)
    return (float(np.nanmin(x[on])), float(np.nanmax(x[on])))


def _with_spawn_and_exit(s: Scenario) -> Scenario:
    """Objects appear and vanish outside the view: spawn and exit lines beyond what the
    camera sees of the belt, at its surface and at the height of the tallest object."""
    lo0, hi0 = _view_x(s, 0.0)
    lo1, hi1 = _view_x(s, _TALL_M)
    spawn = min(lo0, lo1) - _SPAWN_MARGIN_M
    exit_ = max(hi0, hi1) + _SPAWN_MARGIN_M
    stream = dataclasses.replace(s.stream, spawn_x_m=spawn, exit_x_m=exit_)
    return dataclasses.replace(s, stream=stream)
