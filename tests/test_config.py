"""The one configuration tree: defaults from the code, one loader, refusals by key."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from tofcell.app.cli import main
from tofcell.app.config import CellConfig, load_config, reference_markdown, reference_toml, walk
from tofcell.hw.errors import ConfigError

DOCS = Path(__file__).resolve().parent.parent / "docs" / "configuration.md"


def test_reference_file_loads_back_to_the_defaults(tmp_path: Path) -> None:
    path = tmp_path / "all.toml"
    path.write_text(reference_toml())
    assert load_config(path) == CellConfig()
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    assert load_config(empty) == CellConfig()


def test_values_are_set_and_converted(tmp_path: Path) -> None:
    path = tmp_path / "cell.toml"
    path.write_text(
        '[camera]\nuri = "replay://x.mcap"\n'
        "[pipeline]\ncell_m = 0.004\n"
        "[pipeline.voxel]\nvoxel_m = 1\n"
        "[tracker]\nspeed_m_s = 0.3\n"
    )
    c = load_config(path)
    assert c.camera.uri == "replay://x.mcap"
    assert c.pipeline.cell_m == 0.004 and c.pipeline.voxel.voxel_m == 1.0
    assert isinstance(c.pipeline.voxel.voxel_m, float)
    assert c.tracker.speed_m_s == 0.3
    assert dataclasses.replace(c.pipeline, cell_m=0.005) == dataclasses.replace(
        CellConfig().pipeline, voxel=c.pipeline.voxel
    )


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[pipeline]\ncel_m = 0.004\n", "unknown key 'pipeline.cel_m'"),
        ("[pipeline.voxel]\nvoxel = 1\n", "unknown key 'pipeline.voxel.voxel'"),
        ("[camrea]\nuri = 'x'\n", "unknown key 'camrea'"),
        ("[calibration]\nframes = 'x'\n", "calibration.frames = 'x': need a whole number"),
        ("[calibration]\nframes = 2.5\n", "calibration.frames = 2.5: need a whole number"),
        ("[pipeline.mask]\nmajority = 1\n", "pipeline.mask.majority = 1: need true or false"),
        ("[pipeline]\ncell_m = nan\n", "pipeline.cell_m = nan: need a finite number"),
        ("pipeline = 3\n", "pipeline must be a table"),
        ("[pipeline]\ncell_m = 0\n", "pipeline: cell_m = 0.0: need in [0.001, 0.05]"),
        ("[pipeline]\nmode = 'bogus'\n", "pipeline.mode = 'bogus': use one of 'grid2d', 'voxel3d'"),
        ("[tracker]\ngate_m = -1\n", "tracker: gate_m = -1.0: need > 0"),
        ("[tracker]\nspeed_m_s = -0.2\n", "tracker: speed_m_s = -0.2: need >= 0"),
        ("[calibration.fit]\nsurface_degree = -1\n", "surface_degree = -1: need in [0, 6]"),
        ("[calibration.fit]\ndownstream = 'up'\n", "calibration.fit.downstream = 'up'"),
        ("[pipeline.seam]\nmin_fill = 1.5\n", "pipeline.seam: min_fill = 1.5: need in [0, 1]"),
        ("[runner.drift]\nmin_belt_share = 2\n", "min_belt_share = 2.0: need in [0, 1]"),
        ("[classify]\naverage_frames = -1\n", "classify: average_frames = -1: need >= 0"),
        ("[pipeline.mask]\nlow_m = 0.01\n", "low_m 0.01 is above high_m 0.005"),
        (
            "[log]\nraw_frames = 'with_objects'\nraw_margin_frames = 3\n",
            "must exceed tracker.max_missed (3)",
        ),
        ("[pipeline\n", "not valid TOML"),
    ],
)
def test_bad_files_are_refused_by_key(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert str(path) in str(e.value) and needle in str(e.value)


def test_ranges_hold_for_sections_built_in_code_too() -> None:
    from tofcell.app.vision.config import PipelineConfig

    with pytest.raises(ConfigError, match=r"cell_m = 0.0: need in \[0.001, 0.05\]"):
        PipelineConfig(cell_m=0.0)
    assert PipelineConfig(cell_m=0.004).cell_m == 0.004


def test_config_check_refuses_a_value_out_of_range(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "cell.toml"
    path.write_text("[pipeline]\ncell_m = 0\n")
    assert main(["config", "--check", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cell.toml: pipeline: cell_m = 0.0" in err[0]


def test_missing_file_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "--check", str(tmp_path / "nope.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.toml: cannot read the configuration" in err[0]


def test_every_key_is_documented_with_a_comment() -> None:
    missing = [item.key for item in walk() if not isinstance(item, tuple) and not item.doc]
    assert missing == []


def test_docs_quote_the_defaults_of_the_code(capsys: pytest.CaptureFixture[str]) -> None:
    """docs/configuration.md is generated: regenerate with
    ``tofcell config --defaults --format md > docs/configuration.md``."""
    assert main(["config", "--defaults", "--format", "md"]) == 0
    out = capsys.readouterr().out
    assert out == reference_markdown()
    assert DOCS.read_text() == out


def test_run_takes_its_settings_from_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """camera.uri and the tracker's section come from --config: the same run gives its
    three objects by default and none when the file asks for tracks of 10,000 frames."""
    monkeypatch.delenv("TOFCELL_CAMERA", raising=False)
    monkeypatch.delenv("TOFCELL_CALIBRATION", raising=False)
    scenario = Path(__file__).parent / "data" / "e2e.toml"
    uri = f"sim://{scenario}?seed=4"
    plain, strict = tmp_path / "plain.toml", tmp_path / "strict.toml"
    plain.write_text(f'[camera]\nuri = "{uri}"\n')
    strict.write_text(f'[camera]\nuri = "{uri}"\n[tracker]\nmin_frames = 10000\n')
    lines = {}
    for cfg in (plain, strict):
        out = tmp_path / f"{cfg.stem}.jsonl"
        argv = ["run", "--config", str(cfg), "--model", "none", "--results", str(out)]
        assert main([*argv, "--modbus-port", "0", "--no-log"]) == 0
        lines[cfg.stem] = out.read_text().splitlines()
    assert len(lines["plain"]) == 3 and lines["strict"] == []


def test_run_reads_the_file_named_by_the_environment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The service's environment file can name the configuration (TOFCELL_CONFIG)."""
    cfg = tmp_path / "env.toml"
    cfg.write_text("[runner]\nstatus_every_s = -1\n")
    monkeypatch.setenv("TOFCELL_CONFIG", str(cfg))
    assert main(["run", "--camera", "sim://empty?seed=1&frames=22"]) == 78  # EX_CONFIG
    err = capsys.readouterr().err
    assert "env.toml: runner: status_every_s = -1.0: need >= 0" in err


def test_run_refuses_a_bad_file_before_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "cell.toml"
    cfg.write_text("[tracker]\ngate_mm = 80\n")
    argv = ["run", "--config", str(cfg), "--camera", "sim://empty?seed=1&frames=22"]
    assert main(argv) == 78  # EX_CONFIG
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cell.toml: unknown key 'tracker.gate_mm'" in err[0]
