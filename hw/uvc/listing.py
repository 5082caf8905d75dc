"""``tofcell devices``: the UVC cameras attached, as lines of text.

Each camera that a known profile fits (its VID:PID, or the generic profile's
formats) is one line with the URI that opens it; ``all_functions`` lists every UVC
video function with its formats too. A machine without a USB bus, without libusb or
without a camera gets one line that says so (the command still succeeds).
"""

from __future__ import annotations

import sys
from typing import Any

from tofcell.hw.errors import CameraError
from tofcell.hw.uvc.device import (
    USB_SYSFS,
    Found,
    Unreadable,
    choose,
    default_backend,
    find_devices,
)
from tofcell.hw.uvc.profile import GENERIC, CameraProfile, load_profile, shipped_profiles


def _formats(f: Found) -> str:
    return "; ".join(
        f"if{vs.number} {vs.transfer} "
        + ",".join(f"{fm.name} {fr.width}x{fr.height}" for fm in vs.formats for fr in fm.frames)
        for vs in f.function.streaming
    )


def _profile_for(f: Found, profiles: list[CameraProfile]) -> CameraProfile | None:
    """The first profile made for this VID:PID, else the generic one if its formats fit."""
    for p in sorted(profiles, key=lambda p: p.vendor_id == 0):
        if not p.matches(f.vendor_id, f.product_id):
            continue
        try:
            choose(f.function, p.depth_format, p.width_px, p.height_px)
            if p.amplitude_format:
                choose(f.function, p.amplitude_format, p.width_px, p.height_px)
        except CameraError:
            continue
        return p
    return None


def device_lines(backend: Any = None, all_functions: bool = False) -> list[str]:
    """The lines of ``tofcell devices`` (see the module)."""
    if backend is None:
        if sys.platform.startswith("linux") and not USB_SYSFS.is_dir():
            return [f"no USB bus on this machine ({USB_SYSFS} is absent): no camera to list"]
        backend = default_backend()
        if backend is None:
            return ["no libusb on this machine (pip install libusb-package): no camera to list"]
    profiles = [load_profile(n) for n in shipped_profiles()]
    unreadable: list[Unreadable] = []
    try:
        found = list(find_devices(backend, unreadable))
    except CameraError as e:
        return [f"cannot list the USB devices: {e}"]
    lines = []
    for u in unreadable:
        fits = any(p.vendor_id and p.matches(u.vendor_id, u.product_id) for p in profiles)
        if fits or all_functions:
            lines.append(
                f"{u.vendor_id:04x}:{u.product_id:04x}  (bus {u.bus} address {u.address}): "
                f"cannot read it: {u.fault}"
            )
    for f in found:
        p = _profile_for(f, profiles)
        serial = f"?serial={f.serial}" if f.serial else ""
        sep = "&" if serial else "?"
        head = f"{f.vendor_id:04x}:{f.product_id:04x}"
        where = f"bus {f.bus} address {f.address}"
        if p is not None:
            prof = "" if p.name == GENERIC else f"{sep}profile={p.name}"
            iso = any(vs.transfer == "iso" for vs in f.function.streaming)
            note = (
                ", isochronous: the pyusb driver cannot stream it (docs/camera.md)" if iso else ""
            )
            lines.append(
                f"uvc://{head}{serial}{prof}  {f.product or '?'}  ({where}, {p.name}{note})"
            )
        elif all_functions:
            lines.append(f"{head}  {f.product or '?'}  ({where}, no profile): {_formats(f)}")
    if not lines:
        what = "UVC camera" if all_functions else "UVC camera that a known profile fits"
        hint = "" if all_functions else " (--all: every UVC video function)"
        return [f"no {what} attached ({len(found)} UVC video functions seen){hint}"]
    return lines
