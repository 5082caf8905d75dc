"""What the MCAP log costs at 640x480, 30 fps, which writer and compression to use,
and how fast a log replays.

    .venv/bin/python benchmarks/logging_cost.py [--frames 300] [--repeat 3] [--sections 1,2,3,4,5]

Renders ``--frames`` frames of the default cell with boxes and tools (640x480, its
30 fps) once, after 20 frames of empty belt to calibrate on, and runs them once
through the runner to keep what the loop hands the log (frames, detections, tracks).
Then, each measurement ``--repeat`` times with its variants taking turns in each
pass (the machine is shared: ratios measured side by side mean more than absolute
times):

1. the writer alone (``McapLogWriter``, no thread, no pipeline), per compression
   (none, lz4, zstd): CPU ms per frame of this process (``time.process_time``),
   the share of one core that is at 30 fps (ms x 30 / 1000), and the file size
   scaled to MB per hour at 30 fps; for the simulator's frames and for camera-like
   ones (amplitude in whole counts). How much of that is building the messages
   (16UC1 conversion, protobuf serialisation) rather than the MCAP writer;
2. the frame loop as a live run sees it: the runner (``live=True``) fed at 30 fps
   by a paced source that skips the frames a late loop missed (newest wins, counted),
   with the log off and on (``LogSink``, its thread, per compression): per-frame
   processing time (the loop taking the frame to handing it to the sinks) p50 and
   p99 pooled over the passes, the p99 added by the log (on minus off, and as a
   ratio), the latency from the frame's due time, frames missed, the writer thread's
   CPU per frame (``time.thread_time`` in the writer's thread), the process' CPU
   per frame, events the log dropped, how long the status line holds the loop; and
   the same loop flat out (no pacing, as a replay runs) in frames per second;
3. the writer comparison: the same serialised messages (RawImage depth and
   amplitude, SceneUpdate, the detections' JSON; same compression, same 4 MB
   chunks) through the ``mcap`` package's writer (ours) and through foxglove-sdk's
   (``foxglove.open_mcap``, its own ``Context``; zstd with its default threads and
   with ``compression_threads=0``, at its default level and at level 1): throughput
   (MB of messages per wall second), CPU ms per frame (all threads), file size;
4. replay speed: logs written by the loop (16UC1, zstd and lz4) at
   640x480 and 320x240, replayed with ``tofcell.app.offline.replay`` (what
   ``tofcell replay LOG.mcap --results OUT`` runs, without a model): wall time
   against the recording's span (x real time), beside the loop alone over the same
   frames in memory (what reading and decoding the file adds);
5. (printed first) a failed write: each writer in a child process whose files may not grow past
   200 kB (``RLIMIT_FSIZE``): does the caller learn of it, and when.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

# as the CLI: one BLAS thread (set before numpy loads); numba runs on one thread too
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tofcell.app.offline import recorded_calibration, replay
from tofcell.app.records import FrameReport, Result, RunContext, Status
from tofcell.app.runner import Runner
from tofcell.app.sinks.base import Sink
from tofcell.app.sinks.mcaplog import (
    LogSection,
    LogSink,
    McapLogWriter,
    _RecordHandler,
    scene_update,
)
from tofcell.calib.calibration import BeltCalibration, calibrate
from tofcell.hw.frame import Frame
from tofcell.hw.recording import depth_to_u16_mm, raw_image
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import load_scenario, scaled

FPS = 30.0
Compression = Literal["none", "lz4", "zstd"]
COMPRESSIONS: tuple[Compression, ...] = ("none", "lz4", "zstd")
#: the chunk size of the comparison: the log's default (log.chunk_kb)
CHUNK_BYTES = LogSection().chunk_kb * 1024
#: the depth as a camera delivers it, whole mm (log.depth_encoding "auto" would log
#: the simulator's sub-mm depth as 32FC1: the figures are for a camera's frames)
DEPTH: Literal["16UC1"] = "16UC1"


# -- frames ----------------------------------------------------------------------------
def render(n: int, factor: int = 1) -> tuple[list[Frame], list[Frame]]:
    """20 empty-belt frames and ``n`` frames of the default cell (seed 2) from the
    time its objects come."""
    s = scaled(load_scenario("default"), factor) if factor > 1 else load_scenario("default")
    cell = SimCell(s, seed=2)
    empty = [cell.frame(i) for i in range(20)]
    first = int(s.stream.empty_s * s.fps) + 1
    frames = [cell.frame(i) for i in range(first, first + n)]
    return empty, frames


class Keep(Sink):
    """Keeps what the loop hands the sinks (the writer-alone passes replay it)."""

    name = "keep"
    wants_frames = True

    def __init__(self) -> None:
        self.reports: list[FrameReport] = []
        self.results: list[Result] = []

    def frame(self, report: FrameReport) -> None:
        self.reports.append(report)

    def result(self, result: Result) -> None:
        self.results.append(result)


def camera_like(report: FrameReport) -> FrameReport:
    """The report with the frame's amplitude in whole counts (a camera's)."""
    f = report.frame
    assert f.amplitude is not None
    amp = np.rint(f.amplitude).astype(np.float32)
    return dataclasses.replace(report, frame=dataclasses.replace(f, amplitude=amp))


# -- 1. the writer alone ---------------------------------------------------------------
@dataclasses.dataclass
class WriterPass:
    cpu_ms_per_frame: float
    wall_ms_per_frame: float
    bytes_per_frame: float


def writer_pass(
    cal: BeltCalibration, kept: Keep, reports: list[FrameReport], comp: Compression, d: Path
) -> WriterPass:
    w = McapLogWriter(LogSection(dir=str(d), compression=comp, depth_encoding=DEPTH))
    w.open(RunContext("bench", calibration=cal))
    per_frame = max(1, len(kept.results) // max(1, len(reports)))
    c0, t0 = time.process_time(), time.perf_counter()
    results = iter(kept.results)
    for r in reports:
        w.frame(r)
        for _ in range(per_frame):
            res = next(results, None)
            if res is not None:
                w.result(res)
    w.close()
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    size = sum(p.stat().st_size for p in d.glob("*.mcap"))
    for p in d.glob("*.mcap"):
        p.unlink()
    n = len(reports)
    return WriterPass(1000 * cpu / n, 1000 * wall / n, size / n)


def build_ms_per_frame(reports: list[FrameReport]) -> float:
    """CPU ms per frame of building and serialising the frame's messages as the
    writer does (16UC1 depth and amplitude, scene, detections' JSON), without MCAP."""
    c0 = time.process_time()
    for r in reports:
        fr = r.frame
        assert fr.amplitude is not None
        raw_image(
            depth_to_u16_mm(fr.depth_m), "16UC1", fr.device_ns, fr.frame_id
        ).SerializeToString()
        amp = np.clip(np.nan_to_num(fr.amplitude), 0, 65535).astype(np.uint16)
        raw_image(amp, "16UC1", fr.device_ns, fr.frame_id).SerializeToString()
        scene_update(r).SerializeToString()
        json.dumps([m.to_dict() for m in r.found.objects]).encode()
    return 1000 * (time.process_time() - c0) / len(reports)


def section_writer(
    cal: BeltCalibration, kept: Keep, repeat: int, tmp: Path
) -> dict[str, dict[str, list[WriterPass]]]:
    sets = {
        "simulator": kept.reports,
        "camera-like": [camera_like(r) for r in kept.reports],
    }
    out: dict[str, dict[str, list[WriterPass]]] = {k: {c: [] for c in COMPRESSIONS} for k in sets}
    build: dict[str, list[float]] = {k: [] for k in sets}
    for _ in range(repeat):
        for label, reports in sets.items():
            for comp in COMPRESSIONS:
                out[label][comp].append(writer_pass(cal, kept, reports, comp, tmp / "w"))
            build[label].append(build_ms_per_frame(reports))
    print(
        "### 1. The writer alone (McapLogWriter, this thread; depth 16UC1, amplitude 16UC1 "
        "when whole counts, else 32FC1)"
    )
    print()
    print(
        "| frames | compression | writer CPU ms/frame (min-max) | CPU share of one core "
        "at 30 fps | wall ms/frame | MB per hour at 30 fps | size vs none |"
    )
    print("|---|---|---:|---:|---:|---:|---:|")
    for label in sets:
        none_b = statistics.median(p.bytes_per_frame for p in out[label]["none"])
        for comp in COMPRESSIONS:
            ps = out[label][comp]
            cpu = [p.cpu_ms_per_frame for p in ps]
            m = statistics.median(cpu)
            b = statistics.median(p.bytes_per_frame for p in ps)
            wall = statistics.median(p.wall_ms_per_frame for p in ps)
            print(
                f"| {label} | {comp} | {m:.2f} ({min(cpu):.2f}-{max(cpu):.2f}) | "
                f"{m * FPS / 1000:.0%} | {wall:.2f} | {b * FPS * 3600 / 1e6:,.0f} | "
                f"{b / none_b:.2f} |"
            )
    print()
    compressors(kept.reports, repeat)
    for label in sets:
        print(
            f"- {label}: building and serialising the messages alone (16UC1 conversion, "
            f"protobuf, JSON): {statistics.median(build[label]):.2f} ms/frame"
        )
    print()
    return out


def compressors(reports: list[FrameReport], repeat: int) -> None:
    """The compressors alone on the frames' images in chunks of the log's size: lz4
    and zstd as the mcap writer calls them (``lz4.frame.compress``,
    ``zstandard.compress``: level 3), and zstd at level 1 (which the mcap writer
    cannot be told to use; foxglove-sdk's ``compression_level`` can)."""
    import lz4.frame
    import zstandard

    data = bytearray()
    for r in reports:
        fr = r.frame
        assert fr.amplitude is not None
        data += depth_to_u16_mm(fr.depth_m).tobytes()
        data += np.clip(np.nan_to_num(fr.amplitude), 0, 65535).astype(np.uint16).tobytes()
    chunks = [bytes(data[i : i + CHUNK_BYTES]) for i in range(0, len(data), CHUNK_BYTES)]
    z1, z3 = zstandard.ZstdCompressor(level=1), zstandard.ZstdCompressor(level=3)
    fns: dict[str, Callable[[bytes], bytes]] = {
        "lz4 (lz4.frame, the mcap writer's)": lz4.frame.compress,
        "zstd level 3 (zstandard.compress, the mcap writer's)": z3.compress,
        "zstd level 1": z1.compress,
    }
    cpu: dict[str, list[float]] = {k: [] for k in fns}
    out: dict[str, int] = {}
    for _ in range(repeat):
        for name, fn in fns.items():
            c0 = time.process_time()
            out[name] = sum(len(fn(c)) for c in chunks)
            cpu[name].append(time.process_time() - c0)
    mb = len(data) / 1e6
    print(
        f"The compressors alone on the depth and amplitude images (16UC1, {mb:.0f} MB in "
        f"{len(chunks)} chunks of {CHUNK_BYTES // 1024} kB):"
    )
    print()
    print("| compressor | MB/s of one core | CPU ms/frame | compressed / raw |")
    print("|---|---:|---:|---:|")
    for name in fns:
        c = statistics.median(cpu[name])
        print(
            f"| {name} | {mb / c:.0f} | {1000 * c / len(reports):.2f} | "
            f"{out[name] / len(data):.2f} |"
        )
    print()


# -- 2. the frame loop, log off and on -------------------------------------------------
class TimedWriter(McapLogWriter):
    """The writer, adding up the CPU time of its calls in its own thread."""

    def __init__(self, section: LogSection) -> None:
        super().__init__(section)
        self.cpu_s = 0.0

    def _timed(self, fn: Callable[[], None]) -> None:
        c0 = time.thread_time()
        try:
            fn()
        finally:
            self.cpu_s += time.thread_time() - c0

    def frame(self, report: FrameReport) -> None:
        self._timed(lambda: super(TimedWriter, self).frame(report))

    def result(self, result: Result) -> None:
        self._timed(lambda: super(TimedWriter, self).result(result))

    def status(self, status: Status) -> None:
        self._timed(lambda: super(TimedWriter, self).status(status))

    def close(self) -> None:
        self._timed(lambda: super(TimedWriter, self).close())


class TimedLogSink(LogSink):
    """The log sink of a run, its writer a :class:`TimedWriter`."""

    def __init__(self, section: LogSection) -> None:
        super().__init__(section)
        self.timed = TimedWriter(section)
        self.writer = self.inner = self.timed
        self._handler = _RecordHandler(self.timed)


class Paced:
    """The frames as a camera delivers them at 30 fps to a live loop: each at its due
    time, and a loop that is late gets the newest frame due, the ones it missed are
    skipped (counted), as the capture queue's "newest frame wins" does."""

    def __init__(self, frames: list[Frame], paced: bool) -> None:
        self.frames = frames
        self.paced = paced
        #: by frame counter: when the frame was due, and when the loop took it
        self.due: dict[int, float] = {}
        self.taken: dict[int, float] = {}
        self.missed = 0

    def __iter__(self) -> Iterator[Frame]:
        t0 = time.perf_counter() + 0.05
        i = 0
        while i < len(self.frames):
            now = time.perf_counter()
            if self.paced:
                newest = int((now - t0) * FPS)
                if newest > i:
                    self.missed += min(newest, len(self.frames)) - i
                    i = newest
                    if i >= len(self.frames):
                        break
                due = t0 + i / FPS
                if due > now:
                    time.sleep(due - now)
            else:
                due = now
            f = self.frames[i]
            self.due[f.counter] = due
            self.taken[f.counter] = time.perf_counter()
            yield f
            i += 1


class Latency(Sink):
    """When the loop hands each frame to the sinks (the last sink): the time from its
    due time (latency) and from when the loop took it (processing)."""

    name = "latency"
    wants_frames = True

    def __init__(self, source: Paced) -> None:
        self.source = source
        self.ms: list[float] = []
        self.processing_ms: list[float] = []
        #: the status line's time on the loop (its drift check): from handing the frame
        #: to the sinks to the status event that follows it
        self.status_ms: list[float] = []
        self._handed = 0.0

    def frame(self, report: FrameReport) -> None:
        now = self._handed = time.perf_counter()
        c = report.frame.counter
        self.ms.append(1000 * (now - self.source.due[c]))
        self.processing_ms.append(1000 * (now - self.source.taken[c]))

    def status(self, status: Status) -> None:
        self.status_ms.append(1000 * (time.perf_counter() - self._handed))


@dataclasses.dataclass
class LoopPass:
    latency_ms: list[float]
    processing_ms: list[float]
    status_ms: list[float]
    missed: int
    fps: float
    process_cpu_ms: float
    writer_cpu_ms: float
    dropped: int
    log_bytes: int


def loop_pass(
    cal: BeltCalibration, frames: list[Frame], comp: Compression | None, d: Path, paced: bool
) -> LoopPass:
    src = Paced(frames, paced)
    sinks: list[Sink] = []
    log_sink = None
    if comp is not None:
        log_sink = TimedLogSink(LogSection(dir=str(d), compression=comp, depth_encoding=DEPTH))
        sinks.append(log_sink)
    lat = Latency(src)
    sinks.append(lat)
    runner = Runner(cal, sinks=sinks, live=paced)
    c0, t0 = time.process_time(), time.perf_counter()
    runner.run(src)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    n = len(frames)
    size = sum(p.stat().st_size for p in d.glob("*.mcap")) if comp else 0
    for p in d.glob("*.mcap*"):
        p.unlink()
    return LoopPass(
        lat.ms,
        lat.processing_ms,
        lat.status_ms,
        src.missed,
        n / wall,
        1000 * cpu / n,
        1000 * log_sink.timed.cpu_s / n if log_sink else 0.0,
        log_sink.dropped if log_sink else 0,
        size,
    )


def section_loop(cal: BeltCalibration, frames: list[Frame], repeat: int, tmp: Path) -> None:
    variants: list[tuple[str, Compression | None]] = [("off", None)] + [
        (f"on, {c}", c) for c in COMPRESSIONS
    ]
    live: dict[str, list[LoopPass]] = {name: [] for name, _ in variants}
    flat: dict[str, list[LoopPass]] = {name: [] for name, _ in variants}
    # warm-up: numba compiles the kernels of frames with objects on their first call,
    # and those of a live run's drift check at its first status line
    loop_pass(cal, frames, None, tmp / "l", paced=False)
    loop_pass(cal, frames[: int(2 * FPS)], "zstd", tmp / "l", paced=True)
    for _ in range(repeat):
        for name, comp in variants:
            live[name].append(loop_pass(cal, frames, comp, tmp / "l", paced=True))
            flat[name].append(loop_pass(cal, frames, comp, tmp / "l", paced=False))
    print(
        "### 2. The frame loop fed at 30 fps (live=True), the log off and on (LogSink, its thread)"
    )
    print()
    print(
        "| log | processing p50 ms | p99 ms | added p99 ms (on - off) | p99 on / off "
        "| p99 ms per pass | latency from due time p50 / p99 ms | frames missed (of "
        f"{repeat * len(frames)}) | writer thread CPU ms/frame (share of a core) "
        "| process CPU ms/frame (on - off) | log dropped | flat out frames/s (min-max) |"
    )
    print("|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|")

    def pooled(ps: list[LoopPass], attr: str) -> np.ndarray:
        return np.concatenate([getattr(p, attr) for p in ps])

    off_p99 = float(np.percentile(pooled(live["off"], "processing_ms"), 99))
    off_cpu = statistics.median(p.process_cpu_ms for p in live["off"])
    for name, _ in variants:
        ps = live[name]
        proc = pooled(ps, "processing_ms")
        lat = pooled(ps, "latency_ms")
        p50, p99 = (float(np.percentile(proc, q)) for q in (50, 99))
        l50, l99 = (float(np.percentile(lat, q)) for q in (50, 99))
        wcpu = statistics.median(p.writer_cpu_ms for p in ps)
        pcpu = statistics.median(p.process_cpu_ms for p in ps)
        fps = [p.fps for p in flat[name]]
        added = "-" if name == "off" else f"{p99 - off_p99:+.1f}"
        ratio = "-" if name == "off" else f"{p99 / off_p99:.2f}"
        share = "-" if name == "off" else f"{wcpu:.2f} ({wcpu * FPS / 1000:.0%})"
        cpu = f"{pcpu:.1f}" if name == "off" else f"{pcpu:.1f} ({pcpu - off_cpu:+.1f})"
        per_pass = ", ".join(f"{np.percentile(p.processing_ms, 99):.0f}" for p in ps)
        print(
            f"| {name} | {p50:.1f} | {p99:.1f} | {added} | {ratio} | {per_pass} | "
            f"{l50:.1f} / {l99:.1f} | {sum(p.missed for p in ps)} | {share} | {cpu} | "
            f"{sum(p.dropped for p in ps)} | {statistics.median(fps):.1f} "
            f"({min(fps):.1f}-{max(fps):.1f}) |"
        )
    st = pooled(live["off"], "status_ms")
    print()
    print(
        f"- the status line (once a second: occupancy, drift check, counters) held the "
        f"loop for {np.median(st):.0f} ms median, {st.max():.0f} ms max ({st.size} "
        f"status lines, log off): {np.median(st) * FPS / 1000:.1f} frame periods"
    )
    print(
        f"- per variant: {repeat} passes of {len(frames)} frames, times pooled over the "
        f"frames processed; the flat-out runs' log dropped "
        f"{ {n: sum(p.dropped for p in flat[n]) for n, _ in variants} } events"
    )
    print()


# -- 3. the writer comparison ----------------------------------------------------------
@dataclasses.dataclass
class Messages:
    """The serialised messages of the frames, in order: (topic, bytes, log time)."""

    items: list[tuple[str, bytes, int]]
    frames: int

    @property
    def nbytes(self) -> int:
        return sum(len(b) for _, b, _ in self.items)


PROTO_TOPICS = {
    "/tof/depth": "foxglove.RawImage",
    "/tof/amplitude": "foxglove.RawImage",
    "/cell/scene": "foxglove.SceneUpdate",
}


def messages(reports: list[FrameReport]) -> Messages:
    items: list[tuple[str, bytes, int]] = []
    for r in reports:
        fr = r.frame
        assert fr.amplitude is not None
        t = fr.host_ns
        depth = raw_image(depth_to_u16_mm(fr.depth_m), "16UC1", fr.device_ns, fr.frame_id)
        amp16 = np.clip(np.nan_to_num(fr.amplitude), 0, 65535).astype(np.uint16)
        amp = raw_image(amp16, "16UC1", fr.device_ns, fr.frame_id)
        items.append(("/tof/depth", depth.SerializeToString(), t))
        items.append(("/tof/amplitude", amp.SerializeToString(), t))
        items.append(("/cell/scene", scene_update(r).SerializeToString(), t))
        objs = {"counter": fr.counter, "objects": [m.to_dict() for m in r.found.objects]}
        items.append(("/cell/objects", json.dumps(objs, separators=(",", ":")).encode(), t))
    return Messages(items, len(reports))


def _descriptor_set(name: str) -> bytes:
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from google.protobuf import descriptor_pb2

    msg: Any = {"foxglove.RawImage": RawImage, "foxglove.SceneUpdate": SceneUpdate}[name]
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: Any) -> None:
        if fd.name in seen:
            return
        for dep in fd.dependencies:
            add(dep)
        seen.add(fd.name)
        fd.CopyToProto(fds.file.add())

    add(msg.DESCRIPTOR.file)
    return fds.SerializeToString()


def write_mcap_package(msgs: Messages, path: Path, comp: str) -> None:
    """Ours: the mcap package's writer (as ``McapLogWriter`` uses it)."""
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import CompressionType, Writer

    ctype = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}[comp]
    with path.open("wb") as f:
        w = Writer(f, chunk_size=CHUNK_BYTES, compression=ctype)
        w.start(profile="", library="bench")
        ids: dict[str, int] = {}
        for topic, name in PROTO_TOPICS.items():
            sid = w.register_schema(name, SchemaEncoding.Protobuf, _descriptor_set(name))
            ids[topic] = w.register_channel(topic, MessageEncoding.Protobuf, sid)
        sid = w.register_schema("tofcell.FrameObjects", SchemaEncoding.JSONSchema, b"{}")
        ids["/cell/objects"] = w.register_channel("/cell/objects", MessageEncoding.JSON, sid)
        for topic, data, t in msgs.items:
            w.add_message(ids[topic], log_time=t, data=data, publish_time=t)
        w.finish()


def write_foxglove(
    msgs: Messages, path: Path, comp: str, threads: int | None, level: int = 0
) -> None:
    """foxglove-sdk's writer: its own context, channels with the same schemas."""
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    ctx = foxglove.Context()
    opts = MCAPWriteOptions(
        compression={"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4}[comp],
        chunk_size=CHUNK_BYTES,
        compression_threads=threads,
        compression_level=level,
    )
    with foxglove.open_mcap(path, allow_overwrite=True, context=ctx, writer_options=opts):
        chans: dict[str, foxglove.Channel] = {}
        for topic, name in PROTO_TOPICS.items():
            schema = foxglove.Schema(name=name, encoding="protobuf", data=_descriptor_set(name))
            chans[topic] = foxglove.Channel(
                topic, schema=schema, message_encoding="protobuf", context=ctx
            )
        chans["/cell/objects"] = foxglove.Channel(
            "/cell/objects",
            schema=foxglove.Schema(name="tofcell.FrameObjects", encoding="jsonschema", data=b"{}"),
            message_encoding="json",
            context=ctx,
        )
        for topic, data, t in msgs.items:
            chans[topic].log(data, log_time=t)


def count_messages(path: Path) -> int:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())


def section_writers(kept: Keep, repeat: int, tmp: Path) -> None:
    msgs = messages(kept.reports)
    variants: list[tuple[str, str, Callable[[Path], None]]] = []
    for comp in ("lz4", "zstd"):
        variants.append((f"mcap {_mcap_version()} (ours)", comp, _bind_mcap(msgs, comp)))
        variants.append((f"foxglove-sdk {_fox_version()}", comp, _bind_fox(msgs, comp, None)))
        if comp == "zstd":
            variants.append(
                (
                    f"foxglove-sdk {_fox_version()}, compression_threads=0",
                    comp,
                    _bind_fox(msgs, comp, 0),
                )
            )
            variants.append(
                (
                    f"foxglove-sdk {_fox_version()}, compression_threads=0, level 1",
                    comp,
                    _bind_fox(msgs, comp, 0, 1),
                )
            )
    rows: dict[int, list[tuple[float, float, int]]] = {i: [] for i in range(len(variants))}
    for _ in range(repeat):
        for i, (_, _, write) in enumerate(variants):
            p = tmp / f"cmp{i}.mcap"
            c0, t0 = time.process_time(), time.perf_counter()
            write(p)
            cpu, wall = time.process_time() - c0, time.perf_counter() - t0
            rows[i].append((cpu, wall, p.stat().st_size))
    n_expected = len(msgs.items)
    for i in range(len(variants)):
        p = tmp / f"cmp{i}.mcap"
        n = count_messages(p)
        if n != n_expected:
            raise SystemExit(f"{variants[i][0]}: {n} messages read back, {n_expected} written")
    mb = msgs.nbytes / 1e6
    print(
        f"### 3. The writers, the same serialised messages ({msgs.frames} frames, "
        f"{mb:.0f} MB of messages, {CHUNK_BYTES // 1024} kB chunks)"
    )
    print()
    print(
        "| writer | compression | throughput MB/s of messages (min-max) | CPU ms/frame, "
        "all threads | wall ms/frame | file MB | MB per hour at 30 fps |"
    )
    print("|---|---|---:|---:|---:|---:|---:|")
    for i, (name, comp, _) in enumerate(variants):
        rs = rows[i]
        tp = [mb / r[1] for r in rs]
        cpu = statistics.median(r[0] for r in rs) * 1000 / msgs.frames
        wall = statistics.median(r[1] for r in rs) * 1000 / msgs.frames
        size = rs[-1][2]
        print(
            f"| {name} | {comp} | {statistics.median(tp):.0f} ({min(tp):.0f}-{max(tp):.0f}) | "
            f"{cpu:.2f} | {wall:.2f} | {size / 1e6:.1f} | "
            f"{size / msgs.frames * FPS * 3600 / 1e6:,.0f} |"
        )
    print()
    print(f"- every file read back with the mcap reader: {n_expected} messages each")
    print()


def _bind_mcap(msgs: Messages, comp: str) -> Callable[[Path], None]:
    return lambda p: write_mcap_package(msgs, p, comp)


def _bind_fox(
    msgs: Messages, comp: str, threads: int | None, level: int = 0
) -> Callable[[Path], None]:
    return lambda p: write_foxglove(msgs, p, comp, threads, level)


def _mcap_version() -> str:
    from importlib.metadata import version

    return version("mcap")


def _fox_version() -> str:
    from importlib.metadata import version

    return version("foxglove-sdk")


# -- 5. a failed write ------------------------------------------------------------------
#: the file size limit of the child process that writes (RLIMIT_FSIZE)
FAIL_LIMIT_BYTES = 200_000


def failing_write(kind: str) -> None:
    """In a child process whose files may not grow past FAIL_LIMIT_BYTES: write 100
    messages of 20 kB with the writer ``kind`` and print what it reported."""
    import resource
    import signal

    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit: EFBIG
    resource.setrlimit(resource.RLIMIT_FSIZE, (FAIL_LIMIT_BYTES, FAIL_LIMIT_BYTES))
    path = Path(tempfile.mkdtemp()) / "fail.mcap"
    data = np.random.default_rng(1).bytes(20_000)
    n = 100
    if kind == "mcap":
        from mcap.writer import Writer

        f = path.open("wb")  # closed below: its close fails too (the buffered rest)
        w = Writer(f, chunk_size=65536)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/x", "json", sid)
        for i in range(n):
            try:
                w.add_message(cid, log_time=i, data=data, publish_time=i)
            except OSError as e:
                print(f"add_message raised {type(e).__name__} ({e}) at message {i}")
                break
        else:
            print(f"add_message returned for all {n} messages")
        with contextlib.suppress(OSError):
            f.close()
        return
    import foxglove
    from foxglove.mcap import MCAPWriteOptions

    ctx = foxglove.Context()
    fw = foxglove.open_mcap(path, context=ctx, writer_options=MCAPWriteOptions(chunk_size=65536))
    ch = foxglove.Channel(
        "/x",
        schema=foxglove.Schema(name="x", encoding="jsonschema", data=b"{}"),
        message_encoding="json",
        context=ctx,
    )
    for i in range(n):
        try:
            ch.log(data, log_time=i)
        except Exception as e:  # noqa: BLE001 - what it raises is the question
            print(f"Channel.log raised {type(e).__name__} ({e}) at message {i}")
            return
    try:
        fw.close()
        print(f"Channel.log returned for all {n} messages; close() returned")
    except Exception as e:  # noqa: BLE001
        print(f"Channel.log returned for all {n} messages; close() raised {type(e).__name__}")


def section_failure() -> None:
    import subprocess

    print(
        f"### 5. A failed write (a child process, files limited to {FAIL_LIMIT_BYTES:,} "
        "bytes by RLIMIT_FSIZE; 100 messages of 20 kB)"
    )
    print()
    print("| writer | what the caller saw | lines on stderr |")
    print("|---|---|---:|")
    for kind, name in (
        ("mcap", f"mcap {_mcap_version()}"),
        ("foxglove", f"foxglove-sdk {_fox_version()}"),
    ):
        r = subprocess.run(
            [sys.executable, __file__, "--failing-write", kind],
            capture_output=True,
            text=True,
            check=False,
        )
        err = [line for line in r.stderr.splitlines() if line.strip()]
        first = f" (first: `{err[0][:60]}`)" if err else ""
        print(f"| {name} | {r.stdout.strip()} | {len(err)}{first} |")
    print()


# -- 4. replay speed -------------------------------------------------------------------
def record_log(
    cal: BeltCalibration, frames: list[Frame], d: Path, comp: Compression = "zstd"
) -> Path:
    """A log of the frames as a run writes it (the defaults but ``comp``; a queue that
    holds them all, so that nothing is dropped while the loop runs flat out)."""
    sink = LogSink(
        LogSection(dir=str(d), compression=comp, depth_encoding=DEPTH, queue_size=len(frames) + 100)
    )
    Runner(cal, sinks=[sink]).run(iter(frames))
    if sink.dropped or sink.errors:
        raise SystemExit(f"log {d}: {sink.dropped} dropped, {sink.errors} errors")
    (path,) = d.glob("*.mcap")
    return path


@dataclasses.dataclass
class Recording:
    path: Path
    cal: BeltCalibration
    frames: list[Frame]


def section_replay(recs: dict[str, Recording], repeat: int, tmp: Path) -> None:
    walls: dict[str, list[float]] = {k: [] for k in recs}
    loop: dict[str, list[float]] = {k: [] for k in recs}
    for rec in recs.values():  # warm-up: the first replay of a file reads it from disk
        replay(rec.path, recorded_calibration(rec.path), tmp / "warm.jsonl")
    for _ in range(repeat):
        for name, rec in recs.items():
            t0 = time.perf_counter()
            replay(rec.path, recorded_calibration(rec.path), tmp / "replay.jsonl")
            walls[name].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            Runner(rec.cal).run(iter(rec.frames))
            loop[name].append(time.perf_counter() - t0)
    print("### 4. Replay speed (tofcell.app.offline.replay, no model)")
    print()
    print(
        "| recording | frames | span s | file MB | replay wall s (min-max) | x real time "
        "| the loop alone on the frames in memory, x real time |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, rec in recs.items():
        n = len(rec.frames)
        span = n / FPS
        w = walls[name]
        m = statistics.median(w)
        lm = statistics.median(loop[name])
        print(
            f"| {name}, 30 fps | {n} | {span:.1f} | {rec.path.stat().st_size / 1e6:.0f} | "
            f"{m:.2f} ({min(w):.2f}-{max(w):.2f}) | {span / m:.1f} | {span / lm:.1f} |"
        )
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument(
        "--sections", default="1,2,3,4,5", help="which of the sections to run (default all)"
    )
    ap.add_argument("--failing-write", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.failing_write:
        failing_write(args.failing_write)
        return
    sections = {int(s) for s in args.sections.split(",")}
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}; {args.frames} frames, {args.repeat} passes; "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; load average "
        f"{os.getloadavg()[0]:.2f} at the start"
    )
    print()
    if 5 in sections:
        section_failure()
    if not sections & {1, 2, 3, 4}:
        return
    empty, frames = render(args.frames)
    cal = calibrate(empty)
    kept = Keep()
    Runner(cal, sinks=[kept]).run(iter(frames))
    print(
        f"default cell, seed 2, {frames[0].depth_m.shape[1]}x{frames[0].depth_m.shape[0]}: "
        f"{len(kept.reports)} frames, {sum(len(r.found.objects) for r in kept.reports)} "
        f"detections, {len(kept.results)} results"
    )
    print()
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        if 1 in sections:
            section_writer(cal, kept, args.repeat, tmp)
        if 2 in sections:
            section_loop(cal, frames, args.repeat, tmp)
        if 3 in sections:
            section_writers(kept, args.repeat, tmp)
        if 4 in sections:
            recs = {
                f"640x480, {c}": Recording(
                    record_log(cal, frames, tmp / f"r640{c}", c), cal, frames
                )
                for c in ("zstd", "lz4")
            }
            empty2, frames2 = render(args.frames, factor=2)
            cal2 = calibrate(empty2)
            for c in ("zstd", "lz4"):
                path = record_log(cal2, frames2, tmp / f"r320{c}", c)
                recs[f"320x240, {c}"] = Recording(path, cal2, frames2)
            section_replay(recs, args.repeat, tmp)
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
