"""The simulated conveyor cell: scene geometry, per-frame rendering and ground truth."""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tofcell.hw.errors import ConfigError
from tofcell.hw.frame import Frame
from tofcell.hw.intrinsics import Intrinsics
from tofcell.hw.sim import _render
from tofcell.hw.sim.scenario import PlacedObject, Scenario, generate_objects, random_groups
from tofcell.hw.sim.shapes import BOX

#: host clock of simulated frames starts at 2026-01-01T00:00:00Z
EPOCH_NS = 1_767_225_600_000_000_000
#: the largest seed: the ray caster mixes it as an unsigned 64-bit integer (numpy's
#: generators take any, numba's kernels no more than this)
MAX_SEED = 2**64 - 1
_EDGE_SAMPLES = 12
_CUBE = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)


class SimCell:
    """Renders frames of a scenario.

    ``render(i)`` returns the depth (z, metres, float32, NaN invalid) and amplitude
    (counts, float32) of frame ``i`` (time ``i / fps``); the same (scenario, seed, i)
    always gives the same bytes. ``truth(i)`` gives what is in the cell then.

    ``endless``: the scenario's random stream goes on without end (its first
    ``count`` groups as in a finite run, then more from the same generator, added as
    time reaches them: the same seed gives the same stream); :attr:`objects` holds
    those generated so far.
    """

    def __init__(self, scenario: Scenario, seed: int = 0, endless: bool = False) -> None:
        if not 0 <= int(seed) <= MAX_SEED:
            raise ConfigError(f"seed {seed}: need 0 to {MAX_SEED}")
        self.scenario = scenario
        self.seed = int(seed)
        self.intrinsics: Intrinsics = scenario.camera.intrinsics()
        self.objects: list[PlacedObject] = generate_objects(scenario, self.seed)
        self._more: Iterator[list[PlacedObject]] | None = None
        if endless and scenario.stream.random is not None:
            n = scenario.stream.random.count
            explicit = len(scenario.stream.objects)
            self._more = itertools.islice(random_groups(scenario, self.seed, explicit), n, None)
        #: an endless stream: its random objects before this index have left for good
        self._first = len(scenario.stream.objects)
        H, W = self.intrinsics.shape
        rays = self.intrinsics.normalized_rays()
        ray = np.concatenate([rays, np.ones((H, W, 1))], axis=2)
        self._ray_norm = np.ascontiguousarray(np.linalg.norm(ray, axis=2))
        self._dirs = np.ascontiguousarray(ray / self._ray_norm[..., None])
        self._illum = np.ascontiguousarray(
            (1.0 / self._ray_norm) ** scenario.tof.illumination_falloff
        )
        T = scenario.camera.world_from_camera()
        self.T_world_from_camera = T
        self._R_wc = T[:3, :3]
        self._cam = T[:3, 3]
        t = scenario.tof
        self._tof = np.array(
            [
                t.amplitude_1m,
                t.amplitude_min,
                t.illumination_falloff,
                t.sigma_1m_mm * 1e-3,
                t.amplitude_1m * t.reference_reflectivity,
                t.noise_exponent,
                t.flying_pixel_share,
                t.depth_edge_m,
                t.multipath_length_m,
                t.wiggle_mm * 1e-3,
                t.wiggle_period_m,
                t.max_range_m,
            ],
            dtype=np.float64,
        )
        self._render_background()
        self._t = np.empty((H, W))
        self._cos = np.empty((H, W))
        self._rho = np.empty((H, W))
        self._id = np.empty((H, W), dtype=np.int64)
        self._bias = np.empty((H, W))
        self._r_work = np.empty((H, W))
        self._a_work = np.empty((H, W))

    # -- geometry ----------------------------------------------------------------------
    def _prims_in_camera(
        self, R_w: NDArray[np.float64], c_w: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Rotations local_from_camera, ray origins in the local frames, centres in camera."""
        c_c = (c_w - self._cam) @ self._R_wc  # (n, 3) centres in the camera frame
        R_lc = np.einsum("nji,jk->nik", R_w, self._R_wc)  # R_w^T @ R_wc
        o_l = -np.einsum("nij,nj->ni", R_lc, c_c)
        return np.ascontiguousarray(R_lc), np.ascontiguousarray(o_l), c_c

    def _rects(self, corners_c: NDArray[np.float64]) -> NDArray[np.int64]:
        """Pixel rectangles ``u0, u1, v0, v1`` (end exclusive) holding the image of each
        convex set given by its corners (n, k, 3) in the camera frame: their pinhole
        bounds, traced along the edges through the distortion, plus 2 pixels."""
        H, W = self.intrinsics.shape
        rect = np.zeros((corners_c.shape[0], 4), dtype=np.int64)
        rect[:, 1] = W
        rect[:, 3] = H
        z = corners_c[..., 2]
        ok = z.min(axis=1) > 1e-3  # a set reaching behind the camera keeps the full image
        zs = np.where(ok[:, None], z, 1.0)
        xn, yn = corners_c[..., 0] / zs, corners_c[..., 1] / zs
        x0, x1, y0, y1 = xn.min(1), xn.max(1), yn.min(1), yn.max(1)
        f = np.linspace(0.0, 1.0, _EDGE_SAMPLES)
        one, zero = np.ones_like(f), np.zeros_like(f)
        ex = np.concatenate([f, one, 1 - f, zero])  # unit square traced along its edges
        ey = np.concatenate([zero, f, one, 1 - f])
        idx = np.flatnonzero(ok)
        xs = x0[idx, None] + (x1 - x0)[idx, None] * ex
        ys = y0[idx, None] + (y1 - y0)[idx, None] * ey
        uv = self.intrinsics.project(
            np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], axis=1)
        ).reshape(len(idx), -1, 2)
        rect[idx, 0] = np.maximum(0, np.floor(uv[..., 0].min(1)).astype(np.int64) - 2)
        rect[idx, 1] = np.minimum(W, np.ceil(uv[..., 0].max(1)).astype(np.int64) + 3)
        rect[idx, 2] = np.maximum(0, np.floor(uv[..., 1].min(1)).astype(np.int64) - 2)
        rect[idx, 3] = np.minimum(H, np.ceil(uv[..., 1].max(1)).astype(np.int64) + 3)
        rect[:, 1] = np.maximum(rect[:, 1], rect[:, 0])
        rect[:, 3] = np.maximum(rect[:, 3], rect[:, 2])
        return rect

    def _render_background(self) -> None:
        b = self.scenario.belt
        H, W = self.intrinsics.shape
        hw = b.width_m / 2
        far = 50.0
        rail_y = hw + b.rail_gap_m + b.rail_width_m / 2
        # belt slab (top face z = 0), two rails, floor; ids say which surface a pixel sees
        c = np.array(
            [
                [0.0, 0.0, -0.01],
                [0.0, rail_y, (b.rail_height_m - b.floor_depth_m) / 2],
                [0.0, -rail_y, (b.rail_height_m - b.floor_depth_m) / 2],
                [0.0, 0.0, -b.floor_depth_m - 0.05],
            ]
        )
        half = np.array(
            [
                [far, hw, 0.01],
                [far, b.rail_width_m / 2, (b.rail_height_m + b.floor_depth_m) / 2],
                [far, b.rail_width_m / 2, (b.rail_height_m + b.floor_depth_m) / 2],
                [far, far, 0.05],
            ]
        )
        kinds = np.full(4, BOX, dtype=np.int64)
        R_w = np.repeat(np.eye(3)[None], 4, axis=0)
        R_lc, o_l, _ = self._prims_in_camera(R_w, c)
        rect = np.array([[0, W, 0, H]] * 4, dtype=np.int64)
        refl = np.array(
            [b.reflectivity, b.rail_reflectivity, b.rail_reflectivity, b.floor_reflectivity]
        )
        ids = np.array(
            [_render.BELT_ID, _render.RAIL_ID, _render.RAIL_ID, _render.FLOOR_ID], dtype=np.int64
        )
        t = np.full((H, W), np.inf)
        cos = np.zeros((H, W))
        rho = np.zeros((H, W))
        sid = np.full((H, W), _render.NONE_ID, dtype=np.int64)
        _render.cast_primitives(
            self._dirs, kinds, R_lc, o_l, half, rect, refl, ids, t, cos, rho, sid
        )
        d_w = self._dirs @ self._R_wc.T  # world directions
        belt = sid == _render.BELT_ID
        p = self._cam + np.where(belt[..., None], t[..., None], 0.0) * d_w
        y = p[..., 1]
        sag = b.sag_mm * 1e-3 * np.clip(1.0 - (y / hw) ** 2, 0.0, 1.0)
        t = np.where(belt, t + sag / np.maximum(np.abs(d_w[..., 2]), 1e-6), t)
        tof = self.scenario.tof
        dist = np.maximum(hw - np.abs(y), 0.0)
        rail_w = tof.multipath_mm * 1e-3 * (b.rail_height_m / 0.1) * (b.rail_reflectivity / 0.5)
        bias = np.where(belt, rail_w * np.exp(-(dist + b.rail_gap_m) / tof.multipath_length_m), 0.0)
        self._belt_xy = np.ascontiguousarray(np.where(belt[..., None], p[..., :2], 0.0))
        self._bg = (t, cos, rho, sid, bias)

    # -- frames --------------------------------------------------------------------------
    def time_s(self, index: int) -> float:
        return index / self.scenario.fps

    def empty_until_s(self) -> float:
        """The time the first object reaches the spawn line (the belt is empty before)."""
        if self.objects:
            return min(self.scenario.stream.empty_s, min(o.t_enter_s for o in self.objects))
        return self.scenario.stream.empty_s if self._more is not None else math.inf

    def _extend(self, t_s: float) -> None:
        """An endless stream: generate groups until one enters after ``t_s``, and skip
        the random objects that left the cell for good by then (they come in
        ``t_enter_s`` order; more than 5 m past the exit line). Time only goes forward
        in a live stream; an endless cell is not asked about earlier times."""
        if self._more is None:
            return
        while len(self.objects) == self._first or self.objects[-1].t_enter_s <= t_s:
            self.objects += next(self._more)
        st = self.scenario.stream
        v = self.scenario.belt.speed_m_s
        while self._first < len(self.objects) - 1 and (
            self.objects[self._first].x_at(t_s, st.spawn_x_m, v) > st.exit_x_m + 5.0
        ):
            self._first += 1

    def objects_at(self, t_s: float) -> list[tuple[PlacedObject, float]]:
        """Objects on the belt between the spawn and exit lines at time ``t_s``, with x."""
        st = self.scenario.stream
        v = self.scenario.belt.speed_m_s
        self._extend(t_s)
        out = []
        n = len(st.objects)  # explicit objects first, then the random stream
        scan = (
            self.objects if self._more is None else self.objects[:n] + self.objects[self._first :]
        )
        for o in scan:
            x = o.x_at(t_s, st.spawn_x_m, v)
            if st.spawn_x_m <= x <= st.exit_x_m:
                out.append((o, x))
        return out

    def frame(self, index: int, scene_index: int | None = None) -> Frame:
        """Frame ``index`` as the ``sim://`` camera delivers it: synthetic, deterministic
        stamps ``device_ns = index * 1e9 / fps``, ``host_ns = EPOCH_NS + device_ns``.
        ``scene_index``: what it shows, when not frame ``index`` of the scene (a
        real-time camera whose empty belt waited for a slow reader)."""
        depth, amp = self.render(index if scene_index is None else scene_index)
        device_ns = round(index * 1e9 / self.scenario.fps)
        return Frame(depth, amp, device_ns, EPOCH_NS + device_ns, index, self.intrinsics)

    def render(self, index: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Depth (z, m, float32, NaN invalid) and amplitude (counts, float32) of frame ``index``."""
        H, W = self.intrinsics.shape
        present = self.objects_at(self.time_s(index))
        for buf, bg in zip(
            (self._t, self._cos, self._rho, self._id, self._bias), self._bg, strict=True
        ):
            np.copyto(buf, bg)
        if present:
            self._cast_objects(present)
        depth = np.empty((H, W), dtype=np.float32)
        amp = np.empty((H, W), dtype=np.float32)
        key = np.uint64(_render.frame_key(self.seed, index))
        _render.sense(
            self._t,
            self._cos,
            self._rho,
            self._id,
            self._ray_norm,
            self._illum,
            self._bias,
            self._tof,
            key,
            _render.NORMALS,
            _render.SINE,
            self._r_work,
            self._a_work,
            depth,
            amp,
        )
        return depth, amp

    def _cast_objects(self, present: list[tuple[PlacedObject, float]]) -> None:
        kinds = np.concatenate([o.prim_kind for o, _ in present])
        R_w = np.concatenate([o.prim_R for o, _ in present])
        c_w = np.concatenate([o.prim_offset + np.array([x, o.y_m, 0.0]) for o, x in present])
        n_prim = [len(o.prim_kind) for o, _ in present]
        refl = np.repeat([o.reflectivity for o, _ in present], n_prim)
        ids = np.repeat(np.array([o.id for o, _ in present], dtype=np.int64), n_prim)
        R_lc, o_l, _ = self._prims_in_camera(R_w, c_w)
        box_c = np.concatenate([o.prim_box_centre for o, _ in present])
        box_h = np.concatenate([o.prim_box_half for o, _ in present])
        local = box_c[:, None, :] + box_h[:, None, :] * _CUBE  # (n, 8, 3)
        corners_w = c_w[:, None, :] + np.einsum("nij,nkj->nki", R_w, local)
        rect = self._rects((corners_w - self._cam) @ self._R_wc)
        params = np.concatenate([o.prim_params for o, _ in present])
        _render.cast_primitives(
            self._dirs,
            kinds,
            R_lc,
            o_l,
            params,
            rect,
            refl,
            ids,
            self._t,
            self._cos,
            self._rho,
            self._id,
        )
        tof = self.scenario.tof
        if tof.multipath_mm <= 0:
            return
        # multipath: each object biases the belt around its footprint, within MP_REACH lengths
        lam = tof.multipath_length_m
        obj = np.zeros((len(present), 7))
        corners_w = np.zeros((len(present), 4, 3))
        for j, (o, x) in enumerate(present):
            a = np.radians(o.yaw_deg)
            c, s = np.cos(a), np.sin(a)
            hl, hw = o.size_m[0] / 2, o.size_m[1] / 2
            weight = tof.multipath_mm * 1e-3 * (o.size_m[2] / 0.1) * (o.reflectivity / 0.5)
            obj[j] = (x, o.y_m, c, s, hl, hw, weight)
            e = _render.MP_REACH * lam
            for k, (sx, sy) in enumerate(((-1, -1), (1, -1), (1, 1), (-1, 1))):
                lx, ly = sx * (hl + e), sy * (hw + e)
                corners_w[j, k] = (x + c * lx - s * ly, o.y_m + s * lx + c * ly, 0.0)
        mp_rect = self._rects((corners_w - self._cam) @ self._R_wc)
        _render.add_multipath(
            mp_rect, obj, self._belt_xy, self._id, lam, _render.EXPNEG, self._bias
        )

    # -- ground truth ----------------------------------------------------------------------
    def plane_truth(self) -> dict[str, Any]:
        """The belt plane (z = 0 of the world) in camera coordinates, and the belt frame.

        A calibration puts the belt-frame origin on the centreline below the camera's
        foot point, i.e. at world x = camera x: ``x_belt = x_world - belt_origin_x_world_m``.
        """
        n_cam = self._R_wc.T @ np.array([0.0, 0.0, 1.0])
        T_belt = self.T_world_from_camera.copy()
        T_belt[0, 3] -= self._cam[0]
        return {
            "normal_cam": n_cam.tolist(),
            "distance_m": float(self._cam[2]),
            "T_belt_from_camera": T_belt.tolist(),
            "T_world_from_camera": self.T_world_from_camera.tolist(),
            "belt_origin_x_world_m": float(self._cam[0]),
        }

    def truth(self, index: int) -> list[dict[str, Any]]:
        """Objects in the cell at frame ``index`` with their pose (x, y in metres)."""
        out = []
        for o, x in self.objects_at(self.time_s(index)):
            d = o.truth()
            d["x_m"] = x
            out.append(d)
        return out

    def ground_truth(self) -> dict[str, Any]:
        """Everything a test or benchmark needs to score results against (JSON-ready)."""
        s = self.scenario
        return {
            "format": "tofcell.sim.ground_truth",
            "version": 1,
            "scenario": s.name,
            "source": s.source,
            "seed": self.seed,
            "fps": s.fps,
            "belt": {
                "speed_m_s": s.belt.speed_m_s,
                "width_m": s.belt.width_m,
                "spawn_x_m": s.stream.spawn_x_m,
                "exit_x_m": s.stream.exit_x_m,
            },
            "x_of_t": "x_m = spawn_x_m + speed_m_s * (t_s - t_enter_s)",
            "camera": {"intrinsics": self.intrinsics.to_dict(), **self.plane_truth()},
            "objects": [o.truth() for o in self.objects],
        }
