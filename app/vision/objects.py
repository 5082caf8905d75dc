"""Stage 5: from labels to measurements, one :class:`ObjectMeasurement` per object.

Each labelled object's foreground points are gathered (a counting sort of the
foreground by the label of its cell), its cells that got points are its footprint
on the grid (not the shadow cells), it is *truncated* where it may reach beyond what
the camera sees (it touches a cell out of view, the grid's edge, comes within
``edge_px`` of the image border, or more than ``max_unseen_border`` of the pixels
around it have no valid depth), and it is measured
(:func:`tofcell.app.vision.measure.measure_points`). The classifier's shape features
(:func:`tofcell.models.features.feature_vector`) are computed for whole objects
when asked for.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from tofcell.app.vision import _objects
from tofcell.app.vision.config import PipelineConfig
from tofcell.app.vision.grid import Foreground, HeightGrid
from tofcell.app.vision.measure import ObjectCells, ObjectMeasurement, ObjectPoints, measure_points
from tofcell.app.vision.scene import Scene
from tofcell.app.vision.segment import label_bounds
from tofcell.models.errors import FeatureError
from tofcell.models.features import FeatureParams, feature_vector

log = logging.getLogger("tofcell.pipeline")


@dataclass
class MeasuredObjects:
    """The measurements of one frame's objects, and what could not be measured."""

    objects: list[ObjectMeasurement] = field(default_factory=list)
    #: objects that could not be measured (degenerate shapes)
    measure_errors: int = 0
    #: whole objects too small for shape features (still objects, without features)
    feature_errors: int = 0


def measure_objects(
    grid: HeightGrid,
    labels: NDArray[np.int32],
    n: int,
    fg: Foreground,
    scene: Scene,
    config: PipelineConfig,
    features: FeatureParams | None = None,
) -> MeasuredObjects:
    """Stage 5 for every labelled object (labels 1..n on the grid) of one frame."""
    out = MeasuredObjects()
    mc = config.measure
    order, bounds = _objects.bucket_foreground(fg, labels, n)
    coef_all = scene.area_coef.ravel()
    bounds_ij = label_bounds(labels, n)  # a window per label, then work on the crops
    nx, ny = labels.shape
    H, W = scene.shape
    for k in range(1, n + 1):
        sel = order[bounds[k - 1] : bounds[k]]
        if sel.size < mc.min_points:
            continue
        lo_i, hi_i, lo_j, hi_j = bounds_ij[k].tolist()
        i0, i1 = max(lo_i - 1, 0), min(hi_i + 1, nx)
        j0, j1 = max(lo_j - 1, 0), min(hi_j + 1, ny)
        mask = (labels[i0:i1, j0:j1] == k).astype(np.uint8)
        seen = grid.count[i0:i1, j0:j1] > 0
        ci, cj = np.nonzero(mask.astype(bool) & seen)  # not the shadow cells
        if ci.size < mc.min_cells:
            continue
        cells = (ci + i0) * ny + (cj + j0)
        grown = cv2.dilate(mask, np.ones((3, 3), np.uint8)).astype(bool)
        at_grid_edge = lo_i == 0 or lo_j == 0 or hi_i == nx or hi_j == ny
        pts = _objects.gather(fg, sel, coef_all, W)
        assert pts.u is not None and pts.v is not None
        # within edge_px of the image border: the last pixels before it are often
        # mixed or invalid, so a cut object need not reach the border itself
        e, u, v = mc.edge_px, pts.u, pts.v
        at_image_edge = bool(u.min() < e or u.max() >= W - e or v.min() < e or v.max() >= H - e)
        off_view = bool(np.any(grown & ~scene.in_view[i0:i1, j0:j1]))
        unseen = _objects.unseen_border_share(u, v, fg.depth_m, W, H) > mc.max_unseen_border
        truncated = off_view or bool(at_grid_edge) or at_image_edge or unseen
        try:
            m = measure_points(
                pts,
                ObjectCells(grid.centres(cells), grid.height_m.ravel()[cells], grid.cell_m),
                scene.camera_height_m,
                truncated,
                mc,
                config.cuboid,
                (float(scene.t_belt[0]), float(scene.t_belt[1])),
            )
        except Exception:
            out.measure_errors += 1
            log.debug("object %d of a frame could not be measured", k, exc_info=True)
            continue
        if features is not None and not m.truncated:
            m = _with_features(m, pts, scene.camera_height_m, features, out)
        out.objects.append(m)
    return out


def _with_features(
    m: ObjectMeasurement,
    pts: ObjectPoints,
    camera_height_m: float,
    features: FeatureParams,
    out: MeasuredObjects,
) -> ObjectMeasurement:
    area = None  # the profile's point weights: each pixel's footprint on a plane
    if "profile" in features.sets:  # parallel to the belt at its own height
        area = pts.area_coef * np.square(np.maximum(camera_height_m - pts.h_m, 0.0))
    try:
        f = feature_vector(np.stack([pts.x_m, pts.y_m, pts.h_m], axis=1), m, features, area)
    except FeatureError:  # too few points for the graph: no features, still an object
        out.feature_errors += 1
        return m
    return dataclasses.replace(m, features=f)
