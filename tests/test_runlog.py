"""A run is the unit of the log (issue 22): the files of one rotated run carry its id,
their sequence number and their predecessor; ``tofcell replay`` of a folder replays
them in order as one stream; a middle file alone lists the results it cuts as
partial; a missing file is a named gap; ``--result-id`` and ``--at`` replay only
what a result needs; ``tofcell inspect`` of a folder lists the runs."""

from __future__ import annotations

import json
import logging
import re
import shutil
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.test_mcaplog import cell
from tofcell.app.cell import RunConfig, run
from tofcell.app.sinks.mcaplog import LogSection

#: small files: the e2e cell (12 s, 320x240, 15 fps, 32FC1) rotates 4 times or more
MAX_FILE_MB = 16.0


def _meta(path: Path) -> dict[str, str]:
    with path.open("rb") as f:
        return next(dict(m.metadata) for m in make_reader(f).iter_metadata() if m.name == "tofcell")


def _records(path: Path, topic: str) -> list[tuple[int, dict]]:
    with path.open("rb") as f:
        return [
            (m.log_time, json.loads(m.data))
            for _, _, m in make_reader(f).iter_messages(topics=[topic], log_time_order=True)
        ]


def _device_span(path: Path) -> tuple[int, int]:
    d = [r["device_ns"] for _, r in _records(path, "/cell/objects")]
    return min(d), max(d)


@pytest.fixture(scope="module")
def rotated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder of one simulated run whose log rotated at least three times."""
    from tofcell.app.classify import TrackClassifier
    from tofcell.models.store import load_model, model_dir_of

    d = tmp_path_factory.mktemp("rotated")
    model = TrackClassifier(load_model(model_dir_of("default")))  # every whole view
    run(RunConfig(cell(LogSection(dir=str(d), max_file_mb=MAX_FILE_MB)), classifier=model))
    return d


def _files(d: Path) -> list[Path]:
    return sorted(d.glob("tofcell-*.mcap"))


def _spanning(d: Path) -> tuple[dict, int]:
    """A recorded result whose track began in one file and ended in a later one, that
    a middle file records (not the last), and the index of that file."""
    files = _files(d)
    spans = [_device_span(p) for p in files]
    for k, p in enumerate(files[:-1]):
        for _, r in _records(p, "/cell/results"):
            first = next(i for i, (a, b) in enumerate(spans) if a <= r["t_first_ns"] <= b)
            if first < k:
                return r, k
    raise AssertionError("no result's track spans a file boundary")


def test_every_file_of_a_run_names_its_run_its_place_and_the_file_before(rotated: Path) -> None:
    files = _files(rotated)
    assert len(files) >= 4  # rotated at least three times
    metas = [_meta(p) for p in files]
    assert len({m["run_id"] for m in metas}) == 1 and metas[0]["run_id"]
    assert [int(m["file_seq"]) for m in metas] == list(range(1, len(files) + 1))
    assert [m["prev_file"] for m in metas] == ["", *(p.name for p in files[:-1])]
    # the decision's window as the replay reads it back: 0 (every whole view) is a
    # window, not "not recorded" (a replay then took the configuration's)
    from tofcell.app.offline import recorded_average_frames

    assert metas[0]["average_frames"] == "0" and recorded_average_frames(files[0]) == 0
    # and an index of what it holds, written when it completed: a folder is listed
    # and a result found from the files' summaries
    for p in files:
        with p.open("rb") as f:
            idx = next(
                dict(m.metadata)
                for m in make_reader(f).iter_metadata()
                if m.name == "tofcell_index"
            )
        objects = _records(p, "/cell/objects")
        assert int(idx["frames"]) == len(objects)
        assert (int(idx["first_device_ns"]), int(idx["last_device_ns"])) == _device_span(p)
        want = [
            [r.get("result_id", 0), r["track_id"], r["t_first_ns"], r["t_last_ns"], t]
            for t, r in _records(p, "/cell/results")
        ]
        assert json.loads(idx["results"]) == want


def test_replay_of_the_run_folder_is_identical_and_a_middle_file_lists_partials(
    rotated: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tofcell.app.cli import main

    spanning, recorded_in = _spanning(rotated)
    capsys.readouterr()
    assert main(["replay", str(rotated), "--compare"]) == 0
    out = capsys.readouterr().out
    assert "identical: 3 results, as recorded" in out, out
    # the middle file that records it, alone: that result is partial (its track
    # began before the first file given), not a difference
    middle = _files(rotated)[recorded_in]
    assert main(["replay", str(middle), "--compare"]) == 0
    out = capsys.readouterr().out
    rid = spanning["result_id"]
    assert re.search(rf"partial: result {rid} \(track {spanning['track_id']}\): began before", out)
    assert "different" not in out


def test_a_glob_and_a_list_of_files_replay_as_the_folder(
    rotated: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tofcell.app.cli import main

    files = [str(p) for p in _files(rotated)]
    capsys.readouterr()
    assert main(["replay", str(rotated / "tofcell-*.mcap"), "--compare"]) == 0
    assert "identical: 3 results, as recorded" in capsys.readouterr().out
    assert main(["replay", *reversed(files), "--compare"]) == 0  # put back in order
    assert "identical: 3 results, as recorded" in capsys.readouterr().out


@pytest.fixture(scope="module")
def longer(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A longer run (26 s, five boxes) in five files of some 5 s: a track lies wholly
    in the first two files, and two wholly in the last two."""
    d = tmp_path_factory.mktemp("longer")
    uri = f"sim://{Path(__file__).parent / 'data' / 'run22.toml'}?seed=4"
    run(RunConfig(cell(LogSection(dir=str(d), max_file_mb=45.0), uri=uri)))
    return d


def test_a_run_with_a_middle_file_missing_names_the_gap_and_goes_on(
    longer: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tofcell.app.cli import main

    d = tmp_path / "gap"
    shutil.copytree(longer, d)
    files = _files(d)
    assert len(files) >= 5
    gone = files[2]
    lost_span = _device_span(gone)
    gone.unlink()
    recorded = [r for p in _files(d) for _, r in _records(p, "/cell/results")]
    capsys.readouterr()
    code = main(["replay", str(d), "--compare", "--results", str(tmp_path / "r.jsonl")])
    out = capsys.readouterr().out
    assert re.search(
        rf"gap: file 3 of run \S+ \({gone.name}\) missing: \S+ to \S+ \([0-9.]+ s\)", out
    ), out
    replayed = [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()]
    # the results of tracks wholly before and wholly after the gap are as recorded
    before = [r for r in recorded if r["t_last_ns"] < lost_span[0]]
    after = [r for r in recorded if r["t_first_ns"] > lost_span[1]]
    assert before and after  # the replay went on past the gap
    assert all(r in replayed for r in before + after)
    # those whose tracks crossed it are partial, not differences (and the one the
    # missing file recorded is a replayed track cut by the gap)
    assert re.search(r"partial: replayed track \d+: cut by a gap", out), out
    crossed = [r for r in recorded if r not in before + after]
    assert crossed
    for r in crossed:
        assert f"partial: result {r['result_id']} (track {r['track_id']})" in out, out
    assert code == 0 and "different" not in out
    assert f"identical: {len(before) + len(after)} results, as recorded" in out
    assert " 0 dropped)" in out  # the missing file's frames are the gap, not drops


def test_result_id_and_at_reproduce_a_result_whose_track_began_in_the_file_before(
    rotated: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tofcell.app.cli import main

    spanning, _ = _spanning(rotated)
    rid = spanning["result_id"]
    out_path = tmp_path / "one.jsonl"
    capsys.readouterr()
    code = main(
        ["replay", str(rotated), "--result-id", str(rid), "--results", str(out_path), "--compare"]
    )
    out = capsys.readouterr().out
    assert code == 0, out
    assert [json.loads(x) for x in out_path.read_text().splitlines()] == [spanning]
    m = re.search(r"replayed ([0-9.]+) s of the run's ([0-9.]+) s", out)
    assert m and float(m[1]) < float(m[2]), out
    # from a lead time before its track's first frame
    code = main(["replay", str(rotated), "--result-id", str(rid), "--lead-s", "0.5", "--compare"])
    out = capsys.readouterr().out
    assert code == 0, out
    m2 = re.search(r"replayed ([0-9.]+) s of the run's ([0-9.]+) s", out)
    assert m2 and float(m2[1]) < float(m2[2])
    # no lead at all: still the frame before the track's first is replayed (the
    # tracks in view at the first frame replayed are partial)
    code = main(["replay", str(rotated), "--result-id", str(rid), "--lead-s", "0", "--compare"])
    out = capsys.readouterr().out
    assert code == 0 and "identical: result" in out, out
    # --at: seconds into the run, in the middle of the track
    first = _records(_files(rotated)[0], "/cell/objects")[0][1]["device_ns"]
    at_s = ((spanning["t_first_ns"] + spanning["t_last_ns"]) / 2 - first) / 1e9
    code = main(
        ["replay", str(rotated), "--at", f"{at_s:.2f}", "--results", str(out_path), "--compare"]
    )
    out = capsys.readouterr().out
    assert code == 0, out
    assert [json.loads(x) for x in out_path.read_text().splitlines()] == [spanning]
    # --at: the cell's clock (ISO, UTC), the same instant
    host = next(
        t for t, r in _records(_files(rotated)[0], "/cell/objects") if r["device_ns"] == first
    ) + round(at_s * 1e9)
    iso = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(host // 10**9)) + f".{host % 10**9:09d}Z"
    code = main(
        ["replay", str(rotated), "--at", iso[:23] + "Z", "--results", str(out_path), "--compare"]
    )
    out = capsys.readouterr().out
    assert code == 0, out
    assert [json.loads(x) for x in out_path.read_text().splitlines()] == [spanning]


def test_replay_of_a_run_is_byte_identical_twice(rotated: Path, tmp_path: Path) -> None:
    from tofcell.app.cli import main

    outs = [tmp_path / "a.jsonl", tmp_path / "b.jsonl"]
    for p in outs:
        assert main(["replay", str(rotated), "--results", str(p)]) == 0
    assert outs[0].read_bytes() == outs[1].read_bytes() and outs[0].stat().st_size > 0


def test_explain_writes_the_track_table_and_a_png(
    rotated: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import cv2

    from tofcell.app.cli import main

    spanning, _ = _spanning(rotated)
    png = tmp_path / "explain.png"
    capsys.readouterr()
    code = main(
        ["replay", str(rotated), "--result-id", str(spanning["result_id"]), "--lead-s", "0.5",
         "--explain", str(png), "--compare"]
    )  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0, out
    rows = [x for x in out.splitlines() if re.match(r"\s*\d+\s+\d+\.\d{3}\s+(whole|cut)", x)]
    assert len(rows) == spanning["n_frames"]
    assert sum(" whole " in x for x in rows) == spanning["n_whole"]
    assert "class scores (SVM decision values" in out  # the log's model, per class
    scores = re.findall(r"^  (\S+)\s+([+-][0-9.]+)$", out, re.MULTILINE)
    assert len(scores) >= 2 and all(abs(float(v)) > 0 for _, v in scores)
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 100


def test_inspect_of_a_folder_lists_the_run_its_files_and_gaps(
    rotated: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tofcell.app.cli import main

    d = tmp_path / "gap"
    shutil.copytree(rotated, d)
    gone = _files(d)[1]
    gone.unlink()
    n_files = len(_files(d))
    capsys.readouterr()
    assert main(["inspect", str(d), "--csv", str(tmp_path / "all.csv")]) == 0
    out = capsys.readouterr().out
    assert re.search(rf"run \S+: {n_files} files \(1 missing\)", out), out
    assert "gap: file 2" in out
    rows = (tmp_path / "all.csv").read_text().splitlines()
    recorded = [r for p in _files(d) for _, r in _records(p, "/cell/results")]
    assert rows[0].startswith("result_id,") and len(rows) == 1 + len(recorded)


def _log_lines(path: Path) -> list[str]:
    from foxglove_schemas_protobuf.Log_pb2 import Log

    out = []
    with path.open("rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=["/log"], log_time_order=False):
            rec = Log()
            rec.ParseFromString(m.data)
            out.append(rec.message)
    return out


def test_retention_deletes_the_oldest_run_first_and_says_which_run_lost_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    # an older run's files in the folder, then a run whose folder cap holds a few of
    # its files only: the older run goes first, whole; then the run loses its oldest
    # files, which /log and the status say; what is left replays, its start named
    from tests.test_mcaplog import small_frames
    from tofcell.app.cli import main
    from tofcell.app.records import FrameReport, RunContext
    from tofcell.app.sinks.mcaplog import McapLogWriter
    from tofcell.app.vision.pipeline import FrameObjects

    w = McapLogWriter(LogSection(dir=str(tmp_path), max_file_mb=0.05, chunk_kb=64))
    w.open(RunContext("older"))
    for fr in small_frames(6):
        w.frame(FrameReport(fr, FrameObjects(fr.counter, fr.device_ns), None))
    w.close()
    older = _files(tmp_path)
    assert len(older) >= 2
    old_run = _meta(older[0])["run_id"]
    section = LogSection(dir=str(tmp_path), max_file_mb=8.0, max_total_mb=40.0, min_free_mb=0.0)
    with caplog.at_level(logging.INFO, logger="tofcell.log"):
        run(RunConfig(cell(section)))
    left = [p for p in _files(tmp_path) if p not in older]
    assert not any(p.exists() for p in older)  # the older run went, whole
    seqs = [int(_meta(p)["file_seq"]) for p in left]
    assert seqs[0] > 1 and seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # no hole
    new_run = _meta(left[0])["run_id"]
    # (said in the new run's first file too, which went later)
    assert f"log retention: run {old_run} deleted whole ({len(older)} files" in caplog.text
    lines = [x for p in left for x in _log_lines(p)]
    assert any(
        f"run {new_run} lost its oldest files (1-{seqs[0] - 1}): it begins at file {seqs[0]}" in x
        for x in lines
    ), lines
    # each status: the run and the file it began at then (the status interval is
    # wall time: the last retentions may come after the last status)
    status = [(int(_meta(p)["file_seq"]), r) for p in left for _, r in _records(p, "/cell/status")]
    assert status and all(set(r["log_retention"]) == {new_run} for _, r in status)
    assert all(1 < r["log_retention"][new_run] <= k for k, r in status)
    capsys.readouterr()
    assert main(["replay", str(tmp_path), "--compare"]) == 0
    out = capsys.readouterr().out
    assert f"run {new_run} begins at file {seqs[0]} here" in out and "different" not in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--result-id", "99", "--compare"], "--result-id 99: not in run "),
        (["--at", "yesterday", "--compare"], "--at yesterday: neither seconds into the run"),
        (["--lead-s", "1", "--compare"], "--lead-s and --explain: only with --result-id or --at"),
        (["--result-id", "1", "--at", "3", "--compare"], "--result-id and --at: give one"),
        (["--run", "nope", "--compare"], "--run nope: not among "),
    ],
)
def test_bad_jumps_are_one_line_naming_the_option(
    rotated: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    from tofcell.app.cli import main

    capsys.readouterr()
    assert main(["replay", str(rotated), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tofcell: error: ") and message in err and err.count("\n") == 1, err


def test_two_runs_need_run_and_a_glob_that_matches_nothing_is_named(
    rotated: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tests.test_mcaplog import small_frames
    from tofcell.app.cli import main
    from tofcell.app.records import FrameReport, RunContext
    from tofcell.app.sinks.mcaplog import McapLogWriter
    from tofcell.app.vision.pipeline import FrameObjects

    d = tmp_path / "two"
    shutil.copytree(rotated, d)
    w = McapLogWriter(LogSection(dir=str(d)))
    w.open(RunContext("other"))
    fr = small_frames(1)[0]
    w.frame(FrameReport(fr, FrameObjects(fr.counter, fr.device_ns), None))
    w.close()
    capsys.readouterr()
    assert main(["replay", str(d), "--compare"]) == 2
    assert "hold 2 runs" in capsys.readouterr().err
    run_id = _meta(_files(rotated)[0])["run_id"]
    assert main(["replay", str(d), "--run", run_id, "--compare"]) == 0
    assert "identical: 3 results, as recorded" in capsys.readouterr().out
    assert main(["inspect", str(d)]) == 0
    assert capsys.readouterr().out.count("\nrun ") + 1 == 2
    assert main(["replay", str(tmp_path / "none-*.mcap"), "--compare"]) == 2
    assert "none-*.mcap: no file matches" in capsys.readouterr().err
