"""The simulated conveyor cell: scene geometry, per-frame rendering and ground truth."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from hw.intrinsics import Intrinsics
from hw.sim import _render
from hw.sim.scenario import PlacedObject, Scenario, generate_objects
from hw.sim.shapes import BOX

_EDGE_SAMPLES = 12


class SimCell:
    """Renders frames of a scenario.

    ``render(i)`` returns the depth (z, metres, float32, NaN invalid) and amplitude
    (counts, float32) of frame ``i`` (time ``i / fps``); the same (scenario, seed, i)
    always gives the same bytes. ``truth(i)`` gives what is in the cell then.
    """

    def __init__(self, scenario: Scenario, seed: int = 0) -> None:
        self.scenario = scenario
        self.seed = int(seed)
        self.intrinsics: Intrinsics = scenario.camera.intrinsics()
        self.objects: list[PlacedObject] = generate_objects(scenario, self.seed)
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
        self._r_work = np.empty((H, W))
        self._a_work = np.empty((H, W))

    # -- geometry ----------------------------------------------------------------------
    def _prims_in_camera(
        self,
        kinds: NDArray[np.int64],
        R_w: NDArray[np.float64],
        c_w: NDArray[np.float64],
        radius: NDArray[np.float64],
        full: bool = False,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
        """Primitive rotations (local_from_camera), ray origins in local frames and pixel rects."""
        R_cw = self._R_wc.T
        c_c = (c_w - self._cam) @ R_cw.T  # (n, 3) centres in camera frame
        R_lc = np.einsum("nji,jk->nik", R_w, self._R_wc)  # R_w^T @ R_wc
        o_l = -np.einsum("nij,nj->ni", R_lc, c_c)
        H, W = self.intrinsics.shape
        rect = np.zeros((len(kinds), 4), dtype=np.int64)
        rect[:, 1] = W
        rect[:, 3] = H
        if full:
            return R_lc, o_l, rect
        s = np.array([-1.0, 1.0])
        corners = c_c[:, None, :] + radius[:, None, None] * np.stack(
            np.meshgrid(s, s, s, indexing="ij"), -1
        ).reshape(1, 8, 3)
        z = corners[..., 2]
        ok = z.min(axis=1) > 1e-3
        xn = np.where(ok[:, None], corners[..., 0] / np.where(ok[:, None], z, 1.0), 0.0)
        yn = np.where(ok[:, None], corners[..., 1] / np.where(ok[:, None], z, 1.0), 0.0)
        x0, x1, y0, y1 = xn.min(1), xn.max(1), yn.min(1), yn.max(1)
        f = np.linspace(0.0, 1.0, _EDGE_SAMPLES)
        for k in np.flatnonzero(ok):
            xs = np.concatenate(
                [
                    x0[k] + (x1[k] - x0[k]) * f,
                    np.full_like(f, x1[k]),
                    x1[k] - (x1[k] - x0[k]) * f,
                    np.full_like(f, x0[k]),
                ]
            )
            ys = np.concatenate(
                [
                    np.full_like(f, y0[k]),
                    y0[k] + (y1[k] - y0[k]) * f,
                    np.full_like(f, y1[k]),
                    y1[k] - (y1[k] - y0[k]) * f,
                ]
            )
            uv = self.intrinsics.project(np.stack([xs, ys, np.ones_like(xs)], axis=1))
            rect[k] = (
                max(0, int(np.floor(uv[:, 0].min())) - 2),
                min(W, int(np.ceil(uv[:, 0].max())) + 3),
                max(0, int(np.floor(uv[:, 1].min())) - 2),
                min(H, int(np.ceil(uv[:, 1].max())) + 3),
            )
        rect[:, 1] = np.maximum(rect[:, 1], rect[:, 0])
        rect[:, 3] = np.maximum(rect[:, 3], rect[:, 2])
        return R_lc, o_l, rect

    def _render_background(self) -> None:
        b = self.scenario.belt
        H, W = self.intrinsics.shape
        hw = b.width_m / 2
        far = 50.0
        # belt slab (top face z = 0), two rails, floor; ids say which surface a pixel sees
        c = np.array(
            [
                [0.0, 0.0, -0.01],
                [0.0, hw + b.rail_width_m / 2, (b.rail_height_m - b.floor_depth_m) / 2],
                [0.0, -hw - b.rail_width_m / 2, (b.rail_height_m - b.floor_depth_m) / 2],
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
        R_lc, o_l, rect = self._prims_in_camera(kinds, R_w, c, np.zeros(4), full=True)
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
        self._bg_bias = np.where(belt, rail_w * np.exp(-dist / tof.multipath_length_m), 0.0)
        self._belt_xy = np.ascontiguousarray(np.where(belt[..., None], p[..., :2], 0.0))
        self._bg = (t, cos, rho, sid)

    # -- frames --------------------------------------------------------------------------
    def time_s(self, index: int) -> float:
        return index / self.scenario.fps

    def objects_at(self, t_s: float) -> list[tuple[PlacedObject, float]]:
        """Objects on the belt between the spawn and exit lines at time ``t_s``, with x."""
        st = self.scenario.stream
        v = self.scenario.belt.speed_m_s
        out = []
        for o in self.objects:
            x = o.x_at(t_s, st.spawn_x_m, v)
            if st.spawn_x_m <= x <= st.exit_x_m:
                out.append((o, x))
        return out

    def render(self, index: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        H, W = self.intrinsics.shape
        present = self.objects_at(self.time_s(index))
        t_bg, cos_bg, rho_bg, id_bg = self._bg
        np.copyto(self._t, t_bg)
        np.copyto(self._cos, cos_bg)
        np.copyto(self._rho, rho_bg)
        np.copyto(self._id, id_bg)
        obj_mp = np.zeros((len(present), 7))
        if present:
            kinds = np.concatenate([o.prim_kind for o, _ in present])
            R_w = np.concatenate([o.prim_R for o, _ in present])
            c_w = np.concatenate([o.prim_offset + np.array([x, o.y_m, 0.0]) for o, x in present])
            params = np.concatenate([o.prim_params for o, _ in present])
            radius = np.concatenate([o.prim_radius for o, _ in present])
            refl = np.concatenate([np.full(len(o.prim_kind), o.reflectivity) for o, _ in present])
            ids = np.concatenate(
                [np.full(len(o.prim_kind), o.id, dtype=np.int64) for o, _ in present]
            )
            R_lc, o_l, rect = self._prims_in_camera(kinds, R_w, c_w, radius)
            _render.cast_primitives(
                self._dirs,
                kinds,
                np.ascontiguousarray(R_lc),
                np.ascontiguousarray(o_l),
                params,
                rect,
                refl,
                ids,
                self._t,
                self._cos,
                self._rho,
                self._id,
            )
            mp = self.scenario.tof.multipath_mm * 1e-3
            for j, (o, x) in enumerate(present):
                a = np.radians(o.yaw_deg)
                obj_mp[j] = (
                    x,
                    o.y_m,
                    np.cos(a),
                    np.sin(a),
                    o.size_m[0] / 2,
                    o.size_m[1] / 2,
                    mp * (o.size_m[2] / 0.1) * (o.reflectivity / 0.5),
                )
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
            self._belt_xy,
            self._bg_bias,
            obj_mp,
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
