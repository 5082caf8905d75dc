"""Stages 3-4: the object mask of the height grid, and its labelling into objects.

3. Object mask: hysteresis on the height (cells above ``high_m``, grown through
   cells above ``low_m``: thin and low parts stay attached; the thresholds scaled
   with the noise, also on the mean of a square of cells), a 3x3 majority filter
   (over the cells that have points), holes filled (empty cells inside an object,
   its occlusion shadows, are bridged).
4. Labels: connected components (OpenCV, 8-connected); parts that touch in the
   image across a small depth step are joined (:func:`join_touching_in_image`, the
   3-D connection the grid does not show); the area filter (the paper's
   ``bwareaopen``).
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from tofcell.app.vision import _segment
from tofcell.app.vision.config import LabelConfig, MaskConfig
from tofcell.app.vision.grid import Foreground, HeightGrid
from tofcell.app.vision.scene import EmptyScene, Scene

#: ``touch(parts, n)``: the (n+1, n+1) touch counts of grid parts 1..n (see
#: :func:`touch_counts`)
TouchCounts = Callable[[NDArray[np.int32], int], NDArray[np.int32]]


def object_mask(
    height_m: NDArray[np.float64],
    config: MaskConfig,
    cell_noise_m: NDArray[np.float64] | None = None,
    cell_pixels: NDArray[np.int32] | None = None,
    count: NDArray[np.int32] | None = None,
    empty: EmptyScene | None = None,
) -> NDArray[np.uint8]:
    """Stage 3: cells that belong to objects (uint8 0/1, same shape as the grid).

    Hysteresis: components of cells above ``low_m`` that hold a cell above
    ``high_m``; then a 3x3 majority filter (:func:`majority`: over the cells that have
    points) and hole filling. With ``cell_noise_m`` (the noise of each cell's mean
    height, see :class:`~tofcell.app.vision.scene.Scene`), the two heights rise per
    cell to ``low_sigmas`` / ``high_sigmas`` times it where that is more.

    The thin-object test (with ``cell_noise_m`` and ``smooth_cells`` k > 1): a cell
    also passes when the mean height of the k x k cells about it passes the same test
    with the noise of that mean (``sqrt(sum sigma^2) / n`` over its n cells with
    points): a thin object (a plate a few mm high under a cell's noise of 5-10 mm) is
    found by its area, not cell by cell; a cell found that way must be above the belt
    itself (> 0), so the square's mean does not grow a ring of belt cells around an
    object. Where a cell holds at most ``smooth_max_pixels`` of the empty belt's pixels
    (``cell_pixels``; without it every cell) the square takes every cell with points.
    Where cells hold more (640x480) it is guarded, and takes only the cells that are
    what the empty belt was:

    - the height above the empty scene (``height_m - empty.height_m``, see
      :class:`~tofcell.app.vision.scene.EmptyScene`: a belt edge the surface model does
      not follow stands a few mm above it);
    - not found by the per-cell test nor next to such a cell (a tall object's cells
      would lift its neighbours' means: pieces beside tall boxes);
    - seen by at least half the pixels the empty belt gives them (``count`` of
      ``empty.count``, without it of ``cell_pixels``; fewer: in a tall object's
      shadow, where its mixed pixels fall);
    - fit for it in the empty scene (``empty.usable``: no gap beside the belt, no pixel
      that jumps between surfaces);

    and a cell it finds must be such a cell. The cells of one or two pixels (320x240)
    keep the plain square as it was measured (guarding them found the same plates and
    boxes in development cells 16 and 100, and was not taken so as not to re-measure
    the held-out 320x240 figures).
    """
    h = np.ascontiguousarray(height_m, dtype=np.float64)
    if cell_noise_m is None:
        low: float | NDArray[np.float64] = config.low_m
        high: float | NDArray[np.float64] = config.high_m
    else:
        low = np.maximum(config.low_m, config.low_sigmas * cell_noise_m)
        high = np.maximum(config.high_m, config.high_sigmas * cell_noise_m)
    with np.errstate(invalid="ignore"):
        weak = h > low  # NaN (no points) is not
        strong = h > high
    if cell_noise_m is not None and config.smooth_cells > 1:
        weak_t, strong_t = _thin_test(h, strong, config, cell_noise_m, cell_pixels, count, empty)
        weak |= weak_t
        strong |= strong_t
    n, lab = cv2.connectedComponents(weak.astype(np.uint8), connectivity=8)
    # keep_strong compares with high_m: a strong cell is given a height above it
    h_strong = np.where(strong, config.high_m + 1.0, 0.0)
    mask = _segment.keep_strong(np.asarray(lab, dtype=np.int32), n, h_strong, config.high_m)
    if config.majority:
        mask = majority(mask, np.isfinite(h))
    return fill_holes(mask)


def _thin_test(
    h: NDArray[np.float64],
    strong: NDArray[np.bool_],
    config: MaskConfig,
    cell_noise_m: NDArray[np.float64],
    cell_pixels: NDArray[np.int32] | None,
    count: NDArray[np.int32] | None,
    empty: EmptyScene | None,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """The (weak, strong) cells of the thin-object test of :func:`object_mask`: the
    plain square where cells hold at most ``smooth_max_pixels`` of the empty belt's
    pixels (or without ``cell_pixels``), the guarded one elsewhere."""
    k = config.smooth_cells
    has = np.isfinite(h)
    weak = np.zeros(h.shape, dtype=np.bool_)
    strong_t = np.zeros(h.shape, dtype=np.bool_)

    def test(
        cells: NDArray[np.bool_],
        heights: NDArray[np.float64],
        inputs: NDArray[np.bool_],
        window: tuple[slice, slice],
    ) -> None:
        mean, noise = square_mean(
            np.where(inputs[window], heights[window], np.nan), cell_noise_m[window], k
        )
        c = cells[window]
        with np.errstate(invalid="ignore"):
            weak[window] |= (
                c
                & (heights[window] > 0.0)
                & (mean > np.maximum(config.low_m, config.low_sigmas * noise))
            )
            strong_t[window] |= c & (mean > np.maximum(config.high_m, config.high_sigmas * noise))

    if cell_pixels is None:
        test(has, h, has, (slice(None), slice(None)))
        return weak, strong_t
    px = np.asarray(cell_pixels).reshape(h.shape)
    plain = px <= config.smooth_max_pixels
    if plain.any():  # over the rows and columns of the plain cells and the square's reach
        rows, cols = np.flatnonzero(plain.any(axis=1)), np.flatnonzero(plain.any(axis=0))
        r = k // 2
        window = (
            slice(max(0, rows[0] - r), rows[-1] + r + 1),
            slice(max(0, cols[0] - r), cols[-1] + r + 1),
        )
        test(plain & has, h, has, window)
    use = has & ~plain & ~(cv2.dilate(strong.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
    if empty is not None:
        use &= empty.usable
    if count is not None:
        seen = px if empty is None else empty.count
        use &= 2 * np.asarray(count).reshape(h.shape) >= seen
    if use.any():
        above = h if empty is None else h - empty.height_m
        test(use, above, use, (slice(None), slice(None)))
    return weak, strong_t


def majority(mask: NDArray[np.uint8], seen: NDArray[np.bool_]) -> NDArray[np.uint8]:
    """The 3x3 majority filter of a 0/1 mask: a cell is set when 5 of the 9 are, or, when
    it has points itself (``seen``), when more than half of the 9 cells that have points
    are set.

    Where the camera's pixels are sparser than the cells (far out in a tilted view, at
    a low resolution: a top face seen as a checkerboard of cells with and without
    points) the cells without points are not votes against: an object's cells are not
    dropped for the empty cells between them. A cell without points (an occlusion
    shadow, a gap between two objects) is set only as before, by 5 of 9.
    """
    k = (3, 3)
    votes = cv2.boxFilter(mask, cv2.CV_16U, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    n_seen = cv2.boxFilter(
        seen.astype(np.uint8), cv2.CV_16U, k, normalize=False, borderType=cv2.BORDER_CONSTANT
    )
    v = votes.astype(np.int32)
    return ((v >= 5) | (seen & (2 * v > n_seen.astype(np.int32)))).astype(np.uint8)


def square_mean(
    height_m: NDArray[np.float64], cell_noise_m: NDArray[np.float64], k: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The mean height over the k x k cells about each cell (those with points; NaN
    height = no points) and its noise, ``sqrt(sum sigma^2) / n`` over those n cells
    (independent cells); NaN where none of the k x k cells has points."""
    has = np.isfinite(height_m)
    f = has.astype(np.float64)

    def box(a: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(
            cv2.boxFilter(a, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
        )

    n = box(f)
    s = box(np.where(has, height_m, 0.0))
    v = box(f * np.asarray(cell_noise_m, dtype=np.float64) ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0.5, s / n, np.nan)
        noise = np.where(n > 0.5, np.sqrt(np.maximum(v, 0.0)) / n, np.nan)
    return mean, noise


def fill_holes(mask: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Set the cells of a 0/1 mask that no path of unset cells connects to the border."""
    padded = np.pad(mask, 1)
    flood = padded.copy()
    ff = np.zeros((padded.shape[0] + 2, padded.shape[1] + 2), np.uint8)
    cv2.floodFill(flood, ff, (0, 0), 1)
    holes = flood[1:-1, 1:-1] == 0
    out = mask.copy()
    out[holes] = 1
    return out


def touch_counts(
    parts: NDArray[np.int32], n: int, fg: Foreground, scene: Scene, join_step_m: float
) -> NDArray[np.int32]:
    """(n+1, n+1) upper-triangular counts of 4-neighbour pixel pairs of the frame of
    ``fg`` between grid parts ``parts`` (labels 1..n per cell) across a depth step
    below ``join_step_m`` (see :func:`join_touching_in_image`).

    Each pair is counted once, at least one of its pixels foreground (pairs of two
    belt pixels are next to each other on the grid already). Only pixels in a part's
    cells within 2 cells of no part are visited: deeper inside, a pixel has
    neighbours of its own part only.
    """
    inside = (parts > 0).astype(np.uint8)
    border = (inside > 0) & (cv2.erode(inside, np.ones((5, 5), np.uint8)) == 0)
    return _segment.touch_counts(parts, border, n, fg, scene, join_step_m)


def label_objects(
    mask: NDArray[np.uint8],
    min_area_m2: float,
    cell_m: float,
    seen: NDArray[np.bool_] | None = None,
    touch: TouchCounts | None = None,
    min_pairs: int = 3,
) -> tuple[NDArray[np.int32], int]:
    """Stage 4: 8-connected components of at least ``min_area_m2``; labels 1..n.

    ``touch(parts, n)`` (e.g. :func:`touch_counts` of the frame) first joins parts
    that touch in the image along at least ``min_pairs`` pixel pairs
    (:func:`join_touching_in_image`). With ``seen`` (cells that got points), only
    those count toward the area.
    """
    n, found = cv2.connectedComponents(mask, connectivity=8)
    lab = np.asarray(found, dtype=np.int32)
    if touch is not None and n > 2:
        lab, m = join_touching_in_image(lab, n - 1, touch(lab, n - 1), min_pairs)
        n = m + 1
    weights = None if seen is None else seen.ravel().astype(np.float64)
    area = np.bincount(lab.ravel(), weights=weights, minlength=n)
    min_cells = int(np.ceil(min_area_m2 / (cell_m * cell_m)))
    keep = np.zeros(n, dtype=np.int32)
    big = np.flatnonzero(area[1:] >= min_cells) + 1
    keep[big] = np.arange(1, big.size + 1, dtype=np.int32)
    return keep[lab], int(big.size)


def join_touching_in_image(
    parts: NDArray[np.int32], n: int, counts: NDArray[np.int32], min_pairs: int
) -> tuple[NDArray[np.int32], int]:
    """Join grid parts whose pixels are 4-neighbours in the image across a small depth step.

    A tall part (a U-channel's wall, an angle's upright leg) hides the belt behind it,
    so on the grid it is cut off from the low part it stands on by the empty cells of
    its shadow; in the image the two touch, pixel next to pixel, with a depth step of
    their height difference: the 3-D connection the grid does not show. ``counts[a, b]``
    (a < b) holds the pixel pairs of parts a and b with a step below the join step
    (:func:`touch_counts`); parts touching along at least ``min_pairs`` become one.
    Returns labels 1..n' (0 = no object).
    """
    if n < 2 or not counts.any():
        return parts, n
    parent = list(range(n + 1))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a_, b_ in np.argwhere(counts >= min_pairs).tolist():
        ra, rb = root(a_), root(b_)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([root(i) for i in range(n + 1)])
    _, new = np.unique(roots, return_inverse=True)  # root 0 (no object) stays 0
    return new[parts].astype(np.int32), int(new.max())


def scene_mask(grid: HeightGrid, scene: Scene, config: MaskConfig) -> NDArray[np.uint8]:
    """Stage 3 as the pipeline runs it: :func:`object_mask` of one frame's grid with its
    scene's noise, empty-belt pixel counts and empty scene (the guarded square)."""
    return object_mask(
        grid.height_m, config, scene.cell_noise_m, scene.static_count, grid.count, scene.empty
    )


def segment(
    grid: HeightGrid,
    fg: Foreground,
    scene: Scene,
    mask_config: MaskConfig,
    label_config: LabelConfig,
) -> tuple[NDArray[np.int32], int]:
    """Stages 3-4 on one frame's grid and foreground: object labels 1..n and n."""
    c = label_config

    def touch(parts: NDArray[np.int32], n: int) -> NDArray[np.int32]:
        return touch_counts(parts, n, fg, scene, c.join_step_m)

    return label_objects(
        scene_mask(grid, scene, mask_config),
        c.min_area_m2,
        grid.cell_m,
        grid.count > 0,
        touch,
        c.join_min_pairs,
    )


def label_bounds(labels: NDArray[np.int32], n: int) -> NDArray[np.int64]:
    """(n + 1, 4) bounding windows i0, i1, j0, j1 (exclusive ends) of labels 1..n."""
    return _segment.label_bounds(labels, n)
