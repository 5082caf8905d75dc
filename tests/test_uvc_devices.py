"""``tofcell devices``: one line and exit 0 without a USB bus; the emulated camera
listed with the URI that opens it."""

from __future__ import annotations

from pathlib import Path

import pytest

from tofcell.app.cli import main
from tofcell.hw.camera import open_camera
from tofcell.hw.errors import CameraError
from tofcell.hw.faults import FaultCause
from tofcell.hw.sim.scenario import load_scenario
from tofcell.hw.uvc import device, listing
from tofcell.hw.uvc.emulator import EmulatedBackend, EmulatedDevice


def test_devices_on_this_machine_is_one_line_and_exit_0(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["devices"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines
    if not listing.USB_SYSFS.is_dir():  # this VM: no USB bus
        assert lines == ["no USB bus on this machine (/sys/bus/usb is absent): no camera to list"]
    assert main(["devices", "--all"]) == 0


def test_devices_without_a_usb_bus(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    monkeypatch.setattr(listing, "USB_SYSFS", tmp_path / "no-bus")
    assert main(["devices", "--all"]) == 0
    (line,) = capsys.readouterr().out.splitlines()
    assert line.startswith("no USB bus on this machine")


def test_the_emulated_camera_is_listed_with_a_uri_that_opens_it() -> None:
    dev = EmulatedDevice(load_scenario("empty"))
    (line,) = listing.device_lines(EmulatedBackend([dev]))
    uri = line.split()[0]
    assert uri == "uvc://1209:7d01?serial=EMU0001&profile=emulated"
    iso = EmulatedDevice(load_scenario("empty"), transfer="iso")
    (line,) = listing.device_lines(EmulatedBackend([iso]), all_functions=True)
    assert "isochronous" in line
    assert listing.device_lines(EmulatedBackend([])) == [
        "no UVC camera that a known profile fits attached (0 UVC video functions seen) "
        "(--all: every UVC video function)"
    ]
    # the same URI on this machine: no USB bus (this VM), or a bus without it
    missing = (
        "no camera 1209:7d01 can be attached"
        if not listing.USB_SYSFS.is_dir()
        else "no camera 1209:7d01 serial EMU0001 on the bus"
    )
    with pytest.raises(CameraError, match=missing):
        open_camera(uri).open()


def test_a_camera_on_a_machine_without_a_usb_bus_is_told_the_bus_is_missing(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Not "no camera on the bus": there is no bus. One line naming what is missing,
    and the cause through the camera interface."""
    bus = tmp_path / "no-bus"
    monkeypatch.setattr(device, "USB_SYSFS", bus)
    cam = open_camera("uvc://2bc5:0401")
    with pytest.raises(CameraError) as e:
        cam.open()
    assert str(e.value) == (
        f"uvc://2bc5:0401: no USB bus on this machine ({bus} is absent): "
        "no camera 2bc5:0401 can be attached"
    )
    assert cam.fault is not None and cam.fault.cause is FaultCause.NO_USB_BUS
    assert cam.fault.message == str(e.value)


def test_config_check_validates_the_camera_profile_the_uri_names(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    prof = tmp_path / "cam.toml"
    prof.write_text('name = "cam"\ndepth_unit_m = -1.0\n')
    cell = tmp_path / "cell.toml"
    cell.write_text(
        f'[camera]\nuri = "uvc://2bc5:0401?profile={prof}"\n[classify]\nmodel = "none"\n'
    )
    assert main(["config", "--check", str(cell)]) == 2
    err = capsys.readouterr().err
    assert f"{cell}: camera.uri: {prof}: " in err and "depth_unit_m" in err
    prof.write_text('name = "cam"\nvendor_id = 0x2bc5\n')
    assert main(["config", "--check", str(cell)]) == 0
    assert capsys.readouterr().out == f"{cell}: valid\n"
    prof.write_text('name = "cam"\nvendor_id = 0x8086\n')  # another vendor's camera
    assert main(["config", "--check", str(cell)]) == 2
    assert "is for 8086:0000, not 2bc5:0401" in capsys.readouterr().err


def test_a_camera_without_permission_is_reported_naming_the_udev_rule() -> None:
    dev = EmulatedDevice(load_scenario("empty"))
    dev.access_denied = True
    (line,) = listing.device_lines(EmulatedBackend([dev]))
    assert line.startswith("1209:7d01  (bus 1 address 2): cannot read it:")
    assert "/etc/udev/rules.d/70-tofcell-camera.rules" in line
    cam = open_camera("uvc://emulated?scenario=empty")
    cam.emulator.access_denied = True  # type: ignore[attr-defined]
    with pytest.raises(CameraError, match="no permission: install the udev rule"):
        cam.open()
