"""Sinks on their own: the JSON-lines file's two ways of writing, the threaded
wrapper's end of run with a stuck peer. Real files, real threads; no timing asserted
(a generous join timeout only guards against a deadlock)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from tofcell.app.records import Result, RunContext, Stats
from tofcell.app.sinks.base import Overflow, Sink, SinkError, ThreadedSink
from tofcell.app.sinks.jsonl import JsonLinesSink, jsonl_sink
from tofcell.app.tracking import TrackResult

GUARD_S = 60.0
CONTEXT = RunContext("test")


def result(track_id: int, kind: object = "box") -> Result:
    t = TrackResult(
        track_id=track_id,
        t_first_ns=0,
        t_last_ns=1,
        n_frames=5,
        n_whole=5,
        kind=kind,  # type: ignore[arg-type]
        length_m=0.3,
        width_m=0.2,
        height_m=0.1,
        volume_m3=0.006,
        yaw_deg=0.0,
        x_m=0.0,
        y_m=0.0,
        speed_m_s=0.25,
        heading_deg=0.0,
        quality=1.0,
        truncated=False,
    )
    return Result(t)


def test_atomic_file_is_not_replaced_when_a_result_fails_to_encode(tmp_path: Path) -> None:
    """Not only an OSError: any result that could not be written leaves the old file."""
    path = tmp_path / "out.jsonl"
    path.write_text("old\n")
    sink = jsonl_sink(path, 8, Overflow.BLOCK, atomic=True)
    sink.open(CONTEXT)
    sink.result(result(1))
    sink.result(result(2, kind=object()))  # json.dumps: TypeError
    sink.result(result(3))
    sink.end(Stats())
    with pytest.raises(SinkError, match="1 results could not be written: not kept"):
        sink.close()
    assert sink.errors == 1
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.jsonl"]  # no temp file left


def test_atomic_file_replaces_the_old_one_when_complete(tmp_path: Path) -> None:
    path = tmp_path / "out.jsonl"
    path.write_text("old\n")
    sink = JsonLinesSink(path, atomic=True)
    sink.open(CONTEXT)
    for i in (1, 2):
        sink.result(result(i))
    assert path.read_text() == "old\n"  # nothing visible before the end
    sink.end(Stats())
    sink.close()
    lines = path.read_text().splitlines()
    assert [json.loads(x)["track_id"] for x in lines] == [1, 2]
    assert lines[0] == json.dumps(result(1).to_dict())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.jsonl"]


def test_live_file_has_every_line_as_it_is_reported(tmp_path: Path) -> None:
    """A live run's results are in the file as they happen (``tail -f`` sees them; a
    run killed by SIGKILL leaves every line it reported there, none hidden in a
    temporary file), appended after what the file held: nothing of an earlier run is
    lost, and an earlier run's cut last line is ended before this run's lines."""
    path = tmp_path / "live.jsonl"
    path.write_text('yesterday\n{"cut')
    sink = JsonLinesSink(path, atomic=False)
    sink.open(CONTEXT)
    sink.result(result(1))
    sink.result(result(2))
    lines = path.read_text().splitlines()  # before close: on disk already
    assert lines[:2] == ["yesterday", '{"cut']
    assert [json.loads(x)["track_id"] for x in lines[2:]] == [1, 2]
    sink.close()  # no end(): the run failed, the lines reported so far stay
    assert len(path.read_text().splitlines()) == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["live.jsonl"]


def test_live_file_that_reported_nothing_leaves_the_old_one(tmp_path: Path) -> None:
    path = tmp_path / "live.jsonl"
    path.write_text("yesterday\n")
    sink = JsonLinesSink(path, atomic=False)
    sink.open(CONTEXT)
    sink.close()  # the run failed before any result
    assert path.read_text() == "yesterday\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["live.jsonl"]


def test_results_through_dev_stdout_keep_their_order_with_the_process_output(
    tmp_path: Path,
) -> None:
    """``replay --results /dev/stdout > out.jsonl``: the results go through stdout's own
    descriptor, so that what the command writes to stdout after them (its summary)
    follows them; a reopened /dev/stdout has an offset of its own, and the summary
    landed on top of the first result."""
    code = (
        "import sys\n"
        "from tofcell.hw.files import write_text\n"
        "write_text('/dev/stdout', 'result 1\\nresult 2\\n')\n"
        "sys.stdout.write('summary\\n')\n"
    )
    out = tmp_path / "out.jsonl"
    with out.open("wb") as f:
        subprocess.run([sys.executable, "-c", code], stdout=f, check=True)
    assert out.read_text() == "result 1\nresult 2\nsummary\n"


class StuckSink(Sink):
    """Hangs in its first result until released (a peer that stopped reading)."""

    name = "stuck"

    def __init__(self) -> None:
        self.entered = threading.Event()
        self.release = threading.Event()
        self.received = 0
        self.closed = False

    def result(self, result: Result) -> None:
        self.received += 1
        self.entered.set()
        self.release.wait(GUARD_S)

    def close(self) -> None:
        self.closed = True


def _close_in_thread(sink: ThreadedSink) -> threading.Thread:
    t = threading.Thread(target=sink.close, daemon=True)
    t.start()
    t.join(GUARD_S)
    return t


def test_a_stuck_drop_sink_does_not_hold_up_the_end_of_the_run(
    caplog: pytest.LogCaptureFixture,
) -> None:
    inner = StuckSink()
    sink = ThreadedSink(inner, 4, Overflow.DROP, close_timeout_s=0.2)
    sink.open(CONTEXT)
    for i in range(10):
        sink.result(result(i))
        if i == 0:
            assert inner.entered.wait(GUARD_S)
    sink.end(Stats())
    closer = _close_in_thread(sink)
    assert not closer.is_alive()  # close() came back although the sink is still stuck
    assert inner.received == 1 and not inner.closed
    assert sink.dropped == 10 - 1 - 4  # the queue was full
    assert "abandoned" in caplog.text
    inner.release.set()


def test_a_slow_drop_sink_writes_out_its_queue_then_closes() -> None:
    """Released in time, the queued events still go out (nothing dropped at close)."""
    inner = StuckSink()
    sink = ThreadedSink(inner, 4, Overflow.DROP, close_timeout_s=GUARD_S)
    sink.open(CONTEXT)
    for i in range(3):
        sink.result(result(i))
    assert inner.entered.wait(GUARD_S)
    sink.end(Stats())
    inner.release.set()
    assert not _close_in_thread(sink).is_alive()
    assert inner.received == 3 and inner.closed and sink.dropped == 0


def test_result_record_keeps_the_file_contract() -> None:
    d = dataclasses.replace(result(7), class_id=3, class_name="helmet", confidence=0.98765)
    assert list(d.to_dict())[-3:] == ["class_id", "class_name", "confidence"]
    assert d.to_dict()["confidence"] == 0.988
