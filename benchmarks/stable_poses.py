"""Does the teaching coverage's pose grouping part the simulator's stable poses?

    python benchmarks/stable_poses.py [--members 12] [--link 0.2] [--abs-mm 5]

For every tool shape of the simulator (``hw/sim/shapes.py``): its stable poses with
distinct extents (a plate flat or flipped is one pose to the dimensions), the
smallest relative difference between two of them at the nominal size (the largest
per-axis difference, as :func:`tofcell.app.coverage.poses` compares), and the groups
:func:`~tofcell.app.coverage.poses` makes of ``--members`` family members (sizes
+-15 %) in each of those poses (``--link`` and ``--abs-mm``: ``teach.pose_link`` and
``teach.pose_tolerance_m``): how many groups, and whether each holds one pose
only. Geometry only (the true extents, no camera): what the grouping does with a
perfect measurement.
"""

from __future__ import annotations

import argparse

import numpy as np

from tofcell.app.coverage import pose_groups
from tofcell.hw.sim.scenario import ObjectSpec, place
from tofcell.hw.sim.shapes import TOOL_SHAPES


def extents(kind: str, pose: str, variant: int) -> tuple[float, float, float]:
    """(length, width, height) m as the pipeline reports them: footprint long side
    first."""
    s = place(ObjectSpec(kind=kind, pose=pose, variant=variant), 0).size_m
    a, b = sorted(s[:2], reverse=True)
    return (a, b, s[2])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--members", type=int, default=12)
    ap.add_argument("--link", type=float, default=0.2)
    ap.add_argument("--abs-mm", type=float, default=5.0)
    a = ap.parse_args()
    print(
        f"| shape | stable poses | distinct extents | smallest difference (nominal) | "
        f"groups of {a.members} members per pose | groups mixing poses |"
    )
    print("|---|---|---|---|---|---|")
    for kind, shape in TOOL_SHAPES.items():
        nominal: dict[tuple[float, ...], list[str]] = {}
        for p in shape.poses:
            nominal.setdefault(tuple(round(v, 4) for v in extents(kind, p, -1)), []).append(p)
        distinct = [ps[0] for ps in nominal.values()]
        keys = [np.array(k) for k in nominal]
        diffs = [
            float(np.max(np.abs(x - y) / np.minimum(x, y)))
            for i, x in enumerate(keys)
            for y in keys[i + 1 :]
        ]
        rows = [(p, extents(kind, p, v)) for p in distinct for v in range(a.members)]
        groups = pose_groups(np.array([r[1] for r in rows]), a.link, a.abs_mm / 1000)
        mixed = sum(len({rows[i][0] for i in g}) > 1 for g in groups)
        smallest = f"{100 * min(diffs):.0f} %" if diffs else "-"
        names = " / ".join("=".join(ps) for ps in nominal.values())
        print(
            f"| {kind} | {len(shape.poses)} | {len(distinct)} ({names}) | {smallest} | "
            f"{len(groups)} | {mixed} |"
        )


if __name__ == "__main__":
    main()
