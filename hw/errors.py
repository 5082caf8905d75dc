"""The base of tofcell's one exception tree, and the errors of devices and recordings.

Every error that tofcell raises on purpose derives from :class:`TofcellError`, so
the CLI and the daemon can tell a reported problem (one clear line for the
operator) from a bug (a traceback for the developer). Each layer names its own
errors beside its code: devices and recordings here, calibration in
:mod:`tofcell.calib.errors`, models in :mod:`tofcell.models.errors`. ``hw`` is the
lowest layer, so the base lives here.
"""

from __future__ import annotations


class TofcellError(Exception):
    """Base class of every error tofcell raises on purpose."""


class ConfigError(TofcellError):
    """A configuration value, scenario file, camera URI or command-line argument is
    wrong. The message names the file and the field (or the option)."""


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
