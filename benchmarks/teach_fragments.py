"""The teaching rule's fragments (``[teach]``, :func:`tofcell.app.teach.judge_tracks`)
on class recordings of the simulator and on the foreign tools recording.

    python benchmarks/teach_fragments.py [--kinds helmet,u_channel] [--count 10]
                                         [--duration 40] [--seed 1]
                                         [--foreign ../shared/foreign] [--work DIR]

Simulator: what ``make model`` does for each kind (``tofcell sim --scenario tools
--kinds K --count N --duration T --seed S``, a calibration of ``tofcell sim
--scenario empty --seed 1``), then the replay ``tofcell train`` makes; prints per
recording the tracks, the fragments (which would not be taught), the tracks the
tracker ended without a result, the range of the tracks' time seen over the belt
transit and of their top areas (fused L x W), and the smallest area over the median.
Foreign (check data, nothing here is tuned to it): ``tools.mcap`` calibrated on
``empty.mcap``, all its objects as one class; the whole tracks (not fragments) are
matched to ``truth.json`` by the time their centre passes x = 0 (within ``MATCH_S``)
and y (within ``MATCH_Y_M``): each whole track should be a distinct object.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from tofcell.app.cli import main as tofcell
from tofcell.app.teach import (
    LabelledRecording,
    RecordingTracks,
    TeachConfig,
    judge_recordings,
    tracks_of_recording,
)
from tofcell.calib.calibration import load_calibration
from tofcell.models.features import FeatureParams

#: a whole track matches a foreign object whose centre passes x = 0 within this time
#: of the track's centre (the two belt frames' origins differ by a few centimetres) ...
MATCH_S = 0.5
#: ... and lies within this distance across the belt
MATCH_Y_M = 0.06


def sim(args: list[str]) -> None:
    if tofcell(["sim", *args]) != 0:
        raise SystemExit(f"tofcell sim {' '.join(args)} failed")


def line(rt: RecordingTracks, why: list[str]) -> str:
    seen = [t.seen_s / t.transit_s for t in rt.tracks]
    area = [t.track_dims[0] * t.track_dims[1] for t in rt.tracks]
    med = float(np.median(area)) if area else float("nan")
    return (
        f"| {rt.rec.path.name} | {len(rt.tracks)} | {sum(map(bool, why))} | "
        f"{rt.tracker_dropped} | {rt.transit_s:.2f} | {min(seen):.2f} - {max(seen):.2f} | "
        f"{1e6 * min(area):.0f} - {1e6 * max(area):.0f} | {min(area) / med:.2f} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kinds", default="helmet,u_channel")
    ap.add_argument("--count", type=int, default=10)
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--foreign", default=str(Path(__file__).parent.parent / "../shared/foreign"))
    ap.add_argument("--work", help="folder for the recordings (default: a temporary one)")
    a = ap.parse_args()
    cfg = TeachConfig()
    params = FeatureParams(with_dimensions=True)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(a.work or tmp)
        work.mkdir(parents=True, exist_ok=True)
        if a.kinds:
            empty, cal_path = work / "empty.mcap", work / "calibration.json"
            sim(["--scenario", "empty", "--seed", "1", "--duration", "1", "--out", str(empty)])
            tofcell(["calibrate", "--input", str(empty), "--out", str(cal_path)])
            cal = load_calibration(cal_path)
            found = []
            for k in a.kinds.split(","):
                rec = work / f"{k}.mcap"
                if not rec.is_file():
                    opts = ["--kinds", k, "--count", str(a.count), "--seed", str(a.seed)]
                    sim(
                        [
                            "--scenario",
                            "tools",
                            *opts,
                            "--duration",
                            f"{a.duration:g}",
                            "--out",
                            str(rec),
                        ]
                    )
                found.append(tracks_of_recording(LabelledRecording(k, rec), cal, params))
            why = judge_recordings(found, cfg)
            print(f"\nsimulator, --count {a.count} --duration {a.duration:g} --seed {a.seed}:")
            print(
                "| recording | tracks | fragments | no result | transit (s) | seen / transit "
                "| top area (mm²) | smallest / median area |"
            )
            print("|---|---|---|---|---|---|---|---|")
            for rt in found:
                print(line(rt, why[str(rt.rec.path)]))
        foreign = Path(a.foreign)
        if not (foreign / "tools.mcap").is_file():
            print(f"\n{foreign}: no foreign recordings, skipped")
            return
        cal_path = work / "foreign-calibration.json"
        tofcell(["calibrate", "--input", str(foreign / "empty.mcap"), "--out", str(cal_path)])
        rec = foreign / "tools.mcap"
        rt = tracks_of_recording(
            LabelledRecording("mixed", rec), load_calibration(cal_path), params
        )
        why = judge_recordings([rt], cfg)[str(rec)]
        truth = json.loads((foreign / "truth.json").read_text())["recordings"][rec.name]
        t0_ns = min(o["t_pass_ns"] for o in truth)  # only for printing times
        res = {r["track_id"]: r for r in rt.result_dicts}
        taken: dict[int, int] = {}
        unmatched = 0
        for t, w in zip(rt.tracks, why, strict=True):
            if w:
                continue
            r = res[t.track_id]
            # the time its centre passed x = 0, at the belt speed
            t_x0_ns = r["t_last_ns"] - round(1e9 * r["x_mm"] / 1000 / rt.speed_m_s)
            hit = [
                i
                for i, o in enumerate(truth)
                if abs(o["t_pass_ns"] - t_x0_ns) * 1e-9 < MATCH_S
                and abs(o["y"] - r["y_mm"] / 1000) < MATCH_Y_M
            ]
            if hit:
                taken[hit[0]] = taken.get(hit[0], 0) + 1
            else:
                unmatched += 1
        whole = len(why) - sum(map(bool, why))
        print(f"\nforeign {rec} (check data), {len(truth)} objects:")
        print(f"  {len(rt.tracks)} tracks, {sum(map(bool, why))} fragments, {whole} whole")
        print(
            f"  whole tracks matched to an object: {sum(taken.values())} "
            f"({len(taken)} distinct objects, {sum(n - 1 for n in taken.values())} second "
            f"tracks of one), {unmatched} matching none"
        )
        for i, o in enumerate(truth):
            if i not in taken:
                print(
                    f"  object without a whole track: {o['kind']} passing x = 0 at "
                    f"{(o['t_pass_ns'] - t0_ns) * 1e-9:.2f} s after the first, y {o['y']:+.2f} m"
                )


if __name__ == "__main__":
    main()
