"""Shape features of one object's point cloud: eigenvalues of its graph Laplacian.

As the conveyor paper: a graph on the object's points, weights
``W_ij = exp(-|u_i - u_j|^2 / (2 sigma^2))`` (the heat kernel; the paper prints the
distance unsquared, which is not a Gaussian), ``L = D - W`` with ``D_ii = sum_j W_ij``,
the generalised problem ``L phi = beta D phi``; the eigenvalues
``0 = beta_1 <= beta_2 <= ...`` without the zero one, the next ``k`` (paper: 14) are
the feature vector. They lie in [0, 2].

Construction, all deterministic:

1. The cloud is centred on its centroid and turned into its principal axes (3-D PCA),
   so that the sampling below, and with it the features, do not depend on where the
   object lies or how it is turned (the eigenvalues of the full graph depend only on
   the distances; the down-sampling is what would not be invariant).
2. Down-sampling to at most ``max_points``: one point (the centroid) per occupied
   voxel of a grid centred on the centroid (a coarser voxel merges the centroids of
   the finer ones, weighted by their point counts). The voxel is ``voxel_m``, or coarser when
   the object would have more voxels than the budget (then the voxel grows until it
   fits, at most three times, so the cost per object is bounded); beyond that, every
   j-th voxel in a fixed order.
3. The graph is complete (every pair an edge) with the heat-kernel weights;
   ``sigma = sigma_voxels * voxel``, so neighbours a voxel apart are strongly joined
   and points a few voxels apart hardly at all: a local graph, always connected.
4. ``L phi = beta D phi`` is solved as the symmetric ``I - D^-1/2 W D^-1/2`` (same
   eigenvalues), densely (LAPACK ``syevd`` through numpy): at the default budget a
   dense solve costs less than building a sparse one (``docs/benchmarks.md``).

Scale: the features are scale-sensitive. Objects small enough to keep the base voxel
are sampled at a fixed metric resolution and ``sigma`` is metric, so a larger copy of
a shape has smaller low eigenvalues (its graph is "longer"); for objects that need a
coarser voxel, the sampling adapts to their size and part of the scale information
goes; their point count at the budget and the coarser graph still differ. The
classifier can add the object's dimensions as features where this matters
(:class:`models.features.FeatureParams` ``with_dimensions``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from tofcell.models import _features
from tofcell.models.errors import FeatureError

if TYPE_CHECKING:
    from tofcell.models.features import FeatureParams


def downsample(
    points_m: NDArray[np.float64], params: FeatureParams
) -> tuple[NDArray[np.float64], float]:
    """The cloud centred, in its principal axes and down-sampled to at most
    ``params.max_points`` voxel centroids (see the module docstring), and the voxel
    used (m)."""
    p = np.asarray(points_m, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: need (N, 3), got {p.shape}")
    if p.shape[0] < params.k + 2:
        raise FeatureError(f"points: need at least {params.k + 2}, got {p.shape[0]}")
    q = p - p.mean(axis=0)
    _, vecs = np.linalg.eigh(q.T @ q)
    q = np.ascontiguousarray(q @ vecs[:, ::-1])  # largest spread first
    voxel = params.voxel_m
    cent, weight = _features.voxel_centroids(q, np.ones(q.shape[0]), voxel)
    for _ in range(3):
        if cent.shape[0] <= params.max_points:
            break
        # a surface seen from above: the voxel count goes with about 1 / voxel^2 (a
        # little slower: the 10 % keep it to one or two passes); each coarser pass
        # merges the finer voxels' centroids, weighted by their point counts
        voxel *= max(1.1, 1.1 * float(np.sqrt(cent.shape[0] / params.max_points)))
        cent, weight = _features.voxel_centroids(cent, weight, voxel)
    if cent.shape[0] > params.max_points:
        step = int(np.ceil(cent.shape[0] / params.max_points))
        cent = cent[::step]
    return cent, voxel


def laplacian_eigenvalues(
    points_m: NDArray[np.float64], params: FeatureParams | None = None
) -> NDArray[np.float64]:
    """The ``k`` smallest non-zero eigenvalues of ``L phi = beta D phi`` of the
    object's point cloud (N, 3), in metres (see the module docstring)."""
    if params is None:
        from tofcell.models.features import FeatureParams

        params = FeatureParams()
    prm = params
    u, voxel = downsample(points_m, prm)
    n = u.shape[0]
    if n < prm.k + 1:
        raise FeatureError(
            f"points: {n} voxels after down-sampling, need at least {prm.k + 1} "
            f"(object too small for voxel {prm.voxel_m * 1000:.0f} mm)"
        )
    sigma = prm.sigma_voxels * voxel
    g = u @ u.T
    sq = np.diag(g)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * g, 0.0)
    w = np.exp(d2 * (-0.5 / (sigma * sigma)))
    np.fill_diagonal(w, 0.0)
    deg = w.sum(axis=1)
    deg = np.maximum(deg, 1e-300)
    s = 1.0 / np.sqrt(deg)
    m = -(s[:, None] * w * s[None, :])
    m[np.diag_indices(n)] += 1.0
    beta = np.linalg.eigvalsh(m)
    out = np.zeros(prm.k)
    vals = np.clip(beta[1 : prm.k + 1], 0.0, 2.0)
    out[: vals.size] = vals
    return out
