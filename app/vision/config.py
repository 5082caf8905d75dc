"""Settings of the per-frame vision stages: one frozen section per stage.

Every tunable is a field with its unit in its name (or, when dimensionless, in its
comment); the ``#:`` line above each field is its documentation. The defaults are
the values the stages were tuned with and are defined here only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal

from tofcell.hw.errors import ConfigError
from tofcell.hw.settings import SHARE, Between, Checked, Ge, Gt, Range


@dataclass(frozen=True)
class SceneConfig(Checked):
    """What is computed once per calibration (see :mod:`tofcell.app.vision.scene`)."""

    #: the belt polygon is shrunk by this much (mixed pixels at the rails)
    belt_margin_m: Annotated[float, Ge(0.0)] = 0.005
    #: a pixel within this height of the belt surface (along its ray) is the belt,
    #: height 0, not projected: symmetric, so the belt's noise averages out
    fg_margin_m: Annotated[float, Gt(0.0)] = 0.003
    #: a cell is in view when its belt-level centre projects this far inside the image
    view_inset_px: Annotated[int, Ge(0)] = 2
    #: with the calibration's static scene, the belt cells reach this far beyond the belt
    #: region's sides (the belt hidden behind a guide or read long beside it, where an
    #: object's top can still be seen); 0 = the belt region only
    side_pad_m: Annotated[float, Ge(0.0)] = 0.04
    #: a pixel that saw something other than the belt in the empty cell (a guide, its
    #: edge, the floor) is foreground only when nearer than the nearest depth it saw then
    #: by more than this many standard deviations of its noise ...
    static_sigmas: Annotated[float, Gt(0.0)] = 4.0
    #: ... and by at least this much
    static_margin_m: Annotated[float, Ge(0.0)] = 0.005


@dataclass(frozen=True)
class MaskConfig(Checked):
    """Object mask of the height grid (see :func:`tofcell.app.vision.segment.object_mask`)."""

    #: hysteresis: a component of cells above ``low_m`` is kept when it holds a cell
    #: above this height
    high_m: Annotated[float, Gt(0.0)] = 0.005
    #: hysteresis: cells above this height can belong to an object
    low_m: Annotated[float, Gt(0.0)] = 0.003
    #: with the calibration's static scene, both heights rise to this many standard
    #: deviations of the noise of the cell's mean height (the camera's noise there over
    #: the pixels a belt cell holds) where that is more: ``high_sigmas`` for high_m ...
    high_sigmas: Annotated[float, Ge(0.0)] = 4.0
    #: ... and this for low_m
    low_sigmas: Annotated[float, Ge(0.0)] = 2.5
    #: the noise-scaled heights are also tested on the mean height over a square of this
    #: many cells (odd; its noise that of the mean, about 1/this of a cell's): a thin
    #: object under one cell's noise (a 5 mm plate, 5-10 mm noise per cell) is found by
    #: its area; a cell needs a mean above the belt of its own too (no ring around tall
    #: objects); 1 = off
    smooth_cells: Annotated[int, Ge(1)] = 5
    #: ... over every cell with points where a cell holds at most this many pixels of the
    #: empty belt (320x240, far out in a tilted view: as before the guards); where cells
    #: hold more, guarded: the height above the empty scene,
    #: without the cells found by the per-cell test and their neighbours, cells in a
    #: shadow and cells where the empty scene is not the belt (see
    #: :func:`~tofcell.app.vision.segment.object_mask`; unguarded, the square's mean
    #: bridged the belt between boxes at 640x480, development cell 16, and found belt
    #: edges)
    smooth_max_pixels: Annotated[int, Ge(0)] = 2
    #: smooth the mask with a 3x3 majority filter (a cell is set when 5 of 9 are, or, if
    #: it has points, when most of the 9 that have points are)
    majority: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.smooth_cells % 2 == 0:
            raise ConfigError(
                f"smooth_cells {self.smooth_cells} must be odd (a square about a cell)"
            )
        if self.low_m > self.high_m:
            raise ConfigError(
                f"low_m {self.low_m} is above high_m {self.high_m}: hysteresis "
                "grows objects from cells above high_m through cells above low_m"
            )


@dataclass(frozen=True)
class LabelConfig(Checked):
    """Labelling of the mask (see :func:`tofcell.app.vision.segment.label_objects`)."""

    #: objects smaller than this (cells that got points) are dropped
    min_area_m2: Annotated[float, Ge(0.0)] = 0.0008
    #: parts whose pixels touch in the image with a depth step below this are one object
    #: (a wall and the base it stands on, across the wall's occlusion shadow) ...
    join_step_m: Annotated[float, Ge(0.0)] = 0.08
    #: ... where they touch along at least this many pixel pairs
    join_min_pairs: Annotated[int, Ge(1)] = 3


@dataclass(frozen=True)
class SplitConfig(Checked):
    """Cutting touching objects at height steps (see
    :func:`tofcell.app.vision.split.split_on_steps`)."""

    #: split at height steps larger than this between plateaus ...
    step_m: Annotated[float, Gt(0.0)] = 0.008
    #: ... of at least this width ...
    plateau_min_width_m: Annotated[float, Ge(0.0)] = 0.04
    #: ... this area ...
    plateau_min_area_m2: Annotated[float, Ge(0.0)] = 0.004
    #: ... this height above the belt ...
    plateau_min_height_m: Annotated[float, Ge(0.0)] = 0.02
    #: ... and flat within this standard deviation of the height
    plateau_flat_m: Annotated[float, Gt(0.0)] = 0.004
    #: a cell goes to the plateau nearest its height among those within this many
    #: cells (else to the nearest plateau)
    assign_cells: Annotated[float, Ge(0.0)] = 3.0


@dataclass(frozen=True)
class SeamConfig(Checked):
    """Equal-height touching boxes told apart by the amplitude (see
    :func:`tofcell.app.vision.split.split_on_seam`)."""

    #: two reflectance classes whose medians differ by this ratio are two boxes
    contrast: Annotated[float, Ge(1.0)] = 1.3
    #: a plateau needs this many cells with a reflectance to be looked at
    min_cells: Annotated[int, Ge(1)] = 20
    #: each class's largest connected piece holds at least this share of its cells
    min_piece_share: Annotated[float, SHARE] = 0.9
    #: each piece fills at least this share of its minimum bounding rectangle
    min_fill: Annotated[float, SHARE] = 0.85
    #: the contrast holds between the cells within this many cells of the boundary
    band_cells: Annotated[int, Ge(0)] = 3


@dataclass(frozen=True)
class TopFaceConfig(Checked):
    """The top face among an object's points (see :mod:`tofcell.app.vision.measure`)."""

    #: points within this many robust standard deviations of the level are the top face
    band_sigmas: Annotated[float, Gt(0.0)] = 3.0
    #: ... but at least within this height of it
    min_band_m: Annotated[float, Ge(0.0)] = 0.003
    #: the noise taken when it cannot be estimated (no point near the level)
    fallback_sigma_m: Annotated[float, Gt(0.0)] = 0.003


@dataclass(frozen=True)
class CuboidConfig(Checked):
    """The test "is this object a box?" on its top face."""

    #: the top face holds at least this many points ...
    min_top_points: Annotated[int, Ge(1)] = 20
    #: this share of the object's points lie within its rectangle grown by the ring
    #: below (the top face, and the side faces a tilted camera sees; dimensionless)
    min_top_share: Annotated[float, SHARE] = 0.6
    #: its spread about its level (robust standard deviation) is below this (a
    #: carton's sag and warp) ...
    max_top_sigma_m: Annotated[float, Gt(0.0)] = 0.006
    #: ... or below this many times the noise of its single pixels (measured from the
    #: differences of neighbouring pixels; a flat face spreads by its noise alone;
    #: dimensionless)
    max_top_noise_ratio: Annotated[float, Gt(0.0)] = 1.5
    #: it lies at least this high above the belt
    min_level_m: Annotated[float, Ge(0.0)] = 0.008
    #: its outline's convex hull fills at least this share of the hull's minimum
    #: rectangle (rectangularity: halfway between a disc's or an ellipse's pi / 4 and
    #: a rectangle's 1; dimensionless)
    min_fill: Annotated[float, SHARE] = 0.89
    #: it covers at least this share of the object's cells, less a ring of edge cells
    min_cover: Annotated[float, SHARE] = 0.8
    #: width of that ring of part-covered edge cells, in cells
    ring_cells: Annotated[float, Ge(0.0)] = 1.0
    #: the narrowest box accepted (a dimensioner's minimum object size): a thin rod or
    #: the upright leg of an angle has a flat, rectangular top too
    min_width_m: Annotated[float, Ge(0.0)] = 0.04


@dataclass(frozen=True)
class MeasureConfig(Checked):
    """Measurement of one object (see :mod:`tofcell.app.vision.measure`)."""

    #: share of points trimmed at each end when taking extents along an axis
    extent_quantile: Annotated[float, Range(0.0, 0.5, hi_open=True)] = 0.002
    #: a box's top face: share of its points (taken back to the top plane along their
    #: rays) left out at each end of an axis; the extent is that of a uniform strip
    #: with the same inner quantiles, which the blur at the edges does not reach
    box_extent_quantile: Annotated[float, Range(0.0, 0.5, lo_open=True, hi_open=True)] = 0.1
    #: histogram bin of the quantiles: the error it leaves is far below the noise
    extent_bin_m: Annotated[float, Gt(0.0)] = 0.00005
    #: height of an object that is not a box: this quantile of its point heights
    height_quantile: Annotated[float, Range(0.0, 1.0, lo_open=True)] = 0.995
    #: quality falls linearly to 0 as the top face's noise reaches this
    quality_sigma_m: Annotated[float, Gt(0.0)] = 0.01
    #: quality is full from this many points (top-face points for a box) on
    quality_points: Annotated[int, Ge(1)] = 500
    #: objects with fewer foreground points are not measured
    min_points: Annotated[int, Ge(1)] = 10
    #: objects with fewer cells that got points are not measured
    min_cells: Annotated[int, Ge(1)] = 3
    #: an object with a pixel this close to the image border is truncated
    edge_px: Annotated[int, Ge(0)] = 3
    #: ... and so is one when more than this share of the pixels around it have no valid
    #: depth (where the camera saw nothing, the object may go on)
    max_unseen_border: Annotated[float, SHARE] = 0.3
    #: the top face among the object's points
    top_face: TopFaceConfig = field(default_factory=TopFaceConfig)


@dataclass(frozen=True)
class VoxelConfig(Checked):
    """Teizer's 3-D occupancy grid mode (see :mod:`tofcell.app.vision.voxels`)."""

    #: edge of a voxel
    voxel_m: Annotated[float, Gt(0.0)] = 0.01
    #: fill criterion: points a voxel needs to be full
    min_points: Annotated[int, Ge(1)] = 3
    #: frame subtraction: only points this far above the belt surface count
    low_m: Annotated[float, Ge(0.0)] = 0.006
    #: voxels reach this high above the belt
    max_height_m: Annotated[float, Gt(0.0)] = 0.6
    #: objects of fewer full voxels seen (by the fill criterion, before fill_below)
    #: are dropped
    min_voxels: Annotated[int, Ge(1)] = 20
    #: the space below a full voxel is taken as occupied (hidden from a camera above,
    #: and objects rest on the belt): walls stay joined to the base they stand on
    fill_below: bool = True


@dataclass(frozen=True)
class PipelineConfig(Checked):
    """Settings of the per-frame pipeline, one section per stage."""

    #: edge of a height-grid cell
    cell_m: Annotated[float, Between(0.001, 0.05)] = 0.005
    #: "grid2d": the conveyor paper's height grid (boxes, tools); "voxel3d": Teizer's
    #: 3-D occupancy grid (irregular objects, obstacles), see app.vision.voxels
    mode: Literal["grid2d", "voxel3d"] = "grid2d"
    #: what is computed once per calibration
    scene: SceneConfig = field(default_factory=SceneConfig)
    #: the object mask of the height grid
    mask: MaskConfig = field(default_factory=MaskConfig)
    #: labelling, joining and the area filter
    label: LabelConfig = field(default_factory=LabelConfig)
    #: touching objects cut at height steps
    split: SplitConfig = field(default_factory=SplitConfig)
    #: equal-height touching boxes cut at a reflectance seam
    seam: SeamConfig = field(default_factory=SeamConfig)
    #: the measurement of one object
    measure: MeasureConfig = field(default_factory=MeasureConfig)
    #: the cuboid test ("is it a box?")
    cuboid: CuboidConfig = field(default_factory=CuboidConfig)
    #: the 3-D occupancy grid mode
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
