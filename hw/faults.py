"""Why a camera gives no frames: the cause its backend knows, backend-neutral.

A backend that can tell why (the USB driver: the device unplugged, no permission, a
stalled endpoint, a stream that stopped) reports a :class:`CameraFault` through
:attr:`tofcell.hw.camera.Camera.fault` (what keeps frames from coming now) and
:attr:`~tofcell.hw.camera.Camera.last_fault` (the latest one, kept after it passed);
the runner carries them into the status line, ``/cell/status`` and the Modbus camera
block (``camera_fault``, ``camera_last_fault``). A source that has no such causes
(the simulator, a recording) reports none. The causes are named here once; the
register codes of the PLC follow them (``CameraFaultCode`` in the register map).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class FaultCause(enum.StrEnum):
    """Why the camera does not deliver (or dropped a frame)."""

    #: the device went away while open (USB: ENODEV), not back yet
    UNPLUGGED = "unplugged"
    #: the camera is not on the bus (at the open, or since it went)
    ABSENT = "absent"
    #: the machine has no USB bus at all (/sys/bus/usb absent): no camera can be there
    NO_USB_BUS = "no_usb_bus"
    #: the device is there but the process may not open it (EACCES/EPERM: the udev
    #: rule is missing)
    NO_PERMISSION = "no_permission"
    #: the library the backend needs is not installed (libusb)
    NO_DRIVER = "no_driver"
    #: another process or driver holds the device (EBUSY)
    BUSY = "busy"
    #: an endpoint stalled (EPIPE): the halt cleared, the frame in progress dropped
    STALLED = "stalled"
    #: no frame within the grab's timeout (the stream still open)
    TIMEOUT = "timeout"
    #: the device sent nothing for a long while: closed and opened again
    NOT_STREAMING = "not_streaming"
    #: a payload of the wrong length, a bad header or the error bit: the frame dropped
    BAD_PAYLOAD = "bad_payload"
    #: the device opened but refuses the stream the profile asks for (format, size,
    #: negotiation, intrinsics)
    REFUSED = "refused"
    #: any other device error
    IO = "io"


@dataclass(frozen=True)
class CameraFault:
    """One fault of the camera: its cause and the backend's one-line message."""

    cause: FaultCause
    message: str

    def describe(self) -> str:
        """``"unplugged: <message>"``: the cause in words, then the backend's line."""
        return f"{self.cause.value.replace('_', ' ')}: {self.message}"
