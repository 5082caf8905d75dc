"""Score finalised results (JSON-ready dicts) against a simulator run's ground truth."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: a result within this distance (m) of an object's true centre belongs to it
MATCH_M = 0.06
#: an object whose centre crosses |x| < CENTRE_X_M during the run must be reported
CENTRE_X_M = 0.25


@dataclass
class Score:
    matched: list[tuple[dict[str, Any], dict[str, Any]]] = field(default_factory=list)
    missed: list[dict[str, Any]] = field(default_factory=list)
    phantoms: list[dict[str, Any]] = field(default_factory=list)

    def pairs_separated(
        self, truth: dict[str, Any], kind: str, t0_s: float, t1_s: float
    ) -> tuple[int, int]:
        """(separated, total) touching pairs of ``kind`` ("step"/"similar") that crossed
        the centre of the view during the run: separated = both reported, apart."""
        matched = {t["id"] for _, t in self.matched}
        groups: dict[int, list[dict[str, Any]]] = {}
        for o in truth["objects"]:
            if o.get("touching") == kind and _crossed(o, truth, t0_s, t1_s):
                groups.setdefault(o["group"], []).append(o)
        pairs = [g for g in groups.values() if len(g) == 2]
        return sum(all(o["id"] in matched for o in g) for g in pairs), len(pairs)

    def box_errors_mm(self) -> dict[str, np.ndarray]:
        """Signed errors (result - truth) of boxes that were measured whole, leaving out
        touching pairs reported as one object (their error is the merge, counted apart)."""
        in_group: dict[int, int] = {}
        for _, t in self.matched:
            if t.get("group", -1) >= 0:
                in_group[t["group"]] = in_group.get(t["group"], 0) + 1
        rows = [
            (
                r["length_mm"] - 1000 * t["size_m"][0],
                r["width_mm"] - 1000 * t["size_m"][1],
                r["height_mm"] - 1000 * t["size_m"][2],
            )
            for r, t in self.matched
            if t["is_box"] and not r["truncated"] and in_group.get(t.get("group", -1), 2) == 2
        ]
        a = np.asarray(rows, dtype=np.float64).reshape(-1, 3)
        return {"length": a[:, 0], "width": a[:, 1], "height": a[:, 2]}


def truth_xy(obj: dict[str, Any], t_s: float, truth: dict[str, Any]) -> tuple[float, float]:
    """True footprint centre of ``obj`` in the belt frame at time ``t_s``."""
    b = truth["belt"]
    x_world = b["spawn_x_m"] + b["speed_m_s"] * (t_s - obj["t_enter_s"])
    return x_world - truth["camera"].get("belt_origin_x_world_m", 0.0), obj["y_m"]


def score(results: list[dict[str, Any]], truth: dict[str, Any], t0_s: float, t1_s: float) -> Score:
    """Match results to the objects of a run that lasted from ``t0_s`` to ``t1_s``."""
    out = Score()
    taken: set[int] = set()
    for r in sorted(results, key=lambda r: r["t_last_ns"]):
        t = r["t_last_ns"] * 1e-9
        best, best_d = None, MATCH_M
        for o in truth["objects"]:
            x, y = truth_xy(o, t, truth)
            d = float(np.hypot(r["x_mm"] / 1000 - x, r["y_mm"] / 1000 - y))
            if d < best_d:
                best, best_d = o, d
        if best is None or best["id"] in taken:
            out.phantoms.append(r)
        else:
            taken.add(best["id"])
            out.matched.append((r, best))
    for o in truth["objects"]:
        if _crossed(o, truth, t0_s, t1_s) and o["id"] not in taken:
            out.missed.append(o)
    return out


def _crossed(o: dict[str, Any], truth: dict[str, Any], t0_s: float, t1_s: float) -> bool:
    """Whether the object's centre crossed |x| < CENTRE_X_M wholly within the run."""
    b = truth["belt"]
    t_in = o["t_enter_s"] + (-CENTRE_X_M - b["spawn_x_m"]) / b["speed_m_s"]
    t_out = o["t_enter_s"] + (CENTRE_X_M - b["spawn_x_m"]) / b["speed_m_s"]
    return t_in >= t0_s and t_out <= t1_s
