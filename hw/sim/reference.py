"""The sensor model in plain numpy: an independent twin of ``_render.sense``.

Written the straightforward way (whole-image array operations), it is the
cross-check of the numba kernel in the tests and its baseline in
``benchmarks/sim_speed.py``. Same inputs, same random keys, same tables.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tofcell.hw.sim import _render


def sense_reference(
    t: NDArray[np.float64],
    cos: NDArray[np.float64],
    rho: NDArray[np.float64],
    ray_norm: NDArray[np.float64],
    illum: NDArray[np.float64],
    bias: NDArray[np.float64],
    tof: NDArray[np.float64],
    key: np.uint64,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Depth (z, m, NaN invalid) and amplitude (counts) from true ranges ``t`` (m)."""
    a1, a_min, _, sigma1, a_ref, expo, fly, edge, _, wig, wper, rmax = tof
    H, W = t.shape
    finite = np.isfinite(t)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(finite, t + bias, np.nan)
        a = np.where(finite, a1 * rho * np.maximum(cos, 1e-3) * illum / (r * r), 0.0)
        # the 4-neighbours in the kernel's order: up, down, left, right; first maximum wins
        rp = np.pad(r, 1, constant_values=np.nan)
        ap = np.pad(a, 1, constant_values=0.0)
        rn = np.stack([rp[:-2, 1:-1], rp[2:, 1:-1], rp[1:-1, :-2], rp[1:-1, 2:]])
        an = np.stack([ap[:-2, 1:-1], ap[2:, 1:-1], ap[1:-1, :-2], ap[1:-1, 2:]])
        jump = np.nan_to_num(np.abs(rn - r), nan=-1.0)
        k = np.argmax(jump, axis=0)
        best = np.take_along_axis(jump, k[None], 0)[0]
        r_n = np.take_along_axis(rn, k[None], 0)[0]
        a_n = np.take_along_axis(an, k[None], 0)[0]
        base = key + np.arange(H * W, dtype=np.uint64).reshape(H, W) * np.uint64(4)
        mixed = (best > edge) & (_render.uniform_array(base + np.uint64(2)) < fly)
        w = _render.uniform_array(base + np.uint64(3))
        wa, wb = w * a, (1.0 - w) * a_n
        r = np.where(mixed, (wa * r + wb * r_n) / (wa + wb), r)
        a = np.where(mixed, wa + wb, a)
        phase = r / wper
        r = r + wig * np.interp((phase - np.floor(phase)) * 4096.0, np.arange(4097), _render.SINE)
        mask = np.uint64(_render.NORMALS.size - 1)
        n1 = _render.NORMALS[_render.mix_array(base) & mask]
        n2 = _render.NORMALS[_render.mix_array(base + np.uint64(1)) & mask]
        sigma = sigma1 * (a_ref / np.maximum(a, 1e-9)) ** expo
        r_meas = r + sigma * n1
        a_meas = np.maximum(a + np.sqrt(a) * n2, 0.0)
        valid = finite & (a_meas >= a_min) & (r_meas > 0.05) & (r_meas <= rmax)
        depth = np.where(valid, r_meas / ray_norm, np.nan).astype(np.float32)
    return depth, np.where(finite, a_meas, 0.0).astype(np.float32)
