"""Shape features of one object from its height profile and top outline.

The second feature set beside the paper's Laplacian eigenvalues
(:mod:`models.laplacian`), from the same belt-frame points and the object's measured
rectangle (length, width, height, yaw, centre: what the pipeline measures anyway).
Each point is expressed in the rectangle's own axes and normalised by it:
``ra = |a| / (L / 2)`` along the length, ``rb = |b| / (W / 2)`` across it (folded:
the descriptors do not depend on which end is which), ``z = h / H``; all three
clipped to [0, 1]. Each point weighs the area its pixel covers on a plane parallel to
the belt (given by the pipeline: the pixel's footprint coefficient times its distance
squared), so that the top view counts by area however densely the camera sampled it
(a top face near the camera holds more pixels per square centimetre than the belt
far below it), as the paper's occupancy grid of heights does. Then, all shares of
that weight:

- **height histogram** (:data:`HEIGHT_BINS` bins of z, each point's weight spread
  over the bins by a Gaussian kernel :data:`HEIGHT_KERNEL_BINS` bins wide): a flat
  top puts its points in the top bins, a dome spreads them, a U-channel open side up
  holds two bands. The kernel keeps the histogram continuous in the heights: a
  family's proportions move its faces' relative heights continuously (a U-channel's
  base lies at 0.17 to 0.36 of its height across a +-15 % family whose walls vary
  +-22 %), and a hard bin edge turned that into a jump of the whole face's share from
  one bin to the next, so that one taught member stood for its side of the edge only
  (``docs/classification.md``, "The height histogram's kernel");
- **cross-section profiles**: the mean z in :data:`PROFILE_BINS` bins of rb (across)
  and of ra (along): a lying cylinder's arc, a U's walls, a box's flat line;
- **folded top map**: per cell of a 3 x 3 grid over (ra, rb), the share of the points
  there relative to its share of the area (a filled rectangle gives 1 everywhere) and
  their mean z: where the object is and how high;
- **outline roundness**: the share of points outside the inscribed ellipse scaled by
  ``r`` (for each of :data:`ELLIPSE_RADII`: the rectangle's corners), relative to that
  region's share of the rectangle: about 1 for a filled rectangle, about 0 for a disc
  or an ellipse (an upright drum, a helmet from above), whatever their size;
- **moments and asymmetry**: mean and spread of z; the centroid's offset from the
  rectangle's centre along and across (|mean of a / (L / 2)|, unfolded): a T-bar or
  a clamp is one-sided, a box or a pipe is not;
- **proportions**: W / L and H / L.

Everything is O(N) in numpy, deterministic, and invariant to the object's position
and yaw on the belt; the size itself enters through the proportions and, with
``with_dimensions``, the dimensions (:class:`models.features.FeatureParams`).
"""

from __future__ import annotations

import functools
import math
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from tofcell.models.errors import FeatureError

HEIGHT_BINS = 8
#: the height histogram's Gaussian kernel (its sigma, in bin widths): one bin, the
#: histogram's own resolution, so that a face moving by a bin moves its weight by about
#: half a bin's share, where a hard edge moved all of it
HEIGHT_KERNEL_BINS = 1.0
#: the nodes :func:`height_histogram` evaluates its kernel at (over z in [0, 1])
HEIGHT_NODES = 128
PROFILE_BINS = 5
MAP_CELLS = 3
ELLIPSE_RADII = (1.0, 1.1, 1.2)
#: the number of profile features
N_PROFILE = HEIGHT_BINS + 2 * PROFILE_BINS + 2 * MAP_CELLS * MAP_CELLS + len(ELLIPSE_RADII) + 6
#: the fewest points a profile is computed from
MIN_POINTS = 16


class SupportsRectangle(Protocol):
    """What :func:`profile_features` (and :func:`models.features.feature_vector`) reads
    of a measurement."""

    @property
    def length_m(self) -> float: ...
    @property
    def width_m(self) -> float: ...
    @property
    def height_m(self) -> float: ...
    @property
    def yaw_deg(self) -> float: ...
    @property
    def centre_m(self) -> tuple[float, float]: ...


def _binned_mean(
    idx: NDArray[np.int64], z: NDArray[np.float64], w: NDArray[np.float64], n: int
) -> NDArray[np.float64]:
    """Weighted mean of ``z`` per bin ``idx`` (0 for an empty bin)."""
    s = np.bincount(idx, weights=w * z, minlength=n)
    c = np.bincount(idx, weights=w, minlength=n)
    return np.asarray(np.where(c > 0, s / np.where(c > 0, c, 1.0), 0.0), dtype=np.float64)


def _spread(z: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    """Each height's Gaussian spread over the n bins (len(z), n), rows summing to 1."""
    centres = (np.arange(n) + 0.5) / n
    g = np.exp(-0.5 * np.square((z[:, None] - centres[None, :]) * (n / HEIGHT_KERNEL_BINS)))
    return np.asarray(g / g.sum(axis=1, keepdims=True), dtype=np.float64)


@functools.lru_cache(maxsize=8)
def _node_spread(n: int) -> NDArray[np.float64]:
    """:func:`_spread` of the :data:`HEIGHT_NODES` + 1 nodes j / HEIGHT_NODES."""
    out = _spread(np.arange(HEIGHT_NODES + 1) / HEIGHT_NODES, n)
    out.setflags(write=False)
    return out


def height_histogram(
    z: NDArray[np.float64], w: NDArray[np.float64], n: int = HEIGHT_BINS
) -> NDArray[np.float64]:
    """The weighted histogram (n,) of heights ``z`` in [0, 1] (weights ``w`` summing to
    1): each point's weight spread over the n bins by a Gaussian of
    :data:`HEIGHT_KERNEL_BINS` bin widths about its height, normalised over the bins
    (so the histogram still sums to 1, and a point near the top or the bottom keeps its
    whole weight); continuous in every z (module docstring).

    Evaluated on :data:`HEIGHT_NODES` + 1 nodes: each point's weight is shared between
    the two nodes about its height in proportion to its nearness (still continuous in
    z), and each node's weight spread by the kernel: two bincounts and a small product
    instead of a Gaussian per point and bin (within 1e-4 of the per-point kernel)."""
    t = np.clip(z, 0.0, 1.0) * HEIGHT_NODES
    i = np.minimum(t.astype(np.int64), HEIGHT_NODES - 1)
    f = t - i
    nodes = np.bincount(i, weights=w * (1.0 - f), minlength=HEIGHT_NODES + 1)
    nodes += np.bincount(i + 1, weights=w * f, minlength=HEIGHT_NODES + 1)
    return np.asarray(nodes @ _node_spread(n), dtype=np.float64)


def _outside_share(r: float) -> float:
    """The unit square's share outside the quarter circle of radius r (1 <= r < sqrt 2):
    1 - (s + r^2 (asin(1 / r) - asin(s / r)) / 2), s = sqrt(r^2 - 1)."""
    s = math.sqrt(r * r - 1.0)
    return 1.0 - (s + 0.5 * r * r * (math.asin(1.0 / r) - math.asin(s / r)))


def profile_features(
    points_m: NDArray[np.float64],
    rect: SupportsRectangle,
    area_m2: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """The :data:`N_PROFILE` profile features of an object's points (N, 3) (belt-frame
    x, y and height above the belt, m) in its measured rectangle, each point weighted
    by ``area_m2`` (N,), the area it covers on a plane parallel to the belt (None:
    equal weights); see the module docstring."""
    p = np.asarray(points_m, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: need (N, 3), got {p.shape}")
    n = p.shape[0]
    if n < MIN_POINTS:
        raise FeatureError(f"points: need at least {MIN_POINTS}, got {n}")
    half_l = max(0.5 * rect.length_m, 1e-4)
    half_w = max(0.5 * rect.width_m, 1e-4)
    height = max(rect.height_m, 1e-4)
    th = math.radians(rect.yaw_deg)
    c, s = math.cos(th), math.sin(th)
    dx = p[:, 0] - rect.centre_m[0]
    dy = p[:, 1] - rect.centre_m[1]
    a = (dx * c + dy * s) / half_l
    b = (-dx * s + dy * c) / half_w
    ra = np.minimum(np.abs(a), 1.0)
    rb = np.minimum(np.abs(b), 1.0)
    z = np.clip(p[:, 2] / height, 0.0, 1.0)

    if area_m2 is None:
        w = np.full(n, 1.0 / n)
    else:
        w = np.asarray(area_m2, dtype=np.float64)
        if w.shape != (n,):
            raise ValueError(f"area_m2: need ({n},), got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise FeatureError("area_m2: need finite areas >= 0, not all 0")
        w = w / w.sum()

    def bins(x: NDArray[np.float64], k: int) -> NDArray[np.int64]:
        return np.minimum((x * k).astype(np.int64), k - 1)

    hist = height_histogram(z, w)
    across = _binned_mean(bins(rb, PROFILE_BINS), z, w, PROFILE_BINS)
    along = _binned_mean(bins(ra, PROFILE_BINS), z, w, PROFILE_BINS)
    m = MAP_CELLS
    cell = bins(ra, m) * m + bins(rb, m)
    share = np.bincount(cell, weights=w, minlength=m * m) * (m * m)
    cell_z = _binned_mean(cell, z, w, m * m)
    r2 = ra * ra + rb * rb
    corners = [float(w @ (r2 > r * r)) / _outside_share(r) for r in ELLIPSE_RADII]
    mean_z = float(w @ z)
    moments = [mean_z, math.sqrt(max(float(w @ (z - mean_z) ** 2), 0.0))]
    offset = [abs(float(w @ np.clip(a, -1.0, 1.0))), abs(float(w @ np.clip(b, -1.0, 1.0)))]
    shape = [half_w / half_l, height / (2.0 * half_l)]
    out = np.concatenate([hist, across, along, share, cell_z, corners, moments, offset, shape])
    assert out.shape == (N_PROFILE,)
    return np.asarray(out, dtype=np.float64)
