"""Numba kernels of the simulator (private: use :class:`hw.sim.cell.SimCell`).

Ray casting against closed primitives (box, cylinder, hemispherical shell) in
per-primitive pixel rectangles, then the ToF sensor model per pixel. Random
numbers come from a counter-based hash (splitmix64) of (seed, frame, pixel), so
a frame is a pure function of its inputs: deterministic and independent of the
order pixels are visited.

Scalar transcendental functions cost ~30 ns each on the cell computer, a large
share of the per-pixel budget at 30 fps, so Gaussian samples come from a fixed
table of 2**16 exact normals (Box-Muller, built once from the same hash; 256 KiB,
so it stays in cache) indexed by the hash, and the wiggling sine from a
4096-entry table with linear interpolation.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

BELT_ID = -1
RAIL_ID = -2
FLOOR_ID = -3
NONE_ID = -9

_INF = np.inf
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


@njit(cache=True, nogil=True, inline="always")
def _mix(x: np.uint64) -> np.uint64:
    z = x + _GOLDEN
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


@njit(cache=True, nogil=True, inline="always")
def _uniform(key: np.uint64) -> float:
    """Uniform in (0, 1) from a 64-bit key."""
    return (float(_mix(key) >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)


def mix_array(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser over a uint64 array (the numpy twin of ``_mix``)."""
    with np.errstate(over="ignore"):
        z = x + _GOLDEN
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
        return z ^ (z >> np.uint64(31))


def uniform_array(keys: np.ndarray) -> np.ndarray:
    """Uniforms in (0, 1) from uint64 keys (the numpy twin of ``_uniform``)."""
    return ((mix_array(keys) >> np.uint64(11)).astype(np.float64) + 0.5) / 9007199254740992.0


def _normal_table(bits: int = 16) -> np.ndarray:
    """2**bits standard normal samples, a pure function of ``bits`` (no global RNG)."""
    i = np.arange(1 << bits, dtype=np.uint64)
    u1 = uniform_array(np.uint64(2) * i)
    u2 = uniform_array(np.uint64(2) * i + np.uint64(1))
    return (np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)).astype(np.float32)


NORMALS = _normal_table()
_NORMAL_MASK = np.uint64(NORMALS.size - 1)
SINE = np.sin(np.linspace(0.0, 2.0 * np.pi, 4097))
#: multipath reaches this many decay lengths (exp(-4) = 1.8 % of its peak)
MP_REACH = 4.0
EXPNEG = np.exp(-np.linspace(0.0, MP_REACH, 4097))


@njit(cache=True, nogil=True, inline="always")
def _normal(key: np.uint64, table: np.ndarray) -> float:
    return table[_mix(key) & _NORMAL_MASK]


@njit(cache=True, nogil=True, inline="always")
def _sin2pi(x: float, table: np.ndarray) -> float:
    """sin(2 pi x) by table interpolation (error < 3e-7)."""
    f = (x - math.floor(x)) * 4096.0
    i = int(f)
    w = f - i
    return table[i] * (1.0 - w) + table[i + 1] * w


@njit(cache=True, nogil=True, inline="always")
def _expneg(x: float, table: np.ndarray) -> float:
    """exp(-x) for 0 <= x < MP_REACH by table interpolation (0 beyond)."""
    if x >= MP_REACH:
        return 0.0
    f = x * (4096.0 / MP_REACH)
    i = int(f)
    w = f - i
    return table[i] * (1.0 - w) + table[i + 1] * w


@njit(cache=True, nogil=True)
def frame_key(seed: int, frame: int) -> np.uint64:
    return _mix(np.uint64(seed) ^ _mix(np.uint64(frame) * _GOLDEN))


@njit(cache=True, nogil=True, inline="always")
def _hit_box(ox, oy, oz, dx, dy, dz, hx, hy, hz):
    tmin = -_INF
    tmax = _INF
    axis = -1
    o = (ox, oy, oz)
    d = (dx, dy, dz)
    h = (hx, hy, hz)
    for i in range(3):
        if abs(d[i]) < 1e-15:
            if abs(o[i]) > h[i]:
                return _INF, 0.0, 0.0, 0.0
        else:
            t1 = (-h[i] - o[i]) / d[i]
            t2 = (h[i] - o[i]) / d[i]
            if t1 > t2:
                t1, t2 = t2, t1
            if t1 > tmin:
                tmin = t1
                axis = i
            if t2 < tmax:
                tmax = t2
            if tmin > tmax:
                return _INF, 0.0, 0.0, 0.0
    if tmin <= 0.0 or axis < 0:
        return _INF, 0.0, 0.0, 0.0
    s = -1.0 if d[axis] > 0 else 1.0
    if axis == 0:
        return tmin, s, 0.0, 0.0
    if axis == 1:
        return tmin, 0.0, s, 0.0
    return tmin, 0.0, 0.0, s


@njit(cache=True, nogil=True, inline="always")
def _hit_cylinder(ox, oy, oz, dx, dy, dz, r, hl):
    best = _INF
    nx = 0.0
    ny = 0.0
    nz = 0.0
    a = dx * dx + dy * dy
    if a > 1e-18:
        b = 2.0 * (ox * dx + oy * dy)
        c = ox * ox + oy * oy - r * r
        disc = b * b - 4.0 * a * c
        if disc >= 0.0:
            sq = math.sqrt(disc)
            for t in ((-b - sq) / (2.0 * a), (-b + sq) / (2.0 * a)):
                if 0.0 < t < best:
                    z = oz + t * dz
                    if abs(z) <= hl:
                        best = t
                        nx = (ox + t * dx) / r
                        ny = (oy + t * dy) / r
                        nz = 0.0
    if abs(dz) > 1e-18:
        for zc in (-hl, hl):
            t = (zc - oz) / dz
            if 0.0 < t < best:
                x = ox + t * dx
                y = oy + t * dy
                if x * x + y * y <= r * r:
                    best = t
                    nx = 0.0
                    ny = 0.0
                    nz = 1.0 if zc > 0 else -1.0
    return best, nx, ny, nz


@njit(cache=True, nogil=True, inline="always")
def _hit_hemishell(ox, oy, oz, dx, dy, dz, ro, ri):
    best = _INF
    nx = 0.0
    ny = 0.0
    nz = 0.0
    b = ox * dx + oy * dy + oz * dz  # d is unit length
    for rad in (ro, ri):
        if rad <= 0.0:
            continue
        c = ox * ox + oy * oy + oz * oz - rad * rad
        disc = b * b - c
        if disc < 0.0:
            continue
        sq = math.sqrt(disc)
        for t in (-b - sq, -b + sq):
            if 0.0 < t < best:
                z = oz + t * dz
                if z >= 0.0:
                    best = t
                    nx = (ox + t * dx) / rad
                    ny = (oy + t * dy) / rad
                    nz = z / rad
    if abs(dz) > 1e-18:
        t = -oz / dz
        if 0.0 < t < best:
            x = ox + t * dx
            y = oy + t * dy
            q = x * x + y * y
            if ri * ri <= q <= ro * ro:
                best = t
                nx = 0.0
                ny = 0.0
                nz = -1.0
    return best, nx, ny, nz


@njit(cache=True, nogil=True)
def cast_primitives(
    dirs,
    kind,
    R_lc,
    o_l,
    params,
    rect,
    refl,
    obj,
    t_buf,
    cos_buf,
    rho_buf,
    id_buf,
):
    """Nearest hit of every pixel ray (camera frame, unit ``dirs`` (H, W, 3)) with the
    primitives, each tested only inside its pixel rectangle ``rect[k] = u0, u1, v0, v1``.
    Buffers hold the background already and are updated where a primitive is nearer."""
    for k in range(kind.shape[0]):
        R = R_lc[k]
        ox = o_l[k, 0]
        oy = o_l[k, 1]
        oz = o_l[k, 2]
        p0 = params[k, 0]
        p1 = params[k, 1]
        p2 = params[k, 2]
        kk = kind[k]
        for v in range(rect[k, 2], rect[k, 3]):
            for u in range(rect[k, 0], rect[k, 1]):
                wx = dirs[v, u, 0]
                wy = dirs[v, u, 1]
                wz = dirs[v, u, 2]
                dx = R[0, 0] * wx + R[0, 1] * wy + R[0, 2] * wz
                dy = R[1, 0] * wx + R[1, 1] * wy + R[1, 2] * wz
                dz = R[2, 0] * wx + R[2, 1] * wy + R[2, 2] * wz
                if kk == 0:
                    t, nx, ny, nz = _hit_box(ox, oy, oz, dx, dy, dz, p0, p1, p2)
                elif kk == 1:
                    t, nx, ny, nz = _hit_cylinder(ox, oy, oz, dx, dy, dz, p0, p1)
                else:
                    t, nx, ny, nz = _hit_hemishell(ox, oy, oz, dx, dy, dz, p0, p1)
                if t < t_buf[v, u]:
                    t_buf[v, u] = t
                    cos_buf[v, u] = abs(nx * dx + ny * dy + nz * dz)
                    rho_buf[v, u] = refl[k]
                    id_buf[v, u] = obj[k]


_FAST = {"contract", "arcp", "afn", "reassoc"}  # no nnan/ninf: NaN tests must stay


@njit(cache=True, nogil=True, fastmath=_FAST)
def add_multipath(rect, obj, belt_xy, id_buf, lam, expneg, bias):
    """Add each object's multipath range bias to the belt pixels of its rectangle.

    ``obj`` rows: cx, cy, cos_yaw, sin_yaw, half_length, half_width, bias_m at the
    foot of the object; it decays as exp(-d / lam) with the distance d (m) from
    the object's footprint rectangle.
    """
    for j in range(obj.shape[0]):
        cx = obj[j, 0]
        cy = obj[j, 1]
        c = obj[j, 2]
        s = obj[j, 3]
        hl = obj[j, 4]
        hw = obj[j, 5]
        w = obj[j, 6]
        for v in range(rect[j, 2], rect[j, 3]):
            for u in range(rect[j, 0], rect[j, 1]):
                if id_buf[v, u] != BELT_ID:
                    continue
                ex = belt_xy[v, u, 0] - cx
                ey = belt_xy[v, u, 1] - cy
                qx = max(abs(c * ex + s * ey) - hl, 0.0)
                qy = max(abs(-s * ex + c * ey) - hw, 0.0)
                bias[v, u] += w * _expneg(math.sqrt(qx * qx + qy * qy) / lam, expneg)


@njit(cache=True, nogil=True, fastmath=_FAST)
def sense(
    t_buf,
    cos_buf,
    rho_buf,
    id_buf,
    ray_norm,
    illum,
    bias,
    tof,
    key,
    normals,
    sine,
    r_work,
    a_work,
    out_depth,
    out_amp,
):
    """ToF sensor model: amplitude, mixed pixels, wiggling, noise, invalidation.

    ``bias`` is the multipath range bias (m) per pixel, ``illum`` the illumination
    falloff cos(alpha)**n per pixel.
    ``tof`` = [amplitude_1m, amplitude_min, falloff, sigma_1m_m, a_ref, exponent,
    flying_share, edge_m, mp_length_m, wiggle_m, wiggle_period_m, max_range_m].
    Writes z-depth (m, NaN invalid) and amplitude (counts) as float32.
    """
    H, W = t_buf.shape
    a1 = tof[0]
    a_min = tof[1]
    sigma1 = tof[3]
    a_ref = tof[4]
    expo = tof[5]
    fly = tof[6]
    edge = tof[7]
    wig = tof[9]
    wper = tof[10]
    rmax = tof[11]
    for v in range(H):
        for u in range(W):
            r = t_buf[v, u]
            if not np.isfinite(r):
                r_work[v, u] = np.nan
                a_work[v, u] = 0.0
                continue
            r += bias[v, u]
            a_work[v, u] = a1 * rho_buf[v, u] * max(cos_buf[v, u], 1e-3) * illum[v, u] / (r * r)
            r_work[v, u] = r
    for v in range(H):
        for u in range(W):
            i = v * W + u
            base = key + np.uint64(i) * np.uint64(4)
            r = r_work[v, u]
            a = a_work[v, u]
            if not np.isfinite(r):
                out_depth[v, u] = np.nan
                out_amp[v, u] = 0.0
                continue
            # mixed ("flying") pixel: amplitude-weighted mix with the farthest 4-neighbour
            best = 0.0
            rn = r
            an = a
            for q in range(4):
                vv = v + (q == 1) - (q == 0)
                uu = u + (q == 3) - (q == 2)
                if 0 <= vv < H and 0 <= uu < W:
                    r2 = r_work[vv, uu]
                    if abs(r2 - r) > best:  # False for NaN
                        best = abs(r2 - r)
                        rn = r2
                        an = a_work[vv, uu]
            if best > edge and _uniform(base + np.uint64(2)) < fly:
                w = _uniform(base + np.uint64(3))
                wa = w * a
                wb = (1.0 - w) * an
                r = (wa * r + wb * rn) / (wa + wb)
                a = wa + wb
            r += wig * _sin2pi(r / wper, sine)
            n1 = _normal(base, normals)
            n2 = _normal(base + np.uint64(1), normals)
            if expo == 0.5:
                sigma = sigma1 * math.sqrt(a_ref / max(a, 1e-9))
            else:
                sigma = sigma1 * math.exp(expo * math.log(a_ref / max(a, 1e-9)))
            r_meas = r + sigma * n1
            a_meas = max(a + math.sqrt(a) * n2, 0.0)
            out_amp[v, u] = a_meas
            if a_meas < a_min or r_meas <= 0.05 or r_meas > rmax:
                out_depth[v, u] = np.nan
            else:
                out_depth[v, u] = r_meas / ray_norm[v, u]
