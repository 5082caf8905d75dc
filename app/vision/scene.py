"""What the per-frame stages need of one calibration, computed once: the :class:`Scene`.

The camera's rays in the belt frame, the height grid's geometry over the belt
polygon, the belt surface model per cell, the belt cells and the cells the camera
sees, each pixel's footprint coefficient, and the known scene per pixel for frame
subtraction (the cell where its ray meets the belt and the depth interval that is
the belt, :func:`belt_depth_bounds`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from tofcell.app.vision.config import PipelineConfig
from tofcell.calib.calibration import BeltCalibration
from tofcell.calib.static_scene import StaticScene


@dataclass(frozen=True, eq=False)
class EmptyScene:
    """What the empty belt gives each grid cell, expected from the calibration's static
    scene alone (see :func:`empty_scene`). Arrays (nx, ny), read-only."""

    #: mean height above the surface model (m): 0 where the belt is where the model
    #: says; a belt edge the model does not follow stands a few mm above it
    height_m: NDArray[np.float64]
    #: pixels the cell gets (those that stay the belt, and those whose points fall in
    #: it; a pixel never valid leaves it)
    count: NDArray[np.float64]
    #: fit for the thin-object test on a square's mean height: the empty scene is the
    #: belt there as its noise model says (see :func:`_thin_usable`)
    usable: NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class Scene:
    """The known scene of one calibration (belt frame, metres). Arrays are read-only.

    Grid cells are indexed (i, j) along belt x and y from the corner (``x0_m``,
    ``y0_m``); flat cell index ``i * ny + j``. Flat pixel index ``v * W + u``.
    """

    #: image (H, W)
    shape: tuple[int, int]
    cell_m: float
    x0_m: float
    y0_m: float
    nx: int
    ny: int
    #: (H, W, 3) each pixel's ray in the belt frame (a point is ``depth * ray + t_belt``)
    ray_belt: NDArray[np.float64]
    #: (H*W, 3) the same, flat, float32 (what the grid kernel reads)
    ray_flat: NDArray[np.float32]
    #: (3,) the camera centre in the belt frame
    t_belt: NDArray[np.float64]
    #: (nx, ny) the belt surface model at the cell centres
    surface_m: NDArray[np.float64]
    #: (nx, ny) cells inside the belt polygon shrunk by the belt margin
    belt_cells: NDArray[np.bool_]
    #: (nx, ny) belt cells whose belt-level centre the camera sees
    in_view: NDArray[np.bool_]
    #: (H, W) footprint of each pixel on a plane parallel to the belt: depth^2 * coef (m^2)
    area_coef: NDArray[np.float64]
    #: camera centre above the belt plane
    camera_height_m: float
    #: (H*W,) the flat cell where each pixel's ray meets the belt surface, -1 off the belt
    static_cell: NDArray[np.int32]
    #: (nx*ny,) pixels per cell when the frame is all belt
    static_count: NDArray[np.int32]
    #: (nx, ny) noise (1 sigma, m) of each belt cell's mean height on the empty belt,
    #: from the calibration's static scene (None without one)
    cell_noise_m: NDArray[np.float64] | None
    #: (H*W,) a depth within [d_lo, d_hi] is the belt (see :func:`belt_depth_bounds`)
    d_lo: NDArray[np.float32]
    d_hi: NDArray[np.float32]
    #: what the empty belt gives each cell, expected from the calibration's static
    #: scene (see :func:`empty_scene`); None without a static scene
    empty: EmptyScene | None = None

    @property
    def n_cells(self) -> int:
        return self.nx * self.ny


def build_scene(cal: BeltCalibration, config: PipelineConfig) -> Scene:
    """The :class:`Scene` of ``cal`` for the grid of ``config``."""
    c = config.cell_m
    cam = cal.camera
    H, W = cam.shape
    R = cal.T_belt_from_camera[:3, :3]
    rays = cam.normalized_rays()
    ray3 = np.concatenate([rays, np.ones((H, W, 1))], axis=2)
    ray_belt = np.ascontiguousarray(ray3 @ R.T)
    t_belt = np.ascontiguousarray(cal.T_belt_from_camera[:3, 3])
    poly = cal.belt_polygon_m
    pad = config.scene.side_pad_m if cal.static is not None else 0.0
    x0, y0 = poly.min(axis=0)
    x1, y1 = poly.max(axis=0)
    x0, y0, y1 = float(x0), float(y0) - pad, float(y1) + pad
    nx = int(np.ceil((x1 - x0) / c))
    ny = int(np.ceil((y1 - y0) / c))
    xc = x0 + (np.arange(nx) + 0.5) * c
    yc = y0 + (np.arange(ny) + 0.5) * c
    XC, YC = np.meshgrid(xc, yc, indexing="ij")
    surface = np.ascontiguousarray(cal.surface(XC, YC))
    belt_cells = _inside_polygon(poly, XC, YC, config.scene.belt_margin_m)
    if pad > 0:  # the belt region swept across the belt by the pad, either way
        k = round(pad / c)
        belt_cells = cv2.dilate(
            belt_cells.astype(np.uint8), np.ones((1, 2 * k + 1), np.uint8)
        ).astype(bool)
    in_view = belt_cells & _cells_in_view(cal, XC, YC, config.scene.view_inset_px)
    # footprint area of each pixel on a plane parallel to the belt: D^2 * coef
    area_coef = _pixel_jacobian(rays) / np.abs(ray3 @ cal.plane.normal) ** 3
    ray_flat = np.ascontiguousarray(ray_belt.reshape(-1, 3), dtype=np.float32)
    static_cell, d_lo, d_hi = belt_depth_bounds(
        ray_flat, t_belt, poly, belt_cells, surface, x0, y0, config, pad
    )
    if cal.static is not None:
        d_lo = _beside_the_belt(cal, d_lo, static_cell, config)
    on = static_cell[static_cell >= 0]
    static_count = np.bincount(on, minlength=nx * ny).astype(np.int32)
    cell_noise = None if cal.static is None else _cell_noise(cal, static_cell, static_count)
    empty = None
    if cell_noise is not None:
        cell_noise = cell_noise.reshape(nx, ny)
        empty = empty_scene(
            cal,
            ray_flat,
            t_belt,
            static_cell,
            static_count,
            surface,
            d_lo,
            d_hi,
            cell_noise,
            (x0, y0, c, belt_cells),
            config,
        )
    arrays = (
        ray_belt,
        ray_flat,
        t_belt,
        surface,
        belt_cells,
        in_view,
        area_coef,
        static_cell,
        static_count,
        d_lo,
        d_hi,
    ) + (() if cell_noise is None else (cell_noise,))
    for a in arrays:
        a.flags.writeable = False
    return Scene(
        shape=(H, W),
        cell_m=c,
        x0_m=x0,
        y0_m=y0,
        nx=nx,
        ny=ny,
        ray_belt=ray_belt,
        ray_flat=ray_flat,
        t_belt=t_belt,
        surface_m=surface,
        belt_cells=belt_cells,
        in_view=in_view,
        area_coef=area_coef,
        camera_height_m=float(cal.plane.offset),
        static_cell=static_cell,
        static_count=static_count,
        cell_noise_m=cell_noise,
        d_lo=d_lo,
        d_hi=d_hi,
        empty=empty,
    )


def _cells_in_view(
    cal: BeltCalibration, XC: NDArray[np.float64], YC: NDArray[np.float64], inset_px: int
) -> NDArray[np.bool_]:
    """Cells whose belt-level centre the camera sees (inside the image, ``inset_px`` in)."""
    T_cb = np.linalg.inv(cal.T_belt_from_camera)
    pts = np.stack([XC.ravel(), YC.ravel(), np.zeros(XC.size)], axis=1)
    cam = pts @ T_cb[:3, :3].T + T_cb[:3, 3]
    uv = cal.camera.project(cam)
    H, W = cal.camera.shape
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    e = inset_px
    ok = (cam[:, 2] > 0) & (u >= e) & (u < W - e) & (v >= e) & (v < H - e)
    return ok.reshape(XC.shape)


def belt_depth_bounds(
    ray: NDArray[np.float32],
    t_belt: NDArray[np.float64],
    poly: NDArray[np.float64],
    belt_cells: NDArray[np.bool_],
    surface: NDArray[np.float64],
    x0: float,
    y0: float,
    config: PipelineConfig,
    pad_m: float = 0.0,
) -> tuple[NDArray[np.int32], NDArray[np.float32], NDArray[np.float32]]:
    """The known scene per pixel, for frame subtraction: (static_cell, d_lo, d_hi).

    ``static_cell``: the flat grid cell where the pixel's ray meets the belt surface
    model, -1 where that is not a belt cell. A depth in ``[d_lo, d_hi]`` is within
    ``fg_margin_m`` (in height) of the surface there: the belt, not projected. For a
    pixel off the belt cells ``d_hi`` is infinite and ``d_lo`` the depth where its ray
    leaves the column above the belt polygon (widened by what a cell holds beyond its
    centre), 0 when it never enters it: a point beyond cannot fall in a belt cell.
    ``ray`` is (H*W, 3) in the belt frame, ``t_belt`` the camera centre there; the
    column is widened by ``pad_m`` (the belt cells' side pad).
    """
    c = config.cell_m
    nx, ny = belt_cells.shape
    r = ray.astype(np.float64)
    tx, ty, tz = (float(v) for v in t_belt)
    rz = r[:, 2]
    down = rz < -1e-9
    safe_rz = np.where(down, rz, -1.0)

    def cell_at(level: NDArray[np.float64]) -> NDArray[np.int64]:
        d = (level - tz) / safe_rz
        i = np.floor((d * r[:, 0] + tx - x0) / c)
        j = np.floor((d * r[:, 1] + ty - y0) / c)
        ok = down & (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
        flat = np.where(ok, i * ny + j, 0).astype(np.int64)
        ok &= belt_cells.ravel()[flat]
        return np.where(ok, flat, -1)

    cell = cell_at(np.zeros(rz.shape))
    s = np.where(cell >= 0, surface.ravel()[np.maximum(cell, 0)], 0.0)
    cell = cell_at(s)  # once more at the surface model's level there
    on_belt = cell >= 0
    s = np.where(on_belt, surface.ravel()[np.maximum(cell, 0)], 0.0)
    m = config.scene.fg_margin_m
    d_lo_belt = (s + m - tz) / safe_rz
    d_hi_belt = (s - m - tz) / safe_rz
    # off the belt cells: the depth interval inside the widened polygon's column
    lo = np.zeros(rz.shape)
    hi = np.full(rz.shape, np.inf)
    pts = np.asarray(poly, dtype=np.float64)
    if _signed_area(pts) < 0:
        pts = pts[::-1]
    widen = c / np.sqrt(2.0) - config.scene.belt_margin_m + 1e-4 + pad_m
    for k in range(len(pts)):
        p, q = pts[k], pts[(k + 1) % len(pts)]
        e = q - p
        nrm = np.array([e[1], -e[0]]) / np.hypot(*e)  # outward for counter-clockwise
        rhs = widen + nrm @ (p - np.array([tx, ty]))  # nrm . (t + d r) - nrm . p <= widen
        slope = r[:, 0] * nrm[0] + r[:, 1] * nrm[1]
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = rhs / slope
        hi = np.where(slope > 1e-12, np.minimum(hi, bound), hi)
        lo = np.where(slope < -1e-12, np.maximum(lo, bound), lo)
        never = (np.abs(slope) <= 1e-12) & (rhs < 0)
        hi = np.where(never, -1.0, hi)
    d_lo_off = np.where(lo <= hi, np.maximum(hi, 0.0), 0.0)
    d_lo = np.where(on_belt, d_lo_belt, d_lo_off).astype(np.float32)
    d_hi = np.where(on_belt, d_hi_belt, np.inf).astype(np.float32)
    return cell.astype(np.int32), d_lo, d_hi


def _cell_noise(
    cal: BeltCalibration, cell: NDArray[np.int32], count: NDArray[np.int32]
) -> NDArray[np.float64]:
    """(n_cells,) noise of each cell's mean height: sqrt(mean sigma^2 / n) over the n
    belt pixels that fall in it (a cell no pixel reaches gets the median of the others)."""
    assert cal.static is not None
    sig = np.nan_to_num(cal.static.noise_m.ravel().astype(np.float64), nan=0.0)
    on = cell >= 0
    s2 = np.bincount(cell[on], weights=sig[on] ** 2, minlength=count.size)
    n = np.maximum(count, 1)
    out = np.sqrt(s2 / n / n)
    has = count > 0
    if np.any(has):
        out[~has] = float(np.median(out[has]))
    return out


def _beside_the_belt(
    cal: BeltCalibration, d_lo: NDArray[np.float32], cell: NDArray[np.int32], config: PipelineConfig
) -> NDArray[np.float32]:
    """``d_lo`` lowered, for every pixel that saw something other than the belt in the
    empty cell, to the nearest depth it saw less ``static_sigmas`` of its noise (at least
    ``static_margin_m``): a guide, the mixed pixels at its edges, the floor or the belt
    hidden behind the guide are never foreground; an object in front of them is.

    "Other than the belt": off the belt cells, or a mean depth in the empty cell nearer
    than the belt model's bounds by more than ``static_sigmas`` standard errors of that
    mean (a 15 mm guide under 9 mm of noise per pixel is not the belt); the belt itself
    keeps the model's bounds, so a low object on it is seen as before."""
    st = cal.static
    assert st is not None
    sc = config.scene
    near = st.near_m.ravel().astype(np.float64)
    noise = np.nan_to_num(st.noise_m.ravel().astype(np.float64))
    margin = np.maximum(sc.static_margin_m, sc.static_sigmas * noise)
    se = sc.static_sigmas * noise / np.sqrt(max(1, st.n_frames))
    seen = np.isfinite(near)
    mean = np.nan_to_num(st.mean_m.ravel().astype(np.float64), nan=np.inf)
    other = seen & ((cell < 0) | (mean < d_lo.astype(np.float64) - se))
    lowered = np.where(other, np.minimum(d_lo, near - margin), d_lo)
    return np.asarray(lowered, dtype=np.float32)


def _signed_area(pts: NDArray[np.float64]) -> float:
    x, y = pts[:, 0], pts[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _inside_polygon(
    poly: NDArray[np.float64], X: NDArray[np.float64], Y: NDArray[np.float64], margin_m: float
) -> NDArray[np.bool_]:
    """Points (X, Y) inside a convex polygon by more than ``margin_m``."""
    contour = poly.astype(np.float32).reshape(-1, 1, 2)
    pts = np.stack([X.ravel(), Y.ravel()], axis=1)
    d = np.array([cv2.pointPolygonTest(contour, (float(x), float(y)), True) for x, y in pts])
    return (d > margin_m).reshape(X.shape)


def _pixel_jacobian(rays: NDArray[np.float64]) -> NDArray[np.float64]:
    """|det d(x/z, y/z) / d(u, v)| per pixel, from the ray grid (central differences)."""
    dx_du = np.gradient(rays[..., 0], axis=1)
    dx_dv = np.gradient(rays[..., 0], axis=0)
    dy_du = np.gradient(rays[..., 1], axis=1)
    dy_dv = np.gradient(rays[..., 1], axis=0)
    return np.abs(dx_du * dy_dv - dx_dv * dy_du)


def _normal_cdf(z: NDArray[np.float64]) -> NDArray[np.float64]:
    """The standard normal's cumulative distribution (vectorised ``math.erf``)."""
    erf = np.vectorize(math.erf, otypes=[np.float64])
    return np.asarray(0.5 * (1.0 + erf(np.clip(z, -40.0, 40.0) / math.sqrt(2.0))))


def empty_scene(
    cal: BeltCalibration,
    ray_flat: NDArray[np.float32],
    t_belt: NDArray[np.float64],
    static_cell: NDArray[np.int32],
    static_count: NDArray[np.int32],
    surface: NDArray[np.float64],
    d_lo: NDArray[np.float32],
    d_hi: NDArray[np.float32],
    cell_noise_m: NDArray[np.float64],
    grid: tuple[float, float, float, NDArray[np.bool_]],
    config: PipelineConfig,
) -> EmptyScene:
    """The :class:`EmptyScene` of a calibration with a static scene, as
    :func:`~tofcell.app.vision.grid.project` makes an empty frame: each pixel's depth D
    normal about its mean depth mu there with its noise sigma; within the belt's depth
    interval ``[d_lo, d_hi]`` it counts 0 in its belt cell, outside it leaves that cell
    and adds its height ``h(D) = rz D + tz - surface`` to the belt cell its point
    falls in (taken at mu). With ``a = (d_lo - mu) / sigma``, ``b = (d_hi - mu) /
    sigma``: it is outside with ``P = Phi(a) + 1 - Phi(b)`` and ``E[D; outside] = mu P
    + sigma (phi(b) - phi(a))``, so its expected share of the cell's sum is ``rz E[D;
    outside] + (tz - surface) P`` and of the counts P. A pixel never valid leaves its
    cell in every frame. ``grid``: (x0, y0, cell, belt cells (nx, ny))."""
    assert cal.static is not None
    st = cal.static
    x0, y0, c, belt_cells = grid
    nx, ny = belt_cells.shape
    n = nx * ny
    mu = st.mean_m.ravel().astype(np.float64)
    sig = np.nan_to_num(st.noise_m.ravel().astype(np.float64), nan=0.0)
    valid = np.isfinite(mu) & (mu > 0)
    p = np.flatnonzero(valid)
    r = ray_flat[p].astype(np.float64)
    d = mu[p]
    i = np.floor((d * r[:, 0] + t_belt[0] - x0) / c)
    j = np.floor((d * r[:, 1] + t_belt[1] - y0) / c)
    inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
    cell = np.where(inside, i * ny + j, 0).astype(np.int64)
    lands = inside & belt_cells.ravel()[cell]  # its point at the mean depth: a belt cell
    s_at = surface.ravel()[cell]
    sd = np.maximum(sig[p], 1e-6)
    lo, hi = d_lo[p].astype(np.float64), d_hi[p].astype(np.float64)
    a = (lo - d) / sd
    b = np.where(np.isfinite(hi), (np.where(np.isfinite(hi), hi, 0.0) - d) / sd, np.inf)
    p_out = _normal_cdf(a) + 1.0 - _normal_cdf(b)
    e_depth = d * p_out + sd * (_normal_pdf(b) - _normal_pdf(a))
    share = r[:, 2] * e_depth + (float(t_belt[2]) - s_at) * p_out
    total = np.bincount(cell[lands], weights=share[lands], minlength=n)
    count = static_count.astype(np.float64)
    home = static_cell[p]
    count -= np.bincount(home[home >= 0], weights=p_out[home >= 0], minlength=n)
    count += np.bincount(cell[lands], weights=p_out[lands], minlength=n)
    never = static_cell[~valid]
    count -= np.bincount(never[never >= 0], minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        height = np.where(count > 0.5, total / np.maximum(count, 1e-9), 0.0).reshape(nx, ny)
    count = np.maximum(count, 0.0).reshape(nx, ny)
    usable = _thin_usable(st, mu, sig, static_cell, height, cell_noise_m, belt_cells, config)
    for arr in (height, count, usable):
        arr.flags.writeable = False
    return EmptyScene(height, count, usable)


def _normal_pdf(z: NDArray[np.float64]) -> NDArray[np.float64]:
    """The standard normal's density (0 at +-inf)."""
    with np.errstate(invalid="ignore", over="ignore"):
        zz = np.where(np.isfinite(z), z, 100.0)
    return np.asarray(np.exp(-0.5 * np.minimum(zz * zz, 1e4)) / math.sqrt(2.0 * math.pi))


def _thin_usable(
    st: StaticScene,
    mu: NDArray[np.float64],
    sig: NDArray[np.float64],
    static_cell: NDArray[np.int32],
    empty_height_m: NDArray[np.float64],
    cell_noise_m: NDArray[np.float64],
    belt_cells: NDArray[np.bool_],
    config: PipelineConfig,
) -> NDArray[np.bool_]:
    """(nx, ny) belt cells fit for the thin-object test (see
    :func:`tofcell.app.vision.segment.object_mask`): the empty scene there is the belt
    as its noise model has it. A cell is not fit, nor are its 8 neighbours, where its
    expected empty height is off the surface model by more than ``scene.static_sigmas``
    standard errors of the static scene's mean there (the cell's noise over the root of
    the calibration's frames: a gap beside the belt, the floor seen through it; the
    same test as "other than the belt" of :func:`_beside_the_belt`), or where one of
    its belt pixels is unstable: its mean depth in the empty frames further than
    ``UNSTABLE_SIGMAS`` of its noise from the nearest it saw (a mixed pixel that jumps
    between two surfaces; for a steady pixel the gap is about 2 sigma in 20 frames).
    The per-cell test does not need this: its heights stand above the noise of one
    cell, where a square's mean would show a few millimetres of such a bias as an
    object. ``mu``, ``sig``: the static scene's mean depth and noise per pixel (flat,
    noise 0 where unknown)."""
    near = st.near_m.ravel().astype(np.float64)
    on = (static_cell >= 0) & np.isfinite(mu) & np.isfinite(near)
    with np.errstate(invalid="ignore", divide="ignore"):
        jumpy = on & (mu - near > UNSTABLE_SIGMAS * np.maximum(sig, QUANTUM_M))
    n_jumpy = np.bincount(static_cell[jumpy], minlength=belt_cells.size).reshape(belt_cells.shape)
    se = config.scene.static_sigmas * cell_noise_m / math.sqrt(max(1, st.n_frames))
    off = (np.abs(empty_height_m) > se) | (n_jumpy > 0)
    off = cv2.dilate(off.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    return np.asarray(belt_cells & ~off)


#: a belt pixel whose mean depth in the empty frames is further than this many sigma of
#: its noise from the nearest it saw jumps between surfaces (see :func:`_thin_usable`)
UNSTABLE_SIGMAS = 8.0
#: the least noise a pixel is taken to have (a 16-bit camera's millimetre: a block
#: whose noise rounded to 0)
QUANTUM_M = 0.001
