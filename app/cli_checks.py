"""Checks of command-line arguments, run before a command does any work.

A command that writes its result only at the end (a calibration, a model, a
results file) must not find out after minutes of work that it cannot write it.
Each check raises :class:`ConfigError` with one line naming the option and the
value, which the CLI reports as ``tofcell: error: ...`` and exit status 2.

Writability is tested by creating (and at once removing) a temporary file in the
folder, not with :func:`os.access`, which says yes to root on folders no one can
write (read-only mounts, ``/sys``) and knows nothing of ACLs.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

from tofcell.hw import files
from tofcell.hw.errors import ConfigError
from tofcell.hw.files import check_output


def _check_folder_writable(option: str, value: str, folder: Path) -> None:
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        raise ConfigError(
            f"{option} {value}: folder {folder} is not writable ({e.strerror})"
        ) from None


def check_not_empty(option: str, value: str) -> None:
    """Refuse an empty string (an unset shell or systemd variable, ``--model ''``)."""
    if not value.strip():
        raise ConfigError(f"{option} {value!r}: empty")


def check_output_file(option: str, value: str) -> None:
    """A file that the command will create or replace (see :mod:`tofcell.hw.files`):
    its folder exists and is writable, and the path is not a folder nor a file that
    cannot be written; a special file (a device, a FIFO) is written in place."""
    check_output(option, value)


def check_output_dir(option: str, value: str) -> None:
    """A folder the command will create (with missing parents) or write into: not
    an existing file, and its nearest existing ancestor is a writable folder."""
    check_not_empty(option, value)
    path = Path(value)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{option} {value}: is a file, not a folder")
    existing = path
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(f"{option} {value}: {existing} is a file, not a folder")
    _check_folder_writable(option, value, existing)


def check_not_input(option: str, value: str, inputs: Mapping[str, files.InputPaths]) -> None:
    """Refuse an output that is one of the command's inputs (``inputs``: option -> path,
    None or empty skipped), compared by resolved path and by (device, inode)."""
    files.check_not_input(option, value, inputs)


def check_text_file(option: str, value: str) -> None:
    """An input read as UTF-8 text (a calibration JSON) is UTF-8: a binary file given
    by mistake is one line, not a traceback deep in the loader (which names a file it
    cannot read itself)."""
    if not os.path.exists(value):
        return  # the loader names a file it cannot read
    try:
        data = files.read_input(value, "the file")
    except ConfigError as e:
        raise ConfigError(f"{option} {e}") from None
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(
            f"{option} {value}: not UTF-8 text (byte {e.start}: {data[e.start]:#04x}): "
            "not a calibration file"
        ) from None


def uri_input_path(uri: str) -> str | None:
    """The file a camera URI reads: the recording of ``replay://PATH``, the scenario
    TOML of ``sim://PATH.toml``; None for anything else (a shipped scenario, a device)."""
    from tofcell.hw.camera import parse_uri

    try:
        scheme, target, _ = parse_uri(uri)
    except ConfigError:
        return None  # not a URI: opening the camera names the problem
    if scheme == "replay" or (scheme == "sim" and os.path.exists(target)):
        return target
    return None


def check_int_range(option: str, value: int, lo: int, hi: int | None = None) -> None:
    """``lo <= value`` (and ``<= hi`` if given)."""
    if value < lo or (hi is not None and value > hi):
        need = f"{lo} to {hi}" if hi is not None else f">= {lo}"
        raise ConfigError(f"{option} {value}: need {need}")


def check_min_float(option: str, value: float, lo: float, inclusive: bool = True) -> None:
    """``value >= lo`` (or ``> lo``), and finite (NaN and infinity are refused)."""
    ok = value >= lo if inclusive else value > lo
    if not (ok and math.isfinite(value)):
        raise ConfigError(
            f"{option} {value:g}: need a finite number {'>=' if inclusive else '>'} {lo:g}"
        )


def check_image_name(option: str, value: str) -> None:
    """A file name whose extension OpenCV can write (``.png``)."""
    import cv2

    if not cv2.haveImageWriter(value):
        raise ConfigError(f"{option} {value}: not an image file name OpenCV can write (use .png)")


def env_default(name: str, fallback: str | None) -> str | None:
    """The environment variable ``name`` as an option's default; unset or empty
    (a systemd environment file that sets ``NAME=``) gives ``fallback``."""
    value = os.environ.get(name, "")
    return value if value.strip() else fallback
