"""The systemd service: ``tofcell install-service`` in a throw-away root (installed,
installed again, removed, purged), its drop-ins for port 502 and the PLC network, the
unit's properties, ``systemd-analyze verify`` and the exposure of ``systemd-analyze
security --offline=yes`` (when the tool exists), and the thread counts at start."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_cli_errors import read_unit
from tofcell.app.cli import main
from tofcell.app.service import (
    CONFIG_PATH,
    DROPIN_DIR,
    ENV_PATH,
    NETWORK_DROPIN,
    PRIVILEGED_PORT_DROPIN,
    STATE_DIRS,
    SYSUSERS_PATH,
    UNIT_PATH,
    VIDEO_DROPIN,
    limit_threads,
)

ROOT = Path(__file__).resolve().parent.parent
UNIT = ROOT / "systemd" / "tofcell.service"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="no systemd-analyze here")
#: the exposure the issue asks for at most
MAX_EXPOSURE = 1.5


def install(capsys: pytest.CaptureFixture[str], root: Path, *extra: str) -> list[str]:
    code = main(["install-service", "--root", str(root), *extra])
    out = capsys.readouterr()
    assert code == 0, out.err
    return out.out.splitlines()


def config_file(tmp_path: Path, text: str) -> str:
    p = tmp_path / "site.toml"
    p.write_text(text, encoding="utf-8")
    return str(p)


def has_user(root: Path) -> bool:
    passwd = root / "etc/passwd"
    return passwd.exists() and any(
        line.startswith("tofcell:") for line in passwd.read_text().splitlines()
    )


def test_install_then_uninstall_in_a_throwaway_root(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = tmp_path / "root"
    root.mkdir()
    out = install(capsys, root, "--venv", "/opt/tofcell/venv")
    assert out[-1].startswith("next: commission the cell")
    unit = read_unit(root / UNIT_PATH)["Service"]
    assert unit["ExecStart"] == ["/opt/tofcell/venv/bin/tofcell run"]
    for rel in (SYSUSERS_PATH, ENV_PATH, CONFIG_PATH, *STATE_DIRS):
        assert (root / rel).exists(), rel
    assert not (root / DROPIN_DIR).exists()  # loopback, port 5020: nothing to open
    if shutil.which("systemd-sysusers") and os.geteuid() == 0:
        assert has_user(root)
        assert any("systemd-sysusers" in line for line in out)
    assert not any(line.startswith("ran systemctl") for line in out)  # not the real root
    # the installed configuration is valid and logs where the unit lets it write
    assert main(["config", "--check", str(root / CONFIG_PATH)]) == 0
    capsys.readouterr()
    assert 'dir = "/var/log/tofcell"' in (root / CONFIG_PATH).read_text()

    # an admin's files survive a second install
    (root / ENV_PATH).write_text("TOFCELL_MODEL=none\n")
    out = install(capsys, root, "--venv", "/opt/tofcell/venv")
    assert f"kept {root / ENV_PATH}" in out
    assert (root / ENV_PATH).read_text() == "TOFCELL_MODEL=none\n"

    # uninstall keeps configuration, calibration and logs
    (root / STATE_DIRS[0] / "calib.json").write_text("{}")
    assert main(["install-service", "--root", str(root), "--uninstall"]) == 0
    capsys.readouterr()
    assert not (root / UNIT_PATH).exists() and not (root / SYSUSERS_PATH).exists()
    assert (root / ENV_PATH).exists() and (root / STATE_DIRS[0] / "calib.json").exists()
    # purge: everything, the user too
    assert main(["install-service", "--root", str(root), "--uninstall", "--purge"]) == 0
    capsys.readouterr()
    assert not (root / "etc/tofcell").exists()
    assert not any((root / rel).exists() for rel in STATE_DIRS)
    assert not has_user(root)


def test_port_502_gets_the_capability_only_then(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = tmp_path / "root"
    root.mkdir()
    cfg = config_file(tmp_path, "[modbus]\nport = 502\n")
    install(capsys, root, "--config", cfg)
    dropin = read_unit(root / DROPIN_DIR / PRIVILEGED_PORT_DROPIN)["Service"]
    assert dropin["AmbientCapabilities"] == ["CAP_NET_BIND_SERVICE"]
    assert dropin["CapabilityBoundingSet"] == ["CAP_NET_BIND_SERVICE"]
    assert dropin["PrivateUsers"] == ["no"]
    # the main unit has no capability at all
    assert read_unit(root / UNIT_PATH)["Service"]["AmbientCapabilities"] == [""]
    # the site moves to port 5020: the next install takes the drop-in away
    installed = root / CONFIG_PATH
    installed.write_text(installed.read_text().replace("port = 502", "port = 5020"))
    out = install(capsys, root)
    assert f"removed {root / DROPIN_DIR / PRIVILEGED_PORT_DROPIN}" in out
    # a client (we write into the PLC on its 502) needs no privilege
    root2 = tmp_path / "root2"
    root2.mkdir()
    cfg = config_file(tmp_path, '[modbus]\nmode = "client"\n[modbus.client]\nport = 502\n')
    install(capsys, root2, "--config", cfg)
    assert not (root2 / DROPIN_DIR / PRIVILEGED_PORT_DROPIN).exists()


@pytest.mark.parametrize(
    ("text", "extra", "allowed"),
    [
        ('[modbus]\nbind = "192.168.10.5"\nallow = ["192.168.10.20"]\n', [], ["192.168.10.20/32"]),
        ('[modbus]\nbind = "0.0.0.0"\n', ["--allow-ip", "10.0.0.0/24"], ["10.0.0.0/24"]),
        ('[modbus]\nbind = "0.0.0.0"\n', [], ["any"]),
        (
            '[modbus]\nmode = "client"\n[modbus.client]\nhost = "10.1.2.3"\n',
            [],
            ["10.1.2.3/32"],
        ),
        ('[modbus]\nmode = "client"\n[modbus.client]\nhost = "plc.local"\n', [], ["any"]),
        # the technician's browser, anywhere on the cell's network
        ('[status_page]\nenabled = true\nbind = "0.0.0.0"\n', [], ["any"]),
    ],
    ids=["server-allow", "allow-ip", "server-anyone", "client-ip", "client-name", "status-page"],
)
def test_the_plc_network_drop_in(
    text: str,
    extra: list[str],
    allowed: list[str],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    root = tmp_path / "root"
    root.mkdir()
    install(capsys, root, "--config", config_file(tmp_path, text), *extra)
    dropin = read_unit(root / DROPIN_DIR / NETWORK_DROPIN)["Service"]
    assert dropin["IPAddressAllow"] == allowed
    assert read_unit(root / UNIT_PATH)["Service"]["IPAddressAllow"] == ["localhost"]


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--purge"], "--purge: only with --uninstall"),
        (["--allow-ip", "plc.local"], "--allow-ip 'plc.local': not an IP address"),
        (["--venv", "venv"], "--venv venv: need an absolute path"),
        (["--uninstall", "--venv", "/x"], "--uninstall takes no"),
    ],
)
def test_install_argument_errors_are_one_line(
    argv: list[str], expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["install-service", "--root", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err
    assert not (tmp_path / UNIT_PATH).exists()


def test_an_invalid_configuration_is_refused_before_anything_is_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = config_file(tmp_path, "[modbus]\nport = 70000\n")
    root = tmp_path / "root"
    root.mkdir()
    assert main(["install-service", "--root", str(root), "--config", cfg]) == 2
    assert "site.toml" in capsys.readouterr().err
    assert list(root.iterdir()) == []


def test_the_unit_is_a_notify_service_that_does_not_loop_on_a_bad_configuration() -> None:
    s = read_unit(UNIT)["Service"]
    assert s["Type"] == ["notify"] and s["NotifyAccess"] == ["main"]
    assert float(s["WatchdogSec"][0]) > 0
    assert s["Restart"] == ["on-failure"]
    assert s["RestartPreventExitStatus"] == ["78"]
    assert s["User"] == ["tofcell"]
    for key in ("StateDirectory", "CacheDirectory", "LogsDirectory"):
        assert s[key] == ["tofcell"], key
    # numba's JIT needs writable-then-executable memory; the PLC needs the network
    assert "MemoryDenyWriteExecute" not in s and "PrivateNetwork" not in s
    assert s["CapabilityBoundingSet"] == [""] and s["AmbientCapabilities"] == [""]
    assert s["DeviceAllow"] == ["char-usb_device rw"]


def installed_roots(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> dict[str, Path]:
    """The unit installed with this venv (ExecStart exists) for three sites."""
    sites = {
        "default": "",
        "port-502-plc-network": '[modbus]\nbind = "192.168.10.5"\nport = 502\n'
        'allow = ["192.168.10.20"]\n',
        "anyone": '[modbus]\nbind = "0.0.0.0"\n',
        "v4l2-camera": '[camera]\nuri = "v4l2:///dev/video2?profile=generic"\n',
    }
    roots = {}
    for name, text in sites.items():
        root = tmp_path / name
        root.mkdir()
        extra = ["--config", config_file(tmp_path, text)] if text else []
        install(capsys, root, "--venv", sys.prefix, *extra)
        roots[name] = root
    return roots


@needs_analyze
def test_systemd_analyze_verifies_the_unit_and_its_drop_ins(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert ANALYZE is not None
    for name, root in installed_roots(tmp_path, capsys).items():
        proc = subprocess.run(
            [ANALYZE, "verify", str(root / UNIT_PATH)],
            capture_output=True,
            text=True,
            check=False,
            timeout=120,
        )
        # no unknown key, no bad value (those are warnings with exit 0), nothing missing
        assert proc.returncode == 0 and not proc.stderr.strip(), (name, proc.stderr)


def exposure(root: Path | None) -> float:
    assert ANALYZE is not None
    argv = [ANALYZE, "security", "--offline=yes", "--no-pager"]
    argv += [f"--root={root}", "tofcell.service"] if root else [str(UNIT)]
    proc = subprocess.run(argv, capture_output=True, text=True, check=False, timeout=120)
    m = re.search(r"Overall exposure level for tofcell\.service: ([\d.]+)", proc.stdout)
    assert m, proc.stdout[-2000:] + proc.stderr
    return float(m.group(1))


@needs_analyze
def test_the_exposure_is_at_most_1_5(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The packaged unit, and the installed ones with their drop-ins (docs/service.md)."""
    assert exposure(None) <= MAX_EXPOSURE
    figures = {name: exposure(root) for name, root in installed_roots(tmp_path, capsys).items()}
    assert all(v <= MAX_EXPOSURE for v in figures.values()), figures
    # the drop-ins cost something: the measure sees them
    assert figures["port-502-plc-network"] > figures["default"]
    assert figures["v4l2-camera"] > figures["default"]


def test_a_camera_of_the_kernel_gets_the_video_node_drop_in(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A v4l2:// camera is a /dev/videoN of the host (renumbered at a replug): the
    unit's private /dev cannot hold it. Without this drop-in the service could not
    open the camera its configuration names."""
    root = tmp_path / "root"
    root.mkdir()
    cfg = config_file(tmp_path, '[camera]\nuri = "v4l2:///dev/video2?profile=generic"\n')
    install(capsys, root, "--config", cfg)
    s = read_unit(root / DROPIN_DIR / VIDEO_DROPIN)["Service"]
    assert s["PrivateDevices"] == ["no"] and s["DevicePolicy"] == ["closed"]
    assert s["DeviceAllow"] == ["char-video4linux rw"]
    assert s["SupplementaryGroups"] == ["video"]
    # the USB camera's (uvc://) and the default simulated cell's need none
    for uri in ("uvc://2bc5:0401", "sim://default", "v4l2://emulated"):
        other = tmp_path / uri.split(":")[0]
        other.mkdir(exist_ok=True)
        install(capsys, other, "--config", config_file(tmp_path, f'[camera]\nuri = "{uri}"\n'))
        assert not (other / DROPIN_DIR / VIDEO_DROPIN).exists(), uri
    # and an uninstall removes it with the unit
    assert main(["install-service", "--root", str(root), "--uninstall"]) == 0
    assert not (root / DROPIN_DIR / VIDEO_DROPIN).exists()


def test_thread_counts_are_set_at_start() -> None:
    import numba
    import numpy as np
    from threadpoolctl import threadpool_info, threadpool_limits

    np.linalg.eigh(np.eye(3))  # BLAS loaded
    with threadpool_limits(limits=2):  # whatever the environment said
        limit_threads(1)
        assert all(p["num_threads"] == 1 for p in threadpool_info()), threadpool_info()
        assert numba.get_num_threads() == 1


def test_make_install_runs_install_service_from_the_venv_it_makes(tmp_path: Path) -> None:
    """``make install`` / ``make uninstall`` (dry run): the venv, then the command."""
    venv = tmp_path / "venv"
    cmds = {}
    for target in ("install", "uninstall"):
        proc = subprocess.run(
            ["make", "-n", "--no-print-directory", "-C", str(ROOT), target, f"SERVICE_VENV={venv}"],
            capture_output=True,
            text=True,
            check=True,
        )
        cmds[target] = proc.stdout.splitlines()
    assert cmds["install"][0].endswith(f"-m venv {venv}")
    assert cmds["install"][-1] == f"{venv}/bin/tofcell install-service --venv {venv}"
    assert cmds["uninstall"] == [
        f"{venv}/bin/tofcell install-service --uninstall",
        f"rm -rf {venv}",
    ]
