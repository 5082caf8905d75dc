"""What a per-class dimension model would change: offline, on why_tools' cell figures.

    python benchmarks/dims_model.py --work DIR

Reads the cell figures ``benchmarks/why_tools.py --work DIR`` kept (the taught
examples' dimensions per class, and per test track its measured dimensions and the
SVMs that were positive) and replays the dimension check on the tracks where exactly
one SVM was positive, with two models:

- **today**: within 15 mm + 5 % of one taught example on every axis;
- **family range**: the class's examples grouped into poses (single linkage: two
  examples are one pose when every axis differs by less than ``--link`` relative),
  each pose's per-axis range [min, max] widened at each end by (max - min) / (n - 1)
  (the unbiased estimate of a uniform range from n draws: the taught examples of a
  family do not reach its ends) and by the measurement tolerance ``--abs-mm`` +
  ``--rel`` x size; accepted within the widened range of one pose on every axis.

Prints, per model, taught tracks accepted as their class (right) and never-taught
tracks accepted as a taught class (wrong). Development cells only (the why_tools
figures are of development cells and seeds).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tofcell.app.coverage import poses

UNTAUGHT = ("pipe", "bowl", "t_bar", "tray", "clamp")


def family_accepts(
    ex: NDArray[np.float64], d: NDArray[np.float64], link: float, abs_m: float, rel: float
) -> bool:
    for g in poses(ex, link):
        lo, hi = g.min(axis=0), g.max(axis=0)
        gap = (hi - lo) / max(g.shape[0] - 1, 1)
        tol = abs_m + rel * hi
        if np.all(d >= lo - gap - tol) and np.all(d <= hi + gap + tol):
            return True
    return False


def today_accepts(ex: NDArray[np.float64], d: NDArray[np.float64]) -> bool:
    tol = 0.015 + 0.05 * ex
    return bool(np.any(np.all(np.abs(ex - d) <= tol, axis=1)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--link", type=float, default=0.35)
    ap.add_argument("--abs-mm", type=float, default=5.0)
    ap.add_argument("--rel", type=float, default=0.02)
    a = ap.parse_args()
    units: list[dict[str, Any]] = [
        json.loads(p.read_text()) for p in sorted(a.work.glob("why-*.json"))
    ]
    units = [u for u in units if "examples_m" in u]
    counts = {m: {"right": 0, "taught": 0, "wrong": 0, "novel": 0} for m in ("today", "family")}
    refused: list[str] = []
    let_in: list[str] = []
    for u in units:
        ex = {k: np.asarray(v) for k, v in u["examples_m"].items()}
        for r in u["rows"]:
            pos = r.get("svm_positive")
            if not pos or len(pos) != 1 or "dims_m" not in r:
                continue
            d = np.asarray(r["dims_m"])
            novel = r["class"] in UNTAUGHT
            if not novel and pos[0] != r["class"]:
                continue
            e = ex[pos[0]]
            for m, ok in (
                ("today", today_accepts(e, d)),
                ("family", family_accepts(e, d, a.link, a.abs_mm / 1000, a.rel)),
            ):
                c = counts[m]
                if novel:
                    c["novel"] += 1
                    c["wrong"] += ok
                    if ok:
                        let_in.append(f"{m}: cell {u['cell']} {r['class']} as {pos[0]}")
                else:
                    c["taught"] += 1
                    c["right"] += ok
                    if m == "family" and not ok:
                        refused.append(f"cell {u['cell']} {r['class']} {r['pose']}")
    print(
        f"{len(units)} cells from {a.work}; family range: link {a.link}, measurement "
        f"tolerance {a.abs_mm} mm + {a.rel:.0%}"
    )
    print(
        "| dimension model | taught, right SVM alone: accepted | never-taught, one SVM: accepted |"
    )
    print("|---|---|---|")
    for m, c in counts.items():
        print(f"| {m} | {c['right']} / {c['taught']} | {c['wrong']} / {c['novel']} |")
    if refused:
        print("family range refused: " + "; ".join(refused))
    if let_in:
        print("never-taught accepted: " + "; ".join(let_in))


if __name__ == "__main__":
    main()
