"""The dimension model: per class, the length, width and height its family can have.

A class is taught with a few objects of one family (the same tool in several sizes,
the simulator's +-15 %) lying in one or more stable poses. The model learns, per
class and pose, a per-axis range [lo, hi] (m) that extrapolates the taught examples
to the family, and one **open-set margin** chosen on held-out teaching tracks:

1. **Poses**: a class's taught tracks (their fused length, width, height) grouped by
   single linkage: two tracks are one pose when every axis differs by less than
   ``POSE_LINK`` (relative to the smaller). 0.35: members of a +-15 % family differ by
   at most 1.15 / 0.85 - 1 = 35 %; the poses of one tool differ by far more on at
   least one axis (a helmet upright and on its side, a panel face up and on edge).
2. **Family range** of a pose: per axis its mid-range (the tracks' (min + max) / 2:
   from few draws of a uniform family a far steadier centre than either end) +- the
   class's relative half-width times it, or the pose's own unbiased half-range
   where that is wider (an axis whose measured extent depends on the view more than
   the family's sizes vary: a dome on its side), and never less than ``FLOOR_M`` (a
   class taught at one size would else get its measurement scatter). The class's
   half-width is the median, over its poses of n >= 2 tracks and their axes,
   of the unbiased half-range of n uniform draws, (max - min) (n + 1) / (n - 1) / 2,
   relative to the mid-range (a family's sizes vary by a share, not by millimetres);
   a class without a pose seen twice gets the median over all classes, else
   ``SINGLE_HALF_WIDTH``. (The per-pose ends themselves, from 6 tracks, scatter by a
   third of the family's half-range: too loose a guide to its ends.)
3. **Open-set margin**, in units of each axis's half-range (a family's spread is
   relative: a 400 mm panel's +-15 % is 60 mm, a 40 mm height's 6 mm; at least
   ``FLOOR_M``, the measurement's resolution), chosen by leave-one-track-out over the
   teaching tracks: each track of a pose of at least three is held out, the model is
   refitted without it, and its *excess* is how far it lies outside its class's
   ranges (the worst axis, in those units); the impostors are every track of another
   class against this class's ranges. The margin is the smallest of ``MARGIN_GRID``
   that maximises min(held-out taught tracks accepted, ``ACCEPT_TARGET``) - impostors
   accepted (each a share: Youden's J with the taught side capped): the smallest
   margin that keeps ``ACCEPT_TARGET`` of the held-out taught tracks, unless
   impostors come in first. The cap: a held-out track is judged against a range from
   one track fewer than the final model has (leave-one-out is pessimistic), and the
   largest of a few dozen excesses is one draw's bad luck, not the family's spread.
   The held-out tracks carry the view-dependence of the measured extents (each track
   was measured from other positions in the view); the impostors stand for shapes the
   model never saw.

4. **The family's ends**: leave-one-track-out keeps *random* members of a family;
   its ends lie further out than a handful of draws reaches, and a class taught at
   +-15 % sizes must be recognised at its extremes. So a class's ranges are widened
   until they reach, with the margin, what its ends need for its tracks per pose
   (:func:`edge_margin`, a seeded simulation of this very fit: 0.47 half-ranges for
   two poses of five tracks, 0.29 for two of eight, 0.28 for one of ten), short of
   the nearest impostor (another class's track) beyond the margin. A class whose
   margin already reaches that is not widened.

An object is accepted for a class when, for one of its poses, every axis lies within
[lo - m h, hi + m h], m the margin and h = max((hi - lo) / 2, ``FLOOR_M``). The live
system checks a track's dimensions, fused over its views. One view's own dimensions
scatter more (a single frame's extents, an edge half in a pixel): for a check of one
view the ranges are first widened by the class's **view spread**, per axis the
``VIEW_QUANTILE`` of how far its teaching views' dimensions lay from their track's.
The arrays (per class (p, 3) lo and hi, (3,) view spread) and the margin are what
:mod:`models.store` saves.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: two tracks are one pose when every axis differs by less than this (relative)
POSE_LINK = 0.35
#: the relative half-width of a class when no class has a pose seen twice
SINGLE_HALF_WIDTH = 0.15
#: open-set margins tried (in half-ranges of an axis)
MARGIN_GRID = tuple(i * 0.05 for i in range(0, 41))
#: share of held-out taught tracks the margin is to keep (see the module docstring)
ACCEPT_TARGET = 0.95
#: the least half-range of a pose's range on any axis (m), and the least unit the margin
#: counts in: the measurement's resolution (the pipeline measures a box to about 2 mm
#: at 640x480, 5 mm at 320x240); a pose taught at one size gets at least +-3 mm
FLOOR_M = 0.003
#: the quantile of a view's |dimensions - its track's| that makes a class's view spread
VIEW_QUANTILE = 0.95
#: draws of the family simulation that gives the margin its ends need (:func:`edge_margin`)
EDGE_DRAWS = 4000


@dataclass
class DimsModel:
    """Per class the poses' ranges (m), and the open-set margin (in half-ranges)."""

    lo_m: list[NDArray[np.float64]]  # per class (p_k, 3)
    hi_m: list[NDArray[np.float64]]
    margin: float
    #: how the margin was chosen (held-out acceptance per margin, ...), for the metadata
    info: dict[str, Any] = field(default_factory=dict)
    #: per class (3,) the view spread (m): how far one view's dimensions may lie from
    #: its track's (module docstring); None: zeros (a model without it)
    view_m: list[NDArray[np.float64]] | None = None

    def excess(self, k: int, dims_m: NDArray[np.float64], single_view: bool = False) -> float:
        """How far ``dims_m`` (length, width, height, m) lies outside the nearest pose of
        class ``k`` on its worst axis, in that axis's half-ranges (0 inside);
        ``single_view``: dimensions of one view, checked against ranges widened by the
        class's view spread."""
        lo, hi = self.lo_m[k], self.hi_m[k]
        if single_view and self.view_m is not None:
            lo, hi = lo - self.view_m[k], hi + self.view_m[k]
        return excess(lo, hi, dims_m)

    def accepts(self, k: int, dims_m: NDArray[np.float64], single_view: bool = False) -> bool:
        return self.excess(k, dims_m, single_view) <= self.margin + 1e-12


def excess(lo: NDArray[np.float64], hi: NDArray[np.float64], d: NDArray[np.float64]) -> float:
    """See :meth:`DimsModel.excess`; ``lo``, ``hi`` (p, 3)."""
    if lo.shape[0] == 0:
        return float("inf")
    out = np.maximum(np.maximum(lo - d, d - hi), 0.0)  # (p, 3)
    half = np.maximum(0.5 * (hi - lo), FLOOR_M)
    return float(np.min(np.max(out / half, axis=1)))


def poses(
    dims_m: NDArray[np.float64], link: float = POSE_LINK, abs_m: float = 0.0
) -> list[NDArray[np.int64]]:
    """Single-linkage groups (indices) of rows whose every axis differs by less than
    ``link`` times the smaller of the two plus ``abs_m`` (m); in order of their first
    row. The dimension model groups with ``link`` alone; the teaching coverage
    (:mod:`tofcell.app.coverage`) with its own finer link and a measurement tolerance."""
    n = dims_m.shape[0]
    label = np.arange(n)
    for i in range(n):
        for j in range(i + 1, n):
            a, b = dims_m[i], dims_m[j]
            near = np.abs(a - b) < link * np.maximum(np.minimum(a, b), 1e-6) + abs_m
            if np.all(near) and label[i] != label[j]:
                label[label == label[j]] = label[i]
    out: list[NDArray[np.int64]] = []
    for g in dict.fromkeys(label.tolist()):
        out.append(np.flatnonzero(label == g))
    return out


def _half_widths(d: NDArray[np.float64]) -> list[float]:
    """Per pose of two tracks or more and axis: the family's relative half-width, from
    the unbiased range of n uniform draws ((max - min) (n + 1) / (n - 1))."""
    hw: list[float] = []
    for g in poses(d):
        if len(g) < 2:
            continue
        x = d[g]
        mn, mx = x.min(axis=0), x.max(axis=0)
        half = 0.5 * (mx - mn) * (len(g) + 1) / (len(g) - 1)
        hw += list(half / np.maximum(0.5 * (mn + mx), 1e-6))
    return hw


def pooled_half_width(per_class: list[NDArray[np.float64]]) -> float:
    """Median relative half-width over every class's poses and axes
    (:func:`_half_widths`); :data:`SINGLE_HALF_WIDTH` without a pose seen twice."""
    hw = [h for d in per_class for h in _half_widths(d)]
    return float(np.median(hw)) if hw else SINGLE_HALF_WIDTH


def class_half_width(d: NDArray[np.float64], pooled: float) -> float:
    """The class's relative half-width: the median over its poses and axes, else
    ``pooled``."""
    hw = _half_widths(d)
    return float(np.median(hw)) if hw else pooled


def _ranges(
    dims_m: NDArray[np.float64], pooled: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Family ranges (lo, hi), (p, 3) each, of one class's tracks: per pose its
    mid-range (the best centre of a uniform family from few draws) +- the class's
    relative half-width, or the pose's own unbiased half-range where that is wider
    (an axis whose measurement depends on the view more than the family varies)."""
    h = class_half_width(dims_m, pooled)
    lo, hi = [], []
    for g in poses(dims_m):
        x = dims_m[g]
        mn, mx = x.min(axis=0), x.max(axis=0)
        mid = 0.5 * (mn + mx)
        own = 0.5 * (mx - mn) * ((len(g) + 1) / (len(g) - 1) if len(g) >= 2 else 1.0)
        # never narrower than the measurement: a class taught with one object (or one
        # size) would otherwise get its measurement scatter as its range
        half = np.maximum(np.maximum(h * mid, own), FLOOR_M)
        lo.append(mid - half)
        hi.append(mid + half)
    return np.array(lo).reshape(-1, 3), np.array(hi).reshape(-1, 3)


def view_spread(deviations_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """A class's view spread (3,) from its views' |dimensions - their track's| (n, 3):
    the :data:`VIEW_QUANTILE` per axis (zeros without views)."""
    d = np.abs(np.asarray(deviations_m, dtype=np.float64).reshape(-1, 3))
    if d.shape[0] == 0:
        return np.zeros(3)
    return np.asarray(np.quantile(d, VIEW_QUANTILE, axis=0), dtype=np.float64)


def fit_dims_model(
    per_class: list[NDArray[np.float64]],
    margin: float | None = None,
    view_deviations_m: list[NDArray[np.float64]] | None = None,
) -> DimsModel:
    """The dimension model of classes taught with the tracks ``per_class[k]`` ((n_k, 3)
    length, width, height in m). ``margin`` None: chosen by leave-one-track-out
    (module docstring); else given (in half-ranges). ``view_deviations_m[k]`` (n, 3):
    class k's teaching views' dimensions minus their track's (the view spread; None:
    none)."""
    per_class = [np.asarray(d, dtype=np.float64).reshape(-1, 3) for d in per_class]
    pooled = pooled_half_width(per_class)
    rng = [_ranges(d, pooled) for d in per_class]
    info: dict[str, Any] = {
        "pose_link": POSE_LINK,
        "half_width": [class_half_width(d, pooled) for d in per_class],
    }
    imp = impostor_excesses(per_class, rng)
    if margin is None:
        margin, info["margin_choice"] = choose_margin(per_class, pooled, imp)
    rng, info["ends_margin"] = _widen_for_ends(per_class, rng, float(margin), imp)
    view = None if view_deviations_m is None else [view_spread(d) for d in view_deviations_m]
    return DimsModel([r[0] for r in rng], [r[1] for r in rng], float(margin), info, view)


def impostor_excesses(
    per_class: list[NDArray[np.float64]],
    rng: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
) -> list[NDArray[np.float64]]:
    """Per class k, the excess against its ranges ``rng[k]`` of every other class's
    track: the impostors of the margin's choice and of the widening for the ends."""
    return [
        np.array([excess(lo, hi, row) for j, d in enumerate(per_class) if j != k for row in d])
        for k, (lo, hi) in enumerate(rng)
    ]


def _widen_for_ends(
    per_class: list[NDArray[np.float64]],
    rng: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
    margin: float,
    impostors: list[NDArray[np.float64]],
) -> tuple[list[tuple[NDArray[np.float64], NDArray[np.float64]]], list[float]]:
    """Each class's ranges widened so that with ``margin`` they accept up to what its
    family's ends need (:func:`edge_margin` of its tracks per pose), short of the
    nearest impostor beyond ``margin`` (module docstring, 4); and per class the excess
    it now accepts up to (in its unwidened half-ranges)."""
    out, reach = [], []
    for k, (lo, hi) in enumerate(rng):
        target = max(margin, edge_margin(tuple(len(g) for g in poses(per_class[k]))))
        imp = impostors[k]
        beyond = imp[imp > margin + 1e-12]
        if beyond.size:  # stop halfway to the nearest impostor
            target = min(target, 0.5 * (margin + float(beyond.min())))
        target = max(target, margin)
        # a range widened by delta half-ranges h has half-range h (1 + delta): with the
        # margin m it reaches delta + m (1 + delta) = target
        delta = (target - margin) / (1.0 + margin)
        h = np.maximum(0.5 * (hi - lo), FLOOR_M)
        out.append((lo - delta * h, hi + delta * h))
        reach.append(float(target))
    return out, reach


@functools.lru_cache(maxsize=256)
def edge_margin(pose_sizes: tuple[int, ...]) -> float:
    """How far (in half-ranges) the **ends** of a uniform family lie outside the
    unwidened fit of a class taught with ``pose_sizes`` tracks per pose, at the
    :data:`ACCEPT_TARGET` quantile: the family simulated :data:`EDGE_DRAWS` times
    (seeded: deterministic) and fitted as :func:`_ranges` fits it before it widens
    (each pose's mid-range +- the class's median unbiased relative half-width, or the
    pose's own where wider); each axis's ends, 1 - s and 1 + s, against their pose's
    range. :func:`_widen_for_ends` widens a class's ranges so that they reach it.

    n draws of a family rarely reach its ends: from two poses of five tracks, an end
    lies 0.47 half-ranges out (95th percentile), from two of eight 0.29, from ten 0.28;
    and a class taught at +-15 % sizes must be recognised at its extremes. Scale-free
    (the excess is in units of the class's own spread); 0 without a pose of two."""
    ns = [n for n in pose_sizes if n >= 2]
    if not ns:
        return 0.0
    g = np.random.default_rng(0)
    s = 0.15  # any share: the excess is in units of it
    draws = [1.0 + s * g.uniform(-1.0, 1.0, size=(EDGE_DRAWS, n, 3)) for n in ns]
    mid = [0.5 * (d.min(axis=1) + d.max(axis=1)) for d in draws]  # (R, 3) per pose
    own = [
        0.5 * (d.max(axis=1) - d.min(axis=1)) * (n + 1) / (n - 1)
        for d, n in zip(draws, ns, strict=True)
    ]
    h = np.median(np.concatenate([o / m for o, m in zip(own, mid, strict=True)], axis=1), axis=1)
    out = []
    for m, o in zip(mid, own, strict=True):
        half = np.maximum(h[:, None] * m, o)
        for end in (1.0 - s, 1.0 + s):
            out.append(np.maximum(np.abs(end - m) - half, 0.0) / half)
    return float(np.quantile(np.concatenate(out, axis=1), ACCEPT_TARGET))


def choose_margin(
    per_class: list[NDArray[np.float64]],
    half: float,
    impostors: list[NDArray[np.float64]],
) -> tuple[float, dict[str, Any]]:
    """The open-set margin by leave-one-track-out (module docstring), with the held-out
    and impostor acceptance at the chosen margin; ``impostors``: per class,
    :func:`impostor_excesses` against its ranges before :func:`_widen_for_ends`."""
    held: list[float] = []
    for d in per_class:
        for g in poses(d):
            if len(g) < 3:
                continue
            for i in g:
                rest = np.delete(d, i, axis=0)
                lo, hi = _ranges(rest, half)
                held.append(excess(lo, hi, d[i]))
    h = np.array(held)
    im = np.concatenate(impostors) if impostors else np.zeros(0)
    best_m, best_j = MARGIN_GRID[-1] if not held else 0.0, -np.inf
    if held:
        for m in MARGIN_GRID:
            tpr = float(np.mean(h <= m + 1e-12))
            fpr = float(np.mean(im <= m + 1e-12)) if im.size else 0.0
            if min(tpr, ACCEPT_TARGET) - fpr > best_j + 1e-12:
                best_m, best_j = m, min(tpr, ACCEPT_TARGET) - fpr
    # None, not NaN, where there is nothing to count: the figures go into model.json
    # (NaN is no JSON). Without a pose of three tracks nothing is held out, and the
    # margin is the grid's widest, 2 half-ranges (nothing held out says how far a
    # taught track may lie outside its pose's range; the coverage warns of such a class)
    return best_m, {
        "held_out_tracks": int(h.size),
        "held_out_accepted": float(np.mean(h <= best_m + 1e-12)) if h.size else None,
        "impostors": int(im.size),
        "impostors_accepted": float(np.mean(im <= best_m + 1e-12)) if im.size else None,
    }
