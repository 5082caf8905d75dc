"""Errors of the tool classifier (under tofcell's one base, :class:`TofcellError`)."""

from __future__ import annotations

from tofcell.hw.errors import TofcellError


class ModelError(TofcellError):
    """A classifier model directory is missing, tampered, incompatible or invalid, or
    training was refused. The message names the file and the field."""


class FeatureError(ModelError):
    """An object has too few points (or voxels) for its shape features: it stays an
    object, without a class from its shape."""
