"""Robust plane fit: RANSAC for the support, then the paper's PCA on the inliers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tofcell.calib.errors import CalibrationError


@dataclass(frozen=True)
class Plane:
    """Plane ``normal . X + offset = 0``; ``normal`` is a unit vector.

    With the camera centre at the origin and ``normal`` pointing toward it,
    ``offset`` is the camera-to-plane distance in metres.
    """

    normal: NDArray[np.float64]
    offset: float

    def signed_distance(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """Distance (m) of points (..., 3) from the plane, positive on the normal's side."""
        return np.asarray(points @ self.normal + self.offset)

    def toward_origin(self) -> Plane:
        """The same plane with the normal pointing toward the origin (offset >= 0)."""
        if self.offset < 0:
            return Plane(-self.normal, -self.offset)
        return self


def pca_plane(points: NDArray[np.float64]) -> tuple[Plane, NDArray[np.float64]]:
    """Least-squares plane through points (N, 3) by PCA (the paper's belt-frame step).

    The normal is the eigenvector of the covariance matrix with the smallest
    eigenvalue. Returns the plane and the eigenvectors as columns, ascending.
    """
    if points.shape[0] < 3:
        raise ValueError("a plane needs at least 3 points")
    centre = points.mean(axis=0)
    q = points - centre
    cov = q.T @ q / points.shape[0]
    _, vecs = np.linalg.eigh(cov)
    n = vecs[:, 0]
    return Plane(n, float(-n @ centre)), vecs


def ransac_plane(
    points: NDArray[np.float64],
    threshold_m: float | NDArray[np.float64],
    iterations: int,
    rng: np.random.Generator,
    max_samples: int = 20000,
) -> tuple[Plane, NDArray[np.bool_]]:
    """Plane with the most points within ``threshold_m``, refined by PCA.

    Args:
        points: (N, 3) metres, finite.
        threshold_m: inlier distance, one for all points or (N,) one per point (a
            noisier point may lie farther from the plane).
        iterations: RANSAC hypotheses.
        rng: source of every random choice (deterministic for a seeded generator).
        max_samples: hypotheses are scored on at most this many points.

    Returns:
        The refined plane (normal toward the origin) and the inlier mask over ``points``.

    Steps: (1) hypotheses from 3 random points, scored on a random subset; (2) the
    best one's inliers on all points; (3) PCA on them, twice, with the threshold
    tightened to 3 robust standard deviations (never below a third of ``threshold_m``).
    """
    n = points.shape[0]
    if n < 3:
        raise CalibrationError("RANSAC needs at least 3 points")
    thr_all = np.broadcast_to(np.asarray(threshold_m, dtype=np.float64), (n,))
    if n <= max_samples:
        sub, thr_sub = points, thr_all
    else:
        pick = rng.choice(n, max_samples, replace=False)
        sub, thr_sub = points[pick], thr_all[pick]
    idx = rng.integers(0, sub.shape[0], size=(iterations, 3))
    a, b, c = sub[idx[:, 0]], sub[idx[:, 1]], sub[idx[:, 2]]
    normals = np.cross(b - a, c - a)
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-12
    normals = normals[ok] / norm[ok, None]
    offsets = -np.einsum("ij,ij->i", normals, a[ok])
    best, best_count = 0, -1
    for k in range(0, normals.shape[0], 64):  # score in blocks to bound memory
        d = np.abs(sub @ normals[k : k + 64].T + offsets[k : k + 64])
        counts = (d < thr_sub[:, None]).sum(axis=0)
        j = int(np.argmax(counts))
        if counts[j] > best_count:
            best, best_count = k + j, int(counts[j])
    if best_count < 3:
        raise CalibrationError("no plane found")
    plane = Plane(normals[best], float(offsets[best]))
    inliers = np.abs(plane.signed_distance(points)) < thr_all
    for _ in range(3):
        plane, _ = pca_plane(points[inliers])
        r = plane.signed_distance(points)
        # residuals in units of each point's threshold: one robust spread for all
        z = r / thr_all
        sigma = 1.4826 * float(np.median(np.abs(z[inliers])))
        inliers = np.abs(z) < max(min(1.0, 3.0 * sigma), 1.0 / 3.0)
    return plane.toward_origin(), inliers
