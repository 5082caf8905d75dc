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


#: exit status of ``tofcell run`` when it cannot start from its configuration,
#: calibration or model (sysexits.h EX_CONFIG); the systemd unit does not restart on it
#: (``RestartPreventExitStatus=78``): a restart would meet the same file
EX_CONFIG = 78


class InvalidSetup(TofcellError):
    """``tofcell run`` cannot start from what it was given to start from: the
    configuration file, the camera URI, the calibration file or the model is invalid
    (the message names the file and the key). Not a fault that a restart could clear:
    exit :data:`EX_CONFIG`. Raised from the layer's own error (a :class:`ConfigError`,
    ``CalibrationError`` or ``ModelError``) by the CLI, which knows where it started."""

    exit_code = EX_CONFIG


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
