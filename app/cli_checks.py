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
from pathlib import Path

from tofcell.hw.errors import ConfigError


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
    """A file that the command will create or replace: its folder exists and is
    writable, and the path is not a folder nor a file that cannot be written."""
    check_not_empty(option, value)
    path = Path(value)
    if path.is_dir():
        raise ConfigError(f"{option} {value}: is a folder, not a file")
    folder = path.parent
    if not folder.exists():
        raise ConfigError(f"{option} {value}: folder {folder} does not exist")
    if not folder.is_dir():
        raise ConfigError(f"{option} {value}: {folder} is not a folder")
    if path.exists():
        try:
            with path.open("ab"):  # append mode: the content stays as it is
                pass
        except OSError as e:
            raise ConfigError(f"{option} {value}: not writable ({e.strerror})") from None
    _check_folder_writable(option, value, folder)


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


def check_not_input(option: str, value: str, inputs: dict[str, str]) -> None:
    """Refuse an output that is one of the command's inputs (``inputs``: option -> path),
    which writing the output would destroy."""
    for other, path in inputs.items():
        try:
            same = os.path.samefile(value, path)
        except OSError:  # one of them does not exist (yet): not the same file
            same = False
        if same:
            raise ConfigError(f"{option} {value}: is the same file as {other} {path}")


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
