"""Cutting components that hold several objects apart: at height steps between
plateaus (:func:`split_on_steps`), and at a reflectance seam between two boxes of
one height (:func:`split_on_seam`).

A component holding two or more flat plateaus (each at least
``plateau_min_width_m`` wide, ``plateau_min_area_m2`` large and
``plateau_min_height_m`` high) separated by steps of more than ``step_m`` is cut
between them. Thin walls, low bases and curved tops are never plateaus, so a
U-channel or a rod on washers stays whole.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from tofcell.app.vision import _split
from tofcell.app.vision.config import SeamConfig, SplitConfig
from tofcell.app.vision.segment import label_bounds

#: (the component's bounding window, the piece's mask in that window)
_Piece = tuple[tuple[slice, slice], NDArray[np.bool_]]


def split_on_steps(
    labels: NDArray[np.int32],
    n: int,
    height_m: NDArray[np.float64],
    cell_m: float,
    split: SplitConfig,
    seam: SeamConfig,
    reflectance: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.int32], int]:
    """Cut components that hold several plateaus apart at the height steps between them.

    In each component, cells with a 4-neighbour of the same component more than
    ``step_m`` higher or lower are step cells; the rest fall into connected pieces. A
    piece is a plateau when it is wide, large, high and flat enough (see
    :class:`SplitConfig`; level and flatness are the piece's mean and standard
    deviation). With two or more plateaus, every cell of the component goes to the
    plateau whose level is nearest its own height among the plateaus within
    ``assign_cells`` cells, else to the nearest plateau. A component with one plateau
    large enough for two boxes is cut where the amplitude shows a seam
    (:func:`split_on_seam`), given ``reflectance``, the grid of mean reflectance per
    cell. Returns new labels 1..n'.
    """
    c = cell_m
    h = np.nan_to_num(height_m, nan=0.0)
    plateaus = _plateaus(labels, n, h, cell_m, split)
    remap = np.zeros(n + 1, dtype=np.int32)
    cuts: list[tuple[int, int, tuple[slice, slice], list[NDArray[np.bool_]], bool]] = []
    k = 0
    for lab in range(1, n + 1):
        pieces = plateaus.get(lab, [])
        by_seam = False
        window = pieces[0][0] if pieces else (slice(0, 0), slice(0, 0))
        masks = [m for _, m in pieces]
        if (
            len(masks) == 1
            and reflectance is not None
            and masks[0].sum() * c * c >= 2 * (split.plateau_min_area_m2)
        ):
            halves = split_on_seam(masks[0], reflectance[window], cell_m, split, seam)
            if halves:
                masks, by_seam = halves, True
        if len(masks) < 2:
            k += 1
            remap[lab] = k
            continue
        cuts.append((lab, k, window, masks, by_seam))
        k += len(masks)
    out = remap[labels]
    for lab, k0, window, masks, by_seam in cuts:
        comp = labels[window] == lab
        hc = h[window]
        levels = np.array([float(np.median(hc[p])) for p in masks])
        dists = np.stack(
            [cv2.distanceTransform((~p).astype(np.uint8), cv2.DIST_L2, 3) for p in masks]
        )
        err = np.abs(hc[None] - levels[:, None, None])
        score = (
            np.where(dists <= split.assign_cells, err, np.inf)
            if not by_seam
            else np.full(err.shape, np.inf)
        )
        choice = np.where(
            np.isfinite(score.min(axis=0)), score.argmin(axis=0), dists.argmin(axis=0)
        )
        view = out[window]
        for j in range(len(masks)):
            view[comp & (choice == j)] = k0 + 1 + j
    return out, k


def split_on_seam(
    plateau: NDArray[np.bool_],
    reflectance: NDArray[np.float64],
    cell_m: float,
    split: SplitConfig,
    seam: SeamConfig,
) -> list[NDArray[np.bool_]]:
    """Two boxes of one height side by side, told apart by the amplitude.

    The plateau's cells are split at the reflectance threshold that best separates
    two classes (Otsu); it is a seam when the classes differ by ``seam.contrast``
    (ratio of medians), each is one connected (its largest piece holds
    ``seam.min_piece_share`` of it), rectangular (fill >= ``seam.min_fill``), wide and
    large enough piece (the plateau limits of ``split``), and the contrast is a step
    at the boundary between them: the cells within ``seam.band_cells`` of it differ
    by ``seam.contrast`` too (a smooth change of amplitude along a long object, from
    the illumination falling off towards the image corners, is not a seam). Returns
    the two pieces, or [] where the sensor shows no seam (boxes of about the same
    reflectivity are not told apart).
    """
    ok = plateau & np.isfinite(reflectance)
    vals = reflectance[ok]
    if vals.size < seam.min_cells or vals.max() < seam.contrast * vals.min():
        return []  # (the medians of two classes lie between the extremes)
    vals = np.sort(vals)
    # Otsu on the sorted values: the split i maximising i (n - i) (mean_hi - mean_lo)^2
    n = vals.size
    csum = np.cumsum(vals)
    i = np.arange(1, n)
    m_lo = csum[:-1] / i
    m_hi = (csum[-1] - csum[:-1]) / (n - i)
    thr = float(vals[int(np.argmax(i * (n - i) * (m_hi - m_lo) ** 2))])
    lo_m = ok & (reflectance <= thr)
    hi_m = ok & (reflectance > thr)
    if np.median(reflectance[hi_m]) < seam.contrast * np.median(reflectance[lo_m]):
        return []
    out = []
    c = cell_m
    for g in (lo_m, hi_m):
        m, lab, stats, _ = cv2.connectedComponentsWithStats(g.astype(np.uint8), connectivity=4)
        if m < 2:
            return []
        big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        piece = lab == big
        area = int(stats[big, cv2.CC_STAT_AREA])
        if area < seam.min_piece_share * g.sum() or area * c * c < split.plateau_min_area_m2:
            return []
        (_, _), (w1, w2), _ = cv2.minAreaRect(np.argwhere(piece).astype(np.float32))
        if min(w1, w2) * c < split.plateau_min_width_m or area < seam.min_fill * (w1 + 1) * (
            w2 + 1
        ):
            return []
        out.append(piece)
    k = 2 * seam.band_cells + 1
    near = np.ones((k, k), np.uint8)
    lo_band = out[0] & cv2.dilate(out[1].astype(np.uint8), near).astype(bool)
    hi_band = out[1] & cv2.dilate(out[0].astype(np.uint8), near).astype(bool)
    if np.median(reflectance[hi_band]) < seam.contrast * np.median(reflectance[lo_band]):
        return []
    return out


def _plateaus(
    labels: NDArray[np.int32], n: int, h: NDArray[np.float64], cell_m: float, split: SplitConfig
) -> dict[int, list[_Piece]]:
    """The flat, wide, high pieces between the height steps of every component, by
    component: (the component's bounding window, the piece's mask in that window)."""
    c = cell_m
    lab = np.ascontiguousarray(labels, dtype=np.int32)
    step = _split.step_cells(lab, h, split.step_m)
    rest = ((lab > 0) & ~step).astype(np.uint8)
    m, plab = cv2.connectedComponents(rest, connectivity=4)
    if m < 2:
        return {}
    area, s1, s2, comp_of = _split.piece_moments(np.asarray(plab, dtype=np.int32), lab, h, m)
    area[0] = 1.0  # (the background, never a plateau)
    mean = s1 / area
    std = np.sqrt(np.maximum(s2 / area - mean * mean, 0.0))
    ok = (
        (area * c * c >= split.plateau_min_area_m2)
        & (mean >= split.plateau_min_height_m)
        & (std <= split.plateau_flat_m)
    )
    ok[0] = False
    cand = np.flatnonzero(ok)
    if cand.size == 0:
        return {}
    bounds = label_bounds(lab, n)
    out: dict[int, list[_Piece]] = {}
    for p in cand.tolist():
        comp = int(comp_of[p])
        i0, i1, j0, j1 = bounds[comp]
        window = (slice(i0, i1), slice(j0, j1))
        piece = plab[window] == p
        (_, _), (w1, w2), _ = cv2.minAreaRect(np.argwhere(piece).astype(np.float32))
        if min(w1, w2) * c < split.plateau_min_width_m:
            continue
        out.setdefault(comp, []).append((window, piece))
    return out
