"""The per-frame vision stages (scene, grid, segment, split, objects, measure, voxels)
and the thin :class:`~tofcell.app.vision.pipeline.Pipeline` that runs them."""
