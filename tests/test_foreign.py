"""The foreign recordings (``../shared/foreign``, check data from an independent ToF
scene generator): every box gives exactly one result."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[1]


def _benchmark() -> ModuleType:
    """The scorer of ``benchmarks/foreign.py`` (the test scores as the benchmark does)."""
    spec = importlib.util.spec_from_file_location(
        "foreign_benchmark", REPO / "benchmarks" / "foreign.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _folder() -> Path:
    for d in (
        Path(__file__).resolve().parents[2] / "shared" / "foreign",
        Path("/work/shared/foreign"),
    ):
        if (d / "truth.json").is_file() and (d / "boxes.mcap").is_file():
            return d
    pytest.skip("no foreign recordings: ../shared/foreign (or /work/shared/foreign) is absent")


def test_foreign_boxes_give_exactly_one_result_each() -> None:
    folder = _folder()
    bench = _benchmark()
    truth = json.loads((folder / "truth.json").read_text())
    cal = bench.calibrate_foreign(folder)
    results, stats = bench.replay_results(cal, folder / "boxes.mcap")
    objects = truth["recordings"]["boxes.mcap"]
    matched, missed, extra = bench.match(results, objects, cal, truth, 0.06)
    assert (len(matched), missed, extra) == (len(objects), [], [])
    assert all(r["kind"] == "box" and not r["truncated"] for r, _ in matched)
    # some boxes are still seen in pieces in some frames, and each stays one track
    # (since the mask's majority counts only cells with points, no piece starts a
    # track of its own here: tracks_joined went from 14 to 0)
    assert stats.split_frames > 0 and stats.tracks_dropped == stats.tracks_joined
