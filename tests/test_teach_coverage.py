"""Teaching coverage (poses seen, warnings) and the per-track confusion matrix of
``tofcell evaluate``: small synthetic inputs, no replay."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from tofcell.app.coverage import (
    class_coverage,
    confusion_of_tracks,
    missing_stable_poses,
    pose_groups,
    poses,
    track_confusion,
)
from tofcell.app.plots import track_confusion_png, track_confusion_size, write_png
from tofcell.app.teach import TeachConfig, TrackFeatures
from tofcell.hw.sim.scenario import ObjectSpec, place
from tofcell.hw.sim.shapes import TOOL_SHAPES
from tofcell.models.classifier import train
from tofcell.models.features import FeatureParams
from tofcell.models.store import Model

#: a helmet upright and on its side (the simulator's nominal extents, m)
UPRIGHT = (0.260, 0.220, 0.110)
ON_SIDE = (0.260, 0.110, 0.220)


def family(dims: tuple[float, float, float], factors: list[float]) -> list[tuple[float, ...]]:
    """Members of a family: ``dims`` scaled by each factor (the +-15 % of the simulator)."""
    return [tuple(f * d for d in dims) for f in factors]


def test_poses_group_a_family_and_part_two_stable_poses() -> None:
    ex = np.array(family(UPRIGHT, [0.86, 1.0, 1.14]) + family(ON_SIDE, [0.95, 1.1]))
    groups = pose_groups(ex, TeachConfig().pose_link)
    assert [g.tolist() for g in groups] == [[0, 1, 2], [3, 4]]
    assert [len(p) for p in poses(ex, 0.35)] == [3, 2]
    # single linkage: a chain of members each close to the next is one pose
    chain = np.array(family(UPRIGHT, [0.7, 0.9, 1.15]))
    assert len(poses(chain, 0.35)) == 1


def test_the_pose_link_parts_the_simulators_stable_poses() -> None:
    # 12 members of each tool family (sizes +-15 %) in each of its stable poses of
    # distinct extents, measured perfectly: one group per pose, none mixing two
    cfg = TeachConfig()
    for kind, shape in TOOL_SHAPES.items():
        by_extents: dict[tuple[float, ...], str] = {}
        for pose in shape.poses:
            by_extents.setdefault(tuple(np.round(extents(kind, pose, -1), 4)), pose)
        rows = [(p, extents(kind, p, v)) for p in by_extents.values() for v in range(12)]
        groups = pose_groups(np.array([r[1] for r in rows]), cfg.pose_link, cfg.pose_tolerance_m)
        assert len(groups) == len(by_extents), kind
        assert all(len({rows[i][0] for i in g}) == 1 for g in groups), kind


def extents(kind: str, pose: str, variant: int) -> tuple[float, float, float]:
    """The true (length, width, height) of a member of a tool family in a pose (m)."""
    s = place(ObjectSpec(kind=kind, pose=pose, variant=variant), 0).size_m
    a, b = sorted(s[:2], reverse=True)
    return (a, b, s[2])


def test_a_well_covered_class_is_not_warned_of() -> None:
    dims = family(UPRIGHT, [0.86, 0.95, 1.05, 1.14]) + family(ON_SIDE, [0.9, 1.0, 1.1])
    c = class_coverage("helmet", dims, TeachConfig())  # type: ignore[arg-type]
    assert c.n_tracks == 7 and [p.n_tracks for p in c.poses] == [4, 3]
    assert c.warnings == []
    lines = c.lines()
    assert lines[0] == "helmet: 7 whole tracks in 2 poses seen"
    # pose 1: 224-296 x 189-251 x 95-125 mm (0.86 .. 1.14 of the nominal), spread 28 %
    assert lines[1] == "  pose 1: 4 tracks, 224-296 x 189-251 x 95-125 mm, spread 28 / 28 / 28 %"
    assert c.to_dict()["poses"][1] == {
        "tracks": 3,
        "min_mm": [234.0, 99.0, 198.0],
        "max_mm": [286.0, 121.0, 242.0],
    }


def test_a_class_taught_in_one_pose_from_too_few_tracks_is_warned_of() -> None:
    c = class_coverage("helmet", family(UPRIGHT, [0.95, 1.05]), TeachConfig())  # type: ignore[arg-type]
    assert len(c.poses) == 1
    assert c.warnings == [
        "class 'helmet': taught from 2 whole tracks, fewer than teach.min_class_tracks 5: "
        "show it more objects, in every pose it can lie in",
        "class 'helmet': pose 1 (260 x 220 x 110 mm) seen in 2 tracks, fewer than "
        "teach.min_pose_tracks 3: its sizes are not learnt (show it more often in that pose)",
    ]


def test_a_pose_seen_once_is_warned_of_in_a_class_of_enough_tracks() -> None:
    dims = [*family(UPRIGHT, [0.86, 0.95, 1.0, 1.05, 1.14]), ON_SIDE]
    c = class_coverage("helmet", dims, TeachConfig())  # type: ignore[arg-type]
    assert [p.n_tracks for p in c.poses] == [5, 1]
    assert len(c.warnings) == 1
    assert c.warnings[0].startswith("class 'helmet': pose 2 (260 x 110 x 220 mm) seen in 1 ")
    # the thresholds are the configuration's
    assert class_coverage("helmet", dims, TeachConfig(min_pose_tracks=1)).warnings == []  # type: ignore[arg-type]


def test_the_simulators_stable_poses_never_shown_are_named() -> None:
    shown = [{"kind": "helmet", "pose": "upright"}, {"kind": "helmet", "pose": "upright"}]
    assert missing_stable_poses("helmet", shown) == [
        "class 'helmet': the simulator's helmet has 3 stable poses; never shown in its "
        "recordings: on_side, upside_down"
    ]
    every = [{"kind": "helmet", "pose": p} for p in ("upright", "upside_down", "on_side")]
    assert missing_stable_poses("helmet", every) == []
    assert missing_stable_poses("x", [{"kind": "box", "pose": ""}]) == []  # not a tool shape


def constructed() -> list[tuple[str, str]]:
    """Ten plates (8 right, 1 unknown, 1 as a helmet), six helmets (5 right, 1 box),
    four pipes never taught (3 unknown, 1 as a helmet)."""
    return (
        [("plate", "plate")] * 8
        + [("plate", "unknown"), ("plate", "helmet")]
        + [("helmet", "helmet")] * 5
        + [("helmet", "box")]
        + [("pipe", "unknown")] * 3
        + [("pipe", "helmet")]
    )


def test_the_confusion_matrix_counts_and_rates() -> None:
    c = track_confusion(["helmet", "plate", "pipe"], ["helmet", "plate"], constructed())
    assert c.cols == ["helmet", "plate", "unknown", "box"]
    assert c.counts.tolist() == [[5, 0, 0, 1], [1, 8, 1, 0], [1, 0, 3, 0]]
    assert c.novel == frozenset({"pipe"})
    assert c.recall("plate") == 0.8 and c.recall("helmet") == 5 / 6
    assert c.precision("helmet") == 5 / 7 and c.precision("plate") == 1.0
    assert c.unknown_rate(["helmet", "plate"]) == 1 / 16 and c.unknown_rate(["pipe"]) == 0.75
    table = c.markdown().splitlines()
    assert table[0] == "| true \\ reported | helmet | plate | unknown | box | tracks | recall |"
    assert table[2] == "| helmet | 5 | 0 | 0 | 1 | 6 | 83.3% |"
    assert table[3] == "| plate | 1 | 8 | 1 | 0 | 10 | 80.0% |"
    assert table[4] == "| pipe (never taught) | 1 | 0 | 3 | 0 | 4 | 75.0% unknown or box |"
    assert table[5] == "| precision | 71.4% | 100.0% | - | - | | |"
    assert table[-1] == "reported unknown: taught classes 6.2%, never-taught classes 75.0%"


def test_the_confusion_png_decodes_at_its_size(tmp_path: Path) -> None:
    c = track_confusion(["helmet", "plate", "pipe"], ["helmet", "plate"], constructed())
    path = tmp_path / "confusion_tracks.png"
    write_png(path, track_confusion_png(c))
    img = cv2.imread(str(path))
    assert img is not None
    # 3 rows + precision, 4 columns + recall, 64 px each, beside the labels and margins
    assert track_confusion_size(3, 4) == (120 + 4 * 64 + 20, 210 + 5 * 64 + 20)
    assert img.shape == (396, 550, 3)
    # the right answers are shaded green: the plate row's plate cell (8 of 10)
    y, x = 120 + 64 + 32, 210 + 64 + 50
    b, g, r = (int(v) for v in img[y, x])
    assert g == 255 and b == r < 255


#: three taught classes of 2-D features (blobs around these centres), and a point no
#: SVM claims
CENTRES = {"a": (0.0, 0.0), "b": (3.0, 0.0), "c": (0.0, 3.0)}
FAR = (20.0, -20.0)


def blob_model() -> Model:
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.normal(c, 0.4, size=(40, 2)) for c in CENTRES.values()])
    y = [name for name in CENTRES for _ in range(40)]
    groups = np.array([k * 100 + i // 5 for k in range(3) for i in range(40)])
    clf = train(x, y, groups, seed=0, folds=3, c_grid=(10.0,), gamma_grid=(0.5,))
    return Model(clf, FeatureParams(sets=("laplacian",)), {})


def track(name: str, *at: tuple[float, float], kind: str = "object") -> TrackFeatures:
    """A track of true class ``name`` whose frames' features are ``at`` (oldest first)."""
    return TrackFeatures(
        name, "constructed", 0, kind, [np.array(f) for f in at], [], (0.3, 0.2, 0.1)
    )


def test_the_confusion_of_tracks_decides_each_as_the_cell_does() -> None:
    a, b, c = CENTRES.values()
    tracks = (
        # a: 4 right (one right by its last 5 frames only, neither by its last one
        # nor by all), 1 as b, 1 no SVM claims, 1 box no SVM claims, 1 without a
        # whole view
        [track("a", a, a, a)] * 3
        + [track("a", b, b, b, b, a, a, a, a, b), track("a", b, b, b)]
        + [track("a", FAR), track("a", FAR, kind="box"), track("a")]
        # b: 3 right, 1 as c; c: 3 right, one of kind box (an SVM claims it)
        + [track("b", b)] * 3
        + [track("b", c), track("c", c), track("c", c), track("c", c, kind="box")]
        # d never taught: 2 unknown (one without a whole view), 1 box, 1 as a
        + [track("d", FAR), track("d"), track("d", FAR, kind="box"), track("d", a)]
    )
    conf = confusion_of_tracks(blob_model(), tracks, window=5)
    assert conf.rows == ["a", "b", "c", "d"] and conf.novel == frozenset({"d"})
    assert conf.cols == ["a", "b", "c", "unknown", "box"]
    assert conf.counts.tolist() == [
        [4, 1, 0, 2, 1],
        [0, 3, 1, 0, 0],
        [0, 0, 3, 0, 0],
        [1, 0, 0, 2, 1],
    ]
    assert [conf.recall(n) for n in "abc"] == [0.5, 0.75, 1.0]
    assert [conf.precision(n) for n in "abc"] == [0.8, 0.75, 0.75]
    assert conf.unknown_rate("abc") == 2 / 15 and conf.unknown_rate(["d"]) == 0.5
    table = conf.markdown().splitlines()
    assert table[5] == "| d (never taught) | 1 | 0 | 0 | 2 | 1 | 4 | 75.0% unknown or box |"
    assert table[-1] == "reported unknown: taught classes 13.3%, never-taught classes 50.0%"
