"""Held-out tools figures of two decisions side by side, from the cells'
``robustness.py --work`` figures (no run, no training: the JSON files).

    python benchmarks/before_after.py --before DIR[,DIR] --after DIR [--widths 640,320]

``--before``: work folders of a run of the earlier code (the first folder holding a
cell's JSON wins); its figures per feature set are its ``by_set`` (each set taught and
tested on the same tracks). ``--after``: the work folder of today's code (its default
set). Per width, a table of every cell in either: the earlier laplacian and profile
figures and today's, taught named right / never-taught unknown / round shapes as box,
and the extra results; then the totals. Held-out cells only are figures of merit: the
tracks of the two runs are the same files (``cell_tracks``), so the columns differ by
the decision alone.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from robustness import SET_CHOICES


def load(folders: list[Path], width: int) -> dict[int, dict[str, Any]]:
    out: dict[int, dict[str, Any]] = {}
    for d in folders:
        for p in sorted(d.glob(f"cell-*-{width}.json")):
            u = json.loads(p.read_text())
            out.setdefault(int(u["cell"]), u)
    return out


def figures(v: dict[str, Any] | None, cell: dict[str, Any]) -> tuple[int, ...] | None:
    """(right, taught, unknown, untaught, round as box, round) of one set's figures
    ``v`` in a cell's tools figures ``cell``; a refused teaching: every test object of
    the cell wrong (as ``robustness.tools_totals`` counts it); None: not run."""
    if v is None:
        return None
    missed = cell.get("test_missed", 0)
    if "right" not in v:
        taught = cell.get("test_taught_tracks", 0) + missed
        return (0, taught, 0, cell.get("test_untaught_tracks", 0), 0, 0)
    return (
        v["right"],
        v["taught_tracks"] + missed,
        v["unknown"],
        v["untaught_tracks"],
        v["round_box"],
        v["round_tracks"],
    )


def extra(u: dict[str, Any]) -> int:
    """A cell's extra results in its tools run (0 without one)."""
    return int((u.get("tools") or {}).get("test_extra", 0))


def cell_text(f: tuple[int, ...] | None, refused: bool = False) -> str:
    if f is None:
        return "-"
    return ("refused: " if refused else "") + f"{f[0]}/{f[1]} / {f[2]}/{f[3]} / {f[4]}"


def total_text(fs: list[tuple[int, ...]]) -> str:
    if not fs:
        return "-"
    s = [sum(f[i] for f in fs) for i in range(6)]
    return (
        f"**{s[0]}/{s[1]} ({100 * s[0] / max(s[1], 1):.1f} %)** / "
        f"**{s[2]}/{s[3]} ({100 * s[2] / max(s[3], 1):.1f} %)** / {s[4]}/{s[5]}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", required=True, help="work folders of the earlier run, comma")
    ap.add_argument("--after", type=Path, required=True)
    ap.add_argument("--widths", default="640,320")
    a = ap.parse_args()
    before_dirs = [Path(x) for x in a.before.split(",")]
    for w in (int(x) for x in a.widths.split(",")):
        before, after = load(before_dirs, w), load([a.after], w)
        cells = sorted(set(before) | set(after))
        if not cells:
            continue
        names = list(SET_CHOICES)
        print(f"\n{w}x{w * 3 // 4}: right / unknown / round as box per cell")
        print(
            "| cell | "
            + " | ".join(f"before: {n}" for n in names)
            + " | after (default) | extra before | extra after |"
        )
        print("|---" * (len(names) + 4) + "|")
        tot: dict[str, list[tuple[int, ...]]] = {n: [] for n in [*names, "after", "both"]}
        for c in cells:
            b, af = before.get(c, {}).get("tools"), after.get(c, {}).get("tools")
            row = [str(c)]
            for n in names:
                v = (b or {}).get("by_set", {}).get(n)
                f = figures(v, b or {})
                row.append(cell_text(f, v is not None and "right" not in v))
                if f is not None and af is not None:
                    tot[n].append(f)
            fa = figures(af, af or {})
            row.append(cell_text(fa, af is not None and "right" not in af))
            if fa is not None:
                tot["after"].append(fa)
                if b is not None:
                    tot["both"].append(fa)
            row.append("-" if b is None else str(b.get("test_extra", 0)))
            row.append("-" if af is None else str(af.get("test_extra", 0)))
            print("| " + " | ".join(row) + " |")
        n_both = sum(1 for c in cells if c in before and c in after)
        print(
            f"| total ({len(tot['after'])} cells after; before: the {n_both} cells in both) | "
            + " | ".join(total_text(tot[n]) for n in names)
            + f" | {total_text(tot['after'])} | "
            + f"{sum(extra(before[c]) for c in before if c in after)} | "
            + f"{sum(extra(u) for u in after.values())} |"
        )
        if len(tot["both"]) < len(tot["after"]):
            print(
                f"| after, on the {n_both} cells in both | "
                + " | ".join("" for _ in names)
                + f" | {total_text(tot['both'])} | | "
                + f"{sum(extra(after[c]) for c in after if c in before)} |"
            )


if __name__ == "__main__":
    main()
