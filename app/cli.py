"""``tofcell`` command line.

Every reported problem is one line ``tofcell: error: ...`` on stderr and exit
status 2; a traceback means a bug.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence

from hw.errors import TofcellError

log = logging.getLogger("tofcell")

DEFAULT_CAMERA = "sim://default?realtime=1"


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)-7s %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )


def cmd_run(args: argparse.Namespace) -> int:
    from app.cell import RunConfig, run
    from calib.calibration import load_calibration

    cal = load_calibration(args.calibration) if args.calibration else None
    stats = run(
        RunConfig(
            camera_uri=args.camera,
            calibration=cal,
            calibration_frames=args.calibration_frames,
            duration_s=args.duration,
        )
    )
    return 0 if stats.frames > 0 else 1


def cmd_sim(args: argparse.Namespace) -> int:
    from app.progress import Progress
    from hw.camera import open_camera
    from hw.errors import EndOfStream
    from hw.recording import RecordingWriter
    from hw.sim.backend import SimCamera

    uri = f"sim://{args.scenario}?seed={args.seed}"
    cam = open_camera(uri)
    assert isinstance(cam, SimCamera)
    n = round(
        (args.duration if args.duration is not None else cam.scenario.duration_s) * cam.scenario.fps
    )
    cam.n_frames = n
    progress = Progress(n, f"sim {args.scenario}")
    with cam, RecordingWriter(args.out, depth_encoding=args.depth_encoding) as writer:
        for i in range(n):
            try:
                writer.write(cam.grab())
            except EndOfStream:
                break
            progress.update(i + 1)
        progress.close()
        truth = cam.ground_truth()
        truth["frames"] = writer.n_frames
        writer.attach("ground_truth.json", json.dumps(truth, indent=1).encode())
    log.info(
        "wrote %d frames of scenario %s (seed %d) to %s",
        writer.n_frames,
        args.scenario,
        args.seed,
        args.out,
    )
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from app.sources import grab_frames, parse_range, to_uri
    from calib.calibration import CalibrationParams, calibrate
    from calib.region import parse_roi
    from calib.report import render_report, write_report

    start, stop = parse_range(args.frames)
    roi = parse_roi(args.roi) if args.roi else None
    frames = grab_frames(args.input, start, stop)
    params = CalibrationParams(downstream=args.downstream, surface_degree=args.surface_degree)
    cal = calibrate(
        frames,
        roi_uv=roi,
        params=params,
        source={"input": to_uri(args.input), "range": [start, stop]},
    )
    cal.save(args.out)
    q = cal.quality
    n = cal.plane.normal
    sys.stdout.write(
        f"calibration written to {args.out}\n"
        f"  plane normal (camera) ({n[0]:+.5f}, {n[1]:+.5f}, {n[2]:+.5f})\n"
        f"  camera-to-belt distance {cal.plane.offset * 1000:.1f} mm, "
        f"tilt {q['tilt_deg']:.2f} deg\n"
        f"  belt width {cal.belt_width_m * 1000:.1f} mm, inliers {q['inlier_share']:.1%}\n"
        f"  residual rms: plane {q['plane_rms_mm']:.2f} mm, after surface model "
        f"{q['surface_rms_mm']:.2f} mm\n"
    )
    if args.report:
        from calib.calibration import average_depth

        depth = average_depth(frames, params.min_pixel_valid_share)
        write_report(args.report, render_report(cal, depth, frames[-1].amplitude))
        sys.stdout.write(f"  report image {args.report}\n")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from pathlib import Path

    from app.offline import replay
    from calib.calibration import load_calibration

    cal = load_calibration(args.calibration)
    out_path = Path(args.results)
    with out_path.open("w", encoding="utf-8") as out:
        s = replay(Path(args.recording), cal, out)
    sys.stdout.write(
        f"{s.frames} frames ({s.bad_frames} bad), {s.results} objects finalised "
        f"({s.boxes} boxes, {s.truncated} truncated) -> {out_path}\n"
    )
    if s.reasons:
        sys.stdout.write(
            "frames without objects by reason: "
            + ", ".join(f"{k} {v}" for k, v in sorted(s.reasons.items()))
            + "\n"
        )
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    from hw.sim.scenario import list_scenarios, load_scenario

    for name in list_scenarios():
        s = load_scenario(name)
        sys.stdout.write(f"{name:<12} {s.duration_s:5.0f} s  {s.description}\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tofcell",
        description="Conveyor cell with a ToF camera: calibrate the belt, stream and "
        "record frames.",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser(
        "run",
        help="the main job: calibrate (or load a calibration) and stream",
        description="Open the camera, calibrate from the first frames of an empty "
        "belt (or load --calibration), then stream frames with a status line "
        "every second. Stops on SIGTERM/SIGINT, at --duration or at the end "
        "of a finite source.",
    )
    r.add_argument(
        "--camera",
        default=DEFAULT_CAMERA,
        help=f"camera URI: sim://SCENARIO?seed=N, replay://PATH.mcap (default {DEFAULT_CAMERA})",
    )
    r.add_argument("--calibration", help="calibration JSON to use instead of calibrating")
    r.add_argument(
        "--calibration-frames",
        type=int,
        default=20,
        help="frames of empty belt to calibrate from (default 20)",
    )
    r.add_argument(
        "--duration", type=float, default=0.0, help="seconds to run, 0 = until stopped (default 0)"
    )
    r.set_defaults(func=cmd_run)

    s = sub.add_parser(
        "sim",
        help="write an MCAP recording of a simulated scenario",
        description="Render a scenario and write it as an MCAP recording in "
        "Foxglove conventions, with the ground truth as the attachment "
        "ground_truth.json.",
    )
    s.add_argument(
        "--scenario",
        default="default",
        help="shipped scenario name or TOML path (see 'tofcell scenarios')",
    )
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--duration", type=float, help="seconds (default: the scenario's)")
    s.add_argument("--out", required=True, help="output .mcap")
    s.add_argument(
        "--depth-encoding",
        choices=("32FC1", "16UC1"),
        default="32FC1",
        help="32FC1 metres, bit-exact (default), or 16UC1 millimetres (smaller)",
    )
    s.set_defaults(func=cmd_sim)

    c = sub.add_parser(
        "calibrate",
        help="calibrate the belt from frames of the empty belt",
        description="Fit the belt plane, region, frame and surface model; "
        "write the calibration JSON (and a report PNG).",
    )
    c.add_argument("--input", required=True, help="recording .mcap or camera URI")
    c.add_argument("--frames", default="0:20", help="frame range START:STOP (default 0:20)")
    c.add_argument("--roi", help='belt region as a pixel polygon "u,v u,v u,v ..."')
    c.add_argument(
        "--downstream",
        default="+u",
        choices=("+u", "-u", "+v", "-v"),
        help="image direction in which the belt runs (default +u, to the right)",
    )
    c.add_argument(
        "--surface-degree",
        type=int,
        default=3,
        help="degree of the belt surface polynomial (default 3)",
    )
    c.add_argument("--out", required=True, help="calibration JSON to write")
    c.add_argument("--report", help="calibration report PNG to write")
    c.set_defaults(func=cmd_calibrate)

    rp = sub.add_parser(
        "replay",
        help="measure the objects of a recording, one JSON line each",
        description="Run the per-frame pipeline and the tracker over a "
        "recording and write one JSON line per finalised object.",
    )
    rp.add_argument("recording", help="recording .mcap")
    rp.add_argument("--calibration", required=True, help="calibration JSON")
    rp.add_argument("--results", required=True, help="JSON-lines file to write")
    rp.set_defaults(func=cmd_replay)

    sc = sub.add_parser("scenarios", help="list the shipped simulator scenarios")
    sc.set_defaults(func=cmd_scenarios)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose)
    try:
        code: int = args.func(args)
        return code
    except TofcellError as e:
        sys.stderr.write(f"tofcell: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
