"""The cell as a systemd service: install and remove it, and the process' thread counts.

:func:`install` writes, under a root folder (``/`` on the cell computer, a throw-away
folder in the tests):

* ``etc/systemd/system/tofcell.service``: the packaged unit (``systemd/tofcell.service``)
  with ``ExecStart`` pointing at the venv tofcell runs from;
* ``etc/systemd/system/tofcell.service.d/``: the drop-ins the configuration needs:
  ``privileged-port.conf`` (``CAP_NET_BIND_SERVICE``, and no user namespace, whose
  capability would not count for the host's ports) only when the Modbus server listens
  on a port below 1024 (502); ``network.conf`` (``IPAddressAllow=``) when something
  listens beyond loopback or connects to a PLC: the PLC's addresses (``modbus.allow``,
  ``modbus.client.host``, ``--allow-ip``), else any;
* ``etc/udev/rules.d/70-tofcell-camera.rules``: the USB cameras (by VID:PID: the
  camera profiles' and the configuration's ``uvc://`` URI) for the group ``tofcell``,
  nothing broader (:mod:`tofcell.hw.uvc.udev`);
* ``etc/sysusers.d/tofcell.conf``: the user ``tofcell``, created at once with
  ``systemd-sysusers --root`` when that tool exists (else at the next boot);
* ``etc/tofcell/tofcell.env`` and ``etc/tofcell/tofcell.toml``: the environment file
  and a starter configuration, each only when there is none (an admin's file is never
  replaced); the examples beside them are refreshed;
* ``var/lib/tofcell``, ``var/cache/tofcell``, ``var/log/tofcell`` (systemd would create
  them at the first start; made here so that commissioning can write the calibration
  before that).

Every file goes through :mod:`tofcell.hw.files` (complete or not at all). Only when the
root is ``/`` and systemd runs (``/run/systemd/system``) does it call ``systemctl
daemon-reload`` (and, to remove, ``systemctl disable --now``). :func:`uninstall`
removes what install wrote except the configuration, the calibration and the logs;
``purge`` removes those and the user too.

:func:`limit_threads`: one BLAS thread (threadpoolctl) and one numba thread for the
whole process, set at start of ``tofcell run``: the kernels are single-threaded and a
fixed count keeps replays byte-identical.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from tofcell.app.config import CellConfig, load_config
from tofcell.hw.errors import ConfigError, TofcellError
from tofcell.hw.files import read_text, write_text

log = logging.getLogger("tofcell.service")

UNIT = "tofcell.service"
USER = "tofcell"
#: where each installed file goes, relative to the root
UNIT_PATH = Path("etc/systemd/system") / UNIT
DROPIN_DIR = Path("etc/systemd/system") / f"{UNIT}.d"
SYSUSERS_PATH = Path("etc/sysusers.d/tofcell.conf")
UDEV_PATH = Path("etc/udev/rules.d/70-tofcell-camera.rules")
ETC_DIR = Path("etc/tofcell")
ENV_PATH = ETC_DIR / "tofcell.env"
CONFIG_PATH = ETC_DIR / "tofcell.toml"
#: the unit's StateDirectory=, CacheDirectory=, LogsDirectory=
STATE_DIRS = (Path("var/lib/tofcell"), Path("var/cache/tofcell"), Path("var/log/tofcell"))
#: the venv the packaged unit names
DEFAULT_VENV = Path("/opt/tofcell/venv")
PRIVILEGED_PORT_DROPIN = "privileged-port.conf"
NETWORK_DROPIN = "network.conf"
VIDEO_DROPIN = "video-node.conf"


def packaged(name: str) -> str:
    """A file of the packaged ``systemd`` folder (unit, examples, sysusers line)."""
    return (resources.files("tofcell.systemd") / name).read_text(encoding="utf-8")


def unit_text(venv: Path) -> str:
    """The packaged unit with ``ExecStart`` at ``venv``'s tofcell."""
    out = []
    for line in packaged(UNIT).splitlines():
        if line.startswith("ExecStart="):
            line = f"ExecStart={venv / 'bin' / 'tofcell'} run"
        out.append(line)
    return "\n".join(out) + "\n"


def _is_loopback(host: str) -> bool:
    if host in ("localhost", ""):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _ip_or_net(text: str, what: str) -> str:
    try:
        return str(ipaddress.ip_network(text, strict=False))
    except ValueError:
        raise ConfigError(f"{what} {text!r}: not an IP address or network (CIDR)") from None


def privileged_port_dropin(cell: CellConfig) -> str | None:
    """The drop-in for a Modbus server on a port below 1024 (None: not needed)."""
    m = cell.modbus
    if m.mode != "server" or not 0 < m.port < 1024:
        return None
    return (
        f"# written by tofcell install-service: modbus.port = {m.port} needs\n"
        "# CAP_NET_BIND_SERVICE; a capability inside a user namespace does not count for\n"
        "# the host's ports, so this unit runs without PrivateUsers=\n"
        "[Service]\n"
        "CapabilityBoundingSet=CAP_NET_BIND_SERVICE\n"
        "AmbientCapabilities=CAP_NET_BIND_SERVICE\n"
        "PrivateUsers=no\n"
    )


def video_dropin(cell: CellConfig) -> str | None:
    """The drop-in for a camera the kernel serves (``camera.uri`` ``v4l2://``; None for
    any other, and for the emulated nodes). The unit's own /dev (``PrivateDevices=``)
    holds the USB nodes only; a video node gets a new number at each replug
    (``/dev/videoN``), so no path can be bound: the unit keeps the host's /dev with the
    device policy closed to all but the USB and video4linux character devices, and the
    user joins the node's group (``video`` on Debian and most distributions)."""
    uri = cell.camera.uri
    if not uri.startswith("v4l2://") or uri.startswith("v4l2://emulated"):
        return None
    return (
        f"# written by tofcell install-service: camera.uri = {uri} is a video node\n"
        "# of the kernel's driver; /dev/videoN changes number at a replug, so no\n"
        "# path is bound: the host's /dev, every device closed but USB and video4linux\n"
        "[Service]\n"
        "PrivateDevices=no\n"
        "DevicePolicy=closed\n"
        "DeviceAllow=char-video4linux rw\n"
        "SupplementaryGroups=video\n"
    )


def network_dropin(cell: CellConfig, allow_ip: tuple[str, ...] = ()) -> str | None:
    """The drop-in that opens the unit's IP allow list (loopback only) to the PLC:
    ``allow_ip``, ``modbus.allow`` and ``modbus.client.host`` when they are addresses;
    any address when something listens beyond loopback (the PLC interface, the live
    view, the status page) or connects out and no address is known. None when
    everything stays on loopback."""
    m, live = cell.modbus, cell.live
    needs = (m.mode == "server" and not _is_loopback(m.bind)) or (
        m.mode == "client" and not _is_loopback(m.client.host)
    )
    page = cell.status_page
    # viewers (Foxglove, a technician's browser): anywhere
    viewers = (live.enabled and not _is_loopback(live.host)) or (
        page.enabled and not _is_loopback(page.bind)
    )
    needs |= viewers
    if not needs and not allow_ip:
        return None
    allowed = [_ip_or_net(a, "--allow-ip") for a in allow_ip]
    unknown = viewers
    if m.mode == "server" and not _is_loopback(m.bind):
        allowed += [_ip_or_net(a, "modbus.allow") for a in m.allow]
        unknown |= not m.allow
    if m.mode == "client" and not _is_loopback(m.client.host):
        try:
            allowed.append(str(ipaddress.ip_network(m.client.host)))
        except ValueError:  # a host name: its address is not known here
            unknown = True
    if unknown and not allow_ip:
        log.warning(
            "the cell listens beyond loopback (or connects to a PLC by name) and no PLC "
            "address is known (modbus.allow, --allow-ip): the unit allows every address"
        )
        allowed = ["any"]
    return (
        "# written by tofcell install-service from the configuration: the PLC's addresses\n"
        "[Service]\n" + "".join(f"IPAddressAllow={a}\n" for a in dict.fromkeys(allowed))
    )


class InstallError(TofcellError):
    """A command of the installation (systemd-sysusers, systemctl, userdel) failed."""


@dataclass
class InstallReport:
    """What :func:`install` or :func:`uninstall` did (paths under the root)."""

    written: list[Path] = field(default_factory=list)
    kept: list[Path] = field(default_factory=list)
    removed: list[Path] = field(default_factory=list)
    commands: list[list[str]] = field(default_factory=list)


def _systemd_runs(root: Path) -> bool:
    return root == Path("/") and Path("/run/systemd/system").is_dir()


def _run(cmd: list[str], report: InstallReport) -> None:
    report.commands.append(cmd)
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["no message"])[-1]
        raise InstallError(f"{' '.join(cmd)}: exit {proc.returncode}: {last}")


def check_allow_ip(values: tuple[str, ...]) -> None:
    """ConfigError unless each of ``--allow-ip`` is an address or a network."""
    for v in values:
        _ip_or_net(v, "--allow-ip")


def install(
    root: Path,
    venv: Path | None = None,
    config: Path | None = None,
    allow_ip: tuple[str, ...] = (),
) -> InstallReport:
    """Install the service under ``root`` (see the module docstring). ``venv``: the one
    ExecStart runs (default: the running one); ``config``: a configuration to install
    as ``/etc/tofcell/tofcell.toml`` when there is none (checked first). The drop-ins
    follow the configuration that is then in place."""
    report = InstallReport()
    venv = Path(sys.prefix) if venv is None else venv
    if not venv.is_absolute():
        raise ConfigError(f"--venv {venv}: need an absolute path (the unit's ExecStart)")
    check_allow_ip(allow_ip)
    starter = read_text(config, "the configuration") if config else packaged("tofcell.toml.example")
    if config is not None:
        load_config(config)  # an invalid file is refused before anything is written
    files = {
        UNIT_PATH: unit_text(venv),
        SYSUSERS_PATH: packaged("tofcell.sysusers"),
        ETC_DIR / "tofcell.env.example": packaged("tofcell.env.example"),
        ETC_DIR / "tofcell.toml.example": packaged("tofcell.toml.example"),
    }
    for rel, text in files.items():
        _write(root, rel, text, report)
    for rel, text in {ENV_PATH: packaged("tofcell.env.example"), CONFIG_PATH: starter}.items():
        if (root / rel).exists():
            report.kept.append(rel)
            if rel == CONFIG_PATH and config is not None:
                log.warning(
                    "%s is there and kept: %s not installed (edit it, or remove it first)",
                    root / rel,
                    config,
                )
        else:
            _write(root, rel, text, report)
    cell = load_config(root / CONFIG_PATH)
    _write(root, UDEV_PATH, _udev_text(cell), report)
    dropins = {
        PRIVILEGED_PORT_DROPIN: privileged_port_dropin(cell),
        NETWORK_DROPIN: network_dropin(cell, allow_ip),
        VIDEO_DROPIN: video_dropin(cell),
    }
    for name, dropin in dropins.items():
        rel = DROPIN_DIR / name
        if dropin is not None:
            _write(root, rel, dropin, report)
        elif (root / rel).exists():
            (root / rel).unlink()
            report.removed.append(rel)
    sysusers = shutil.which("systemd-sysusers")
    if sysusers is not None and os.geteuid() == 0:
        _run([sysusers, f"--root={root}", str(root / SYSUSERS_PATH)], report)
    else:
        log.warning(
            "the user %s is created at the next boot (systemd-sysusers.service): %s",
            USER,
            "no systemd-sysusers here" if sysusers is None else "not run as root",
        )
    for rel in STATE_DIRS:
        d = root / rel
        d.mkdir(parents=True, exist_ok=True)
        d.chmod(0o750)
        _chown(root, d)
    if _systemd_runs(root):
        _run(["systemctl", "daemon-reload"], report)
        if shutil.which("udevadm") is not None:
            _run(["udevadm", "control", "--reload-rules"], report)
            _run(["udevadm", "trigger", "--subsystem-match=usb"], report)
    return report


def _udev_text(cell: CellConfig) -> str:
    from tofcell.hw.uvc.udev import camera_ids, udev_rules

    return udev_rules(camera_ids(cell.camera.uri), USER)


def _chown(root: Path, path: Path) -> None:
    """``path`` to the service's user, as the root's /etc/passwd names it (when that
    user exists and we may)."""
    passwd = root / "etc/passwd"
    if os.geteuid() != 0 or not passwd.exists():
        return
    for line in passwd.read_text(encoding="utf-8").splitlines():
        parts = line.split(":")
        if len(parts) > 3 and parts[0] == USER:
            os.chown(path, int(parts[2]), int(parts[3]))


def _write(root: Path, rel: Path, text: str, report: InstallReport) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text(path, text)
    report.written.append(rel)


def uninstall(root: Path, purge: bool = False) -> InstallReport:
    """Remove what :func:`install` wrote under ``root``: the unit, its drop-ins, the
    sysusers line and the examples. ``purge``: also the configuration, the environment
    file, the calibration, the compile cache, the logs and the user."""
    report = InstallReport()
    if _systemd_runs(root):
        _run(["systemctl", "disable", "--now", UNIT], report)
    paths = [
        UNIT_PATH,
        *(DROPIN_DIR / n for n in (PRIVILEGED_PORT_DROPIN, NETWORK_DROPIN, VIDEO_DROPIN)),
        SYSUSERS_PATH,
        UDEV_PATH,
        ETC_DIR / "tofcell.env.example",
        ETC_DIR / "tofcell.toml.example",
    ]
    if purge:
        paths += [ENV_PATH, CONFIG_PATH]
    for rel in paths:
        if (root / rel).exists():
            (root / rel).unlink()
            report.removed.append(rel)
    for rel in (DROPIN_DIR, ETC_DIR) if purge else (DROPIN_DIR,):
        _rmdir_if_empty(root / rel, rel, report)
    if purge:
        for rel in STATE_DIRS:
            if (root / rel).exists():
                shutil.rmtree(root / rel)
                report.removed.append(rel)
        userdel = shutil.which("userdel")
        if userdel and os.geteuid() == 0 and _has_user(root):
            _run([userdel, "--root", str(root.resolve()), USER], report)
    else:
        report.kept += [p for p in (ENV_PATH, CONFIG_PATH, *STATE_DIRS) if (root / p).exists()]
    if _systemd_runs(root):
        _run(["systemctl", "daemon-reload"], report)
        if shutil.which("udevadm") is not None:
            _run(["udevadm", "control", "--reload-rules"], report)
    return report


def _has_user(root: Path) -> bool:
    passwd = root / "etc/passwd"
    return passwd.exists() and any(
        line.split(":")[0] == USER for line in passwd.read_text(encoding="utf-8").splitlines()
    )


def _rmdir_if_empty(path: Path, rel: Path, report: InstallReport) -> None:
    if path.is_dir() and not any(path.iterdir()):
        path.rmdir()
        report.removed.append(rel)


def limit_threads(n: int = 1) -> None:
    """``n`` threads for numba's parallel layer, then for BLAS/OpenMP (threadpoolctl, for
    every library loaded by then, numba's threading layer among them): set at the start
    of ``tofcell run``. A library that refuses is logged, never fatal."""
    try:
        import numba

        numba.set_num_threads(min(n, int(getattr(numba.config, "NUMBA_NUM_THREADS", n))))
        log.debug("threads: numba %d", numba.get_num_threads())
    except Exception as e:  # noqa: BLE001
        log.warning("threads: cannot set numba's thread count to %d: %s", n, e)
    try:
        from threadpoolctl import threadpool_info, threadpool_limits

        threadpool_limits(limits=n)
        pools = ", ".join(f"{p['internal_api']} {p['num_threads']}" for p in threadpool_info())
        log.debug("threads: BLAS/OpenMP pools: %s", pools or "none loaded")
    except Exception as e:  # noqa: BLE001 - thread counts are a tuning, not a requirement
        log.warning("threads: cannot limit the BLAS threads to %d: %s", n, e)
