"""The one exception tree of tofcell.

Every error that tofcell raises on purpose derives from :class:`TofcellError`, so
the CLI and the daemon can tell a reported problem (one clear line for the
operator) from a bug (a traceback for the developer). ``hw`` is the lowest layer,
so the tree lives here and the other packages import it.
"""

from __future__ import annotations


class TofcellError(Exception):
    """Base class of every error tofcell raises on purpose."""


class ConfigError(TofcellError):
    """A configuration value, scenario file or command-line argument is wrong.

    The message names the file and the field.
    """


class CameraError(TofcellError):
    """A camera could not be opened, or failed while streaming."""


class FrameTimeout(CameraError):
    """No frame arrived within the timeout given to ``grab``."""


class EndOfStream(CameraError):
    """A finite source (a recording, a scenario of fixed length) has no more frames."""


class FrameError(CameraError):
    """A frame from a backend is malformed (shape, dtype, timestamps)."""


class RecordingError(TofcellError):
    """An MCAP recording is unreadable or does not follow the expected conventions.

    The message names the file and, where it applies, the topic and message index.
    """


class CalibrationError(TofcellError):
    """Calibration was refused (with the reason) or a calibration file is invalid."""


class ModelError(TofcellError):
    """A classifier model directory is missing, tampered, incompatible or invalid, or
    training was refused. The message names the file and the field."""
