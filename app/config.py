"""The one configuration tree of the cell: typed, validated, loaded from one TOML file.

Every tunable of every stage is a field of a frozen dataclass that the stage owns
(:class:`~tofcell.app.vision.config.PipelineConfig`,
:class:`~tofcell.app.tracking.TrackerConfig`, :class:`~tofcell.app.runner.RunnerConfig`,
:class:`~tofcell.calib.calibration.CalibrationParams`, ...), with its default defined
there, once, its unit in its name (``_m``, ``_mm``, ``_s``, ``_deg``, ``_px``) and a
``#:`` comment above it. :class:`CellConfig` composes them into one tree whose TOML
tables are the sections; :func:`load_config` reads a file into it and refuses an
unknown key, a value of the wrong type or a missing file with one line naming the
file and the dotted key. :func:`reference_toml` and :func:`reference_markdown` write
the tree with its defaults and comments, read from the code, so the documentation
(``docs/configuration.md``, checked by a test) cannot go stale.

The loader is :func:`tofcell.hw.settings.from_mapping`, the one for every dataclass
section (and for the simulator's scenario files): there is no per-section parsing.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
import tomllib
import types
import typing
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Annotated, Any

from tofcell.app.runner import RunnerConfig
from tofcell.app.sinks.liveview import LiveSection
from tofcell.app.sinks.mcaplog import LogSection
from tofcell.app.sinks.modbus.config import ModbusSection
from tofcell.app.sinks.statuspage import StatusPageSection
from tofcell.app.teach import TeachConfig
from tofcell.app.tracking import TrackerConfig
from tofcell.app.vision.config import PipelineConfig
from tofcell.calib.calibration import CalibrationParams
from tofcell.hw.errors import ConfigError
from tofcell.hw.files import read_text
from tofcell.hw.settings import Checked, Ge, Gt, field_ranges, from_mapping, type_hints
from tofcell.models.store import DEFAULT_MODEL


@dataclass(frozen=True)
class CameraSection(Checked):
    """Where frames come from."""

    #: camera URI: sim://SCENARIO?seed=N (simulated cell), replay://PATH.mcap (a recording),
    #: uvc://VID:PID?profile=P (a USB camera, pyusb), v4l2:///dev/videoN?profile=P (one
    #: the kernel serves), uvc://emulated?scenario=S (docs/camera.md)
    uri: str = "sim://default?realtime=1"
    #: frames the capture thread holds for the processing loop; when full, the oldest
    #: goes (newest frame wins; counted as overrun) for a camera that streams at its own
    #: rate, while a recording or the simulator not in real time waits for room instead
    queue_frames: Annotated[int, Ge(1)] = 2
    #: a live camera (one that streams at its own rate) that does not open at start is
    #: retried, first after this many seconds, each time after twice as long as before
    #: up to retry_max_s (a recording read as fast as possible is not: the error ends
    #: the run)
    retry_s: Annotated[float, Gt(0.0)] = 0.5
    #: the longest wait between two tries to open the camera
    retry_max_s: Annotated[float, Gt(0.0)] = 10.0


@dataclass(frozen=True)
class CalibrationSection(Checked):
    """The belt calibration: a file, or calibrated from the first frames at start."""

    #: calibration JSON written by `tofcell calibrate`; empty: calibrate at start from the
    #: first `frames` frames of an empty belt
    file: str = ""
    #: frames of empty belt to calibrate from at start (when `file` is empty), and the
    #: default range of `tofcell calibrate --frames`
    frames: Annotated[int, Ge(1)] = 20
    #: seconds to wait for each of those frames (a camera may take a while to start)
    grab_timeout_s: Annotated[float, Gt(0.0)] = 5.0
    #: the calibration at start saw objects on the belt: wait this long, then calibrate
    #: again from new frames (until the belt is empty or the run is stopped)
    retry_s: Annotated[float, Ge(0.0)] = 1.0
    #: how the belt is fitted (`tofcell calibrate` and the calibration at start)
    fit: CalibrationParams = field(default_factory=CalibrationParams)


@dataclass(frozen=True)
class ClassifySection(Checked):
    """The tool classifier: decided once per finalised track."""

    #: model directory; "default" the model shipped in the package, "none" no classes
    model: str = DEFAULT_MODEL
    #: frames whose shape features are averaged for a track's class: 0 every frame in
    #: which the track was whole (its whole transit), else its last N (the paper: 3,
    #: 5, 8)
    average_frames: Annotated[int, Ge(0)] = 0


@dataclass(frozen=True)
class CellConfig:
    """The whole cell. Each TOML table is one section; every key has a default."""

    camera: CameraSection = field(default_factory=CameraSection)
    calibration: CalibrationSection = field(default_factory=CalibrationSection)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    classify: ClassifySection = field(default_factory=ClassifySection)
    runner: RunnerConfig = field(default_factory=RunnerConfig)
    modbus: ModbusSection = field(default_factory=ModbusSection)
    log: LogSection = field(default_factory=LogSection)
    live: LiveSection = field(default_factory=LiveSection)
    status_page: StatusPageSection = field(default_factory=StatusPageSection)
    teach: TeachConfig = field(default_factory=TeachConfig)

    def __post_init__(self) -> None:
        # a log of raw frames with objects only replays exactly when each track is
        # lost within the frames kept after the last sight of it
        if self.log.raw_frames == "with_objects" and (
            self.log.raw_margin_frames <= self.tracker.max_missed
        ):
            raise ConfigError(
                f"log.raw_margin_frames {self.log.raw_margin_frames}: with log.raw_frames = "
                f'"with_objects" it must exceed tracker.max_missed ({self.tracker.max_missed})'
                ", or a replay of the log loses tracks the run kept"
            )


# -- loading ---------------------------------------------------------------------------


def load_config(path: str | Path) -> CellConfig:
    """Read a TOML file into the tree; keys left out keep their defaults."""
    p = Path(path)
    text = read_text(p, "the configuration")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML ({e})") from None
    return from_mapping(CellConfig, data, str(p))


# -- reference (docs) ------------------------------------------------------------------


@dataclass(frozen=True)
class FieldDoc:
    """One key of the tree: dotted name, TOML default, type, unit and comment."""

    key: str
    default: str
    type: str
    unit: str
    doc: str


_UNITS = {
    "_mm": "mm",
    "_m2": "m²",
    "_m3": "m³",
    "_m_s": "m/s",
    "_m": "m",
    "_ns": "ns",
    "_s": "s",
    "_deg": "degree",
    "_px": "pixel",
}


def unit_of(name: str) -> str:
    """The unit a field's name ends in (``""`` when dimensionless or none)."""
    for suffix, unit in _UNITS.items():
        if name.endswith(suffix):
            return unit
    return ""


@cache
def field_comments(cls: type) -> dict[str, str]:
    """The ``#:`` comment lines directly above each field of a dataclass, joined."""
    src = textwrap.dedent(inspect.getsource(cls))
    lines = src.splitlines()
    out: dict[str, str] = {}
    tree = ast.parse(src)
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    for node in body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            doc: list[str] = []
            i = node.lineno - 2
            while i >= 0 and lines[i].strip().startswith("#:"):
                doc.insert(0, lines[i].strip()[2:].strip())
                i -= 1
            out[node.target.id] = " ".join(doc)
    return out


def _class_doc(cls: type) -> str:
    """The first line of a class's own docstring ("" for a dataclass without one)."""
    doc = (cls.__doc__ or "").strip()
    if not doc or doc.startswith(cls.__name__ + "("):
        return ""
    return doc.splitlines()[0]


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return str(value)


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _type_name(args[0]) + " (optional)" if len(args) == 1 else str(tp)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin is tuple:
        return "array"
    return getattr(tp, "__name__", str(tp))


def walk(cls: type = CellConfig, prefix: str = "") -> Iterator[tuple[str, type] | FieldDoc]:
    """The tree in file order: ``(table name, dataclass)`` for each table, then its keys."""
    default = cls()
    hints = type_hints(cls)
    comments = field_comments(cls)
    ranges = field_ranges(typing.cast(type, cls)) if issubclass(cls, Checked) else {}
    tables = []
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            tables.append(f.name)
            continue
        value = getattr(default, f.name)
        yield FieldDoc(
            prefix + f.name,
            "(not set)" if value is None else _toml(value),
            _type_name(tp) + (f" {ranges[f.name]}" if f.name in ranges else ""),
            unit_of(f.name),
            comments.get(f.name, ""),
        )
    for name in tables:
        sub = hints[name]
        yield (prefix + name, sub)
        yield from walk(sub, prefix + name + ".")


def reference_toml() -> str:
    """Every key of the tree with its default and comment, as a TOML file."""
    out = [
        "# tofcell configuration: every key with its default (generated from the code by",
        "# `tofcell config --defaults`). Keep only the keys you change.",
    ]
    for item in walk():
        if isinstance(item, tuple):
            out += ["", f"[{item[0]}]"]
            if _class_doc(item[1]):
                out.append(f"# {_class_doc(item[1])}")
            continue
        name = item.key.rsplit(".", 1)[-1]
        for line in textwrap.wrap(item.doc + (f" ({item.unit})" if item.unit else ""), 86):
            out.append(f"# {line}")
        out.append(f"{name} = {item.default}" if item.default != "(not set)" else f"# {name} =")
    return "\n".join(out) + "\n"


def reference_markdown() -> str:
    """The tree as a Markdown reference (``docs/configuration.md``)."""
    out = [
        "# Configuration",
        "",
        "Generated from the code by `tofcell config --defaults --format md`; a test fails",
        "when this file differs from what the code generates. `tofcell run --config FILE`",
        "reads one TOML file; every key is optional (the defaults below), an unknown key or a",
        "value of the wrong type is refused with the file and the dotted key named.",
        "Command-line options of `tofcell run` override the file. `tofcell config --defaults`",
        "prints the whole tree as TOML, `tofcell config --check FILE` validates a file.",
    ]
    for item in walk():
        if isinstance(item, tuple):
            out += ["", f"## `[{item[0]}]`", ""]
            if _class_doc(item[1]):
                out += [_class_doc(item[1]), ""]
            out += ["| key | default | type | unit | meaning |", "|---|---|---|---|---|"]
            continue
        name = item.key.rsplit(".", 1)[-1]
        doc = item.doc.replace("|", "\\|")
        out.append(f"| `{name}` | `{item.default}` | {item.type} | {item.unit} | {doc} |")
    return "\n".join(out) + "\n"
