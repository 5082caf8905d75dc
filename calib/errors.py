"""Errors of the belt calibration (under tofcell's one base, :class:`TofcellError`)."""

from __future__ import annotations

from tofcell.hw.errors import TofcellError


class CalibrationError(TofcellError):
    """Calibration was refused (with the reason), a calibration file is invalid, or a
    calibration does not fit the camera it is used with."""


class BeltNotEmpty(CalibrationError):
    """Calibration was refused because the frames show objects on the belt (the
    calibration at start waits for an empty belt and tries again)."""
