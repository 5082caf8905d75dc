"""The per-frame pipeline: Frame -> belt-frame points -> height grid -> object mask ->
objects -> measurements, a thin runner of the stages of :mod:`tofcell.app.vision`.

Steps (the conveyor paper, with the changes noted in each stage's module):

0. :mod:`~tofcell.app.vision.scene`: what the calibration fixes, once.
1-2. :mod:`~tofcell.app.vision.grid`: frame subtraction, the foreground points, the
   height grid.
3-4. :mod:`~tofcell.app.vision.segment`: object mask, labels, parts joined where they
   touch in the image.
4b. :mod:`~tofcell.app.vision.split`: touching objects cut at height steps and seams.
5. :mod:`~tofcell.app.vision.objects`: one measurement per object
   (:mod:`~tofcell.app.vision.measure`), with shape features when asked for.

In ``voxel3d`` mode stages 3-5 are Teizer's 3-D occupancy grid
(:mod:`~tofcell.app.vision.voxels`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from tofcell.app.reasons import Reason
from tofcell.app.vision.config import PipelineConfig
from tofcell.app.vision.grid import GridWorkspace, project, reflectance_grid
from tofcell.app.vision.measure import ObjectMeasurement
from tofcell.app.vision.objects import measure_objects
from tofcell.app.vision.scene import Scene, build_scene
from tofcell.app.vision.segment import segment
from tofcell.app.vision.split import split_on_steps
from tofcell.app.vision.voxels import voxel_objects
from tofcell.calib.calibration import BeltCalibration
from tofcell.hw.errors import ConfigError
from tofcell.hw.frame import Frame
from tofcell.models.features import FeatureParams

__all__ = ["FrameObjects", "Pipeline", "PipelineConfig"]

log = logging.getLogger("tofcell.pipeline")


@dataclass
class FrameObjects:
    """What the pipeline found in one frame."""

    counter: int
    device_ns: int
    objects: list[ObjectMeasurement] = field(default_factory=list)
    #: why the frame gave no objects, if it was unusable (None when fine)
    reason: Reason | None = None


class Pipeline:
    """Per-frame pipeline for one calibration. Not thread-safe (one grid workspace,
    reused from frame to frame)."""

    def __init__(
        self,
        cal: BeltCalibration,
        config: PipelineConfig | None = None,
        features: FeatureParams | None = None,
    ) -> None:
        """``features``: compute the classifier's shape features (see
        :func:`models.features.feature_vector`) of every whole object."""
        self.cal = cal
        self.features = features
        self.config = c = config or PipelineConfig()
        if c.mode not in ("grid2d", "voxel3d"):
            raise ConfigError(f"pipeline mode {c.mode!r}: use 'grid2d' or 'voxel3d'")
        if c.mode == "voxel3d" and c.voxel.low_m < c.scene.fg_margin_m:
            raise ConfigError(
                f"voxel.low_m {c.voxel.low_m} is below scene.fg_margin_m {c.scene.fg_margin_m}: "
                "the points between are taken as the belt and never reach the voxels"
            )
        self.scene: Scene = build_scene(cal, c)
        self._workspace = GridWorkspace(self.scene)
        #: objects that could not be measured (degenerate shapes), since construction
        self.measure_errors = 0
        #: objects too small for shape features, since construction
        self.feature_errors = 0

    def warm_up(self) -> FrameObjects:
        """Run every stage once on a synthetic frame (the empty belt with a 100 mm box
        under the camera) so that no numba kernel compiles or loads on a live frame."""
        cam = self.cal.camera
        rays = cam.normalized_rays()
        ray3 = np.concatenate([rays, np.ones((*cam.shape, 1))], axis=2)
        denom = -(ray3 @ self.cal.plane.normal)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where(denom > 1e-6, self.cal.plane.offset / denom, np.nan)
        H, W = cam.shape
        box = (slice(H // 3, 2 * H // 3), slice(W // 3, 2 * W // 3))
        depth[box] *= (self.cal.plane.offset - 0.1) / self.cal.plane.offset
        depth32 = depth.astype(np.float32)
        amp = np.full(cam.shape, 500.0, np.float32)
        return self.process(Frame(depth32, amp, 0, 0, 0, cam))

    def process(self, frame: Frame) -> FrameObjects:
        """All stages; an unusable frame gives no objects and the reason, never an
        exception (a fault inside a stage is logged and counted as ``pipeline_error``)."""
        out = FrameObjects(frame.counter, frame.device_ns)
        if frame.depth_m.shape != self.cal.camera.shape:
            out.reason = Reason.WRONG_SHAPE
            return out
        try:
            self._stages(frame, out)
        except Exception:
            log.exception("frame %d could not be processed", frame.counter)
            out.objects, out.reason = [], Reason.PIPELINE_ERROR
        return out

    def _stages(self, frame: Frame, out: FrameObjects) -> None:
        cfg, scene = self.config, self.scene
        grid, fg = project(frame, scene, self._workspace)
        if not np.any(grid.count):
            out.reason = Reason.NO_VALID_PIXELS
            return
        if cfg.mode == "voxel3d":
            c = cfg.cell_m
            out.objects = voxel_objects(
                fg.points,
                np.arange(fg.points.shape[0]),
                scene.x0_m,
                scene.y0_m,
                (scene.nx * c, scene.ny * c),
                cfg.voxel,
                scene.in_view,
                c,
            )
            return
        labels, n = segment(grid, fg, scene, cfg.mask, cfg.label)
        labels, n = split_on_steps(
            labels, n, grid.height_m, cfg.cell_m, cfg.split, cfg.seam, reflectance_grid(fg)
        )
        if n == 0:
            return
        found = measure_objects(grid, labels, n, fg, scene, cfg, self.features)
        self.measure_errors += found.measure_errors
        self.feature_errors += found.feature_errors
        out.objects = found.objects
