"""The one reason enum: every way a frame can be lost or give no objects.

The pipeline gives the reasons of its own stages, the runner those of the source
(timeouts, bad frames, gaps in the counter); the stats count them by member, and the
PLC status bits will be built from them. The values are the names in logs and files.
"""

from __future__ import annotations

import enum


class Reason(enum.StrEnum):
    """Why a frame was lost or gave no objects."""

    #: no frame arrived within the grab timeout
    TIMEOUT = "timeout"
    #: the camera or recording gave a malformed frame (an undecodable message, a wrong
    #: dtype, a counter or clock going back): the frame is lost
    BAD_FRAME = "bad_frame"
    #: the frame's image size is not the calibration's
    WRONG_SHAPE = "wrong_shape"
    #: no pixel of the belt region had a valid depth
    NO_VALID_PIXELS = "no_valid_pixels"
    #: a stage of the pipeline failed on the frame (logged with its traceback)
    PIPELINE_ERROR = "pipeline_error"
    #: frames the camera never delivered (gaps in the frame counter)
    DROPPED = "dropped"
    #: frames of the stream from its first (the camera's open) to the loop's first that
    #: neither the calibration at start nor the loop took: they passed while the process
    #: was starting (calibrating, opening sinks, compiling the kernels)
    STARTING = "starting"
    #: frames the camera delivered that the processing loop never took: the capture
    #: queue was full and a newer frame replaced them (newest frame wins; the loop was
    #: slower than the camera)
    OVERRUN = "overrun"
