"""The exposure of the systemd unit: ``systemd-analyze security --offline=yes`` on the
packaged unit, and on the unit as ``tofcell install-service`` installs it (with its
drop-ins) for the sites of docs/service.md, each in a throw-away root; then the
points left, by setting, for the packaged unit (docs/service.md, "Hardening").

Run: .venv/bin/python benchmarks/service_exposure.py
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from tofcell.app.service import install

ROOT = Path(__file__).resolve().parent.parent
SITES = {
    "default (loopback, port 5020)": "",
    "PLC network, modbus.allow = the PLC": '[modbus]\nbind = "192.168.10.5"\n'
    'allow = ["192.168.10.20"]\n',
    "PLC network, port 502, modbus.allow": '[modbus]\nbind = "192.168.10.5"\nport = 502\n'
    'allow = ["192.168.10.20"]\n',
    "PLC network, no allow list (any address)": '[modbus]\nbind = "0.0.0.0"\n',
}


def security(argv: list[str]) -> str:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        raise SystemExit("no systemd-analyze on this machine")
    cmd = [analyze, "security", "--offline=yes", "--no-pager", *argv]
    return subprocess.run(cmd, capture_output=True, text=True, check=False).stdout


def overall(text: str) -> float:
    m = re.search(r"Overall exposure level for tofcell\.service: ([\d.]+)", text)
    if m is None:
        raise SystemExit(f"no exposure in systemd-analyze's output:\n{text}")
    return float(m.group(1))


def main() -> None:
    version = subprocess.run(
        ["systemd-analyze", "--version"], capture_output=True, text=True, check=False
    ).stdout.splitlines()[0]
    print(f"{version}\n")
    packaged = security([str(ROOT / "systemd" / "tofcell.service")])
    print("| unit | exposure |\n|---|---|")
    print(f"| systemd/tofcell.service as packaged | {overall(packaged):.1f} |")
    for name, text in SITES.items():
        with tempfile.TemporaryDirectory() as d:
            root = Path(d)
            config = None
            if text:
                config = root / "site.toml"
                config.write_text(text, encoding="utf-8")
            install(root, Path("/opt/tofcell/venv"), config)
            figure = overall(security([f"--root={root}", "tofcell.service"]))
        print(f"| installed: {name} | {figure:.1f} |")
    print("\npoints left in the packaged unit:\n")
    print("| setting | what systemd-analyze says | exposure |\n|---|---|---|")
    for line in packaged.splitlines():
        if line.startswith("✗"):
            parts = re.split(r"\s{2,}", line[1:].strip())
            if len(parts) >= 3:
                setting = parts[0].replace("|", "\\|")
                print(f"| `{setting}` | {parts[1]} | {parts[-1]} |")


if __name__ == "__main__":
    sys.exit(main())
