"""A slow sink does not slow the loop: the runner's frames per second without a sink
and with a sink that sleeps 1 s per result behind its own queue (drop policy).

    python benchmarks/sinks.py [--scenario boxes] [--frames 1200] [--scale 2]
                               [--queue 2] [--repeat 3]

Renders the frames of a scenario once (after 20 frames of empty belt to calibrate
on; ``--scale 2`` halves the resolution to keep them in memory), then runs them
through the same runner the cell uses, alternately with no sink, with the sleeping
sink behind its :class:`ThreadedSink` and (the baseline of what the wrapper prevents)
with the sleeping sink called directly by the loop, ``--repeat`` times each. The
rate is the loop's: from the first frame pulled to the last frame processed (the
sink's queue drains afterwards, at close). Prints the median rates, the results and
what the sleeping sink received and dropped.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Iterator

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from tofcell.app.records import Result, Stats
from tofcell.app.runner import Runner
from tofcell.app.sinks.base import Overflow, Sink, ThreadedSink
from tofcell.calib.calibration import calibrate
from tofcell.hw.frame import Frame
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import load_scenario, scaled


class SleepingSink(Sink):
    """Takes ``sleep_s`` per result (a stalled network peer, a slow disk)."""

    name = "sleeping"

    def __init__(self, sleep_s: float) -> None:
        self.sleep_s = sleep_s
        self.received = 0

    def result(self, result: Result) -> None:
        time.sleep(self.sleep_s)
        self.received += 1


def timed_run(runner: Runner, frames: list[Frame]) -> tuple[Stats, float]:
    """The stats and the loop's frames per second."""
    t: list[float] = []

    def source() -> Iterator[Frame]:
        t.append(time.perf_counter())
        yield from frames
        t.append(time.perf_counter())  # the loop asks for more: the last frame is done

    stats = runner.run(source())
    return stats, len(frames) / (t[1] - t[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="boxes")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--frames", type=int, default=1200)
    ap.add_argument("--scale", type=int, default=2, help="resolution divided by this")
    ap.add_argument("--queue", type=int, default=2, help="the sleeping sink's queue (events)")
    ap.add_argument("--sleep", type=float, default=1.0, help="seconds per result")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    s = load_scenario(args.scenario)
    if args.scale > 1:
        s = scaled(s, args.scale)
    cell = SimCell(s, args.seed)
    cal = calibrate([cell.frame(i) for i in range(20)])
    frames = [cell.frame(i) for i in range(20, 20 + args.frames)]
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}; scenario {args.scenario} seed {args.seed}, "
        f"{s.camera.width}x{s.camera.height}, {len(frames)} frames, "
        f"sleeping sink {args.sleep:g} s per result, queue {args.queue}, drop policy"
    )
    plain, slow, direct = [], [], []
    last: tuple[Stats, SleepingSink] | None = None
    for _ in range(args.repeat):
        stats, fps = timed_run(Runner(cal), frames)
        plain.append(fps)
        n_results = stats.results
        inner = SleepingSink(args.sleep)
        sink = ThreadedSink(inner, args.queue, Overflow.DROP)
        stats, fps = timed_run(Runner(cal, sinks=[sink]), frames)
        slow.append(fps)
        assert stats.results == n_results
        last = (stats, inner)
        _, fps = timed_run(Runner(cal, sinks=[SleepingSink(args.sleep)]), frames)
        direct.append(fps)
    assert last is not None
    stats, inner = last
    print(
        f"| sinks | frames/s (median of {args.repeat}) | results | sink received | sink dropped |"
    )
    print("|---|---|---|---|---|")
    print(f"| none | {statistics.median(plain):.1f} | {stats.results} | - | - |")
    print(
        f"| sleeping {args.sleep:g} s per result (threaded, queue {args.queue}, drop) | "
        f"{statistics.median(slow):.1f} | {stats.results} | {inner.received} | "
        f"{stats.sink_drops['sleeping']} |"
    )
    print(
        f"| sleeping {args.sleep:g} s per result, called by the loop (no thread) | "
        f"{statistics.median(direct):.1f} | {stats.results} | {stats.results} | 0 |"
    )
    print(f"all rates: none {plain}, sleeping {slow}, direct {direct}")


if __name__ == "__main__":
    main()
