"""Time of the compositional check of a learned local shield (128-128 hidden layers).

Maps: ISR (43 floor cells) and a generated warehouse-shaped map (rows of shelf blocks with
one-cell aisles, open areas at the sides; ``warehouse_layout``). The check's cost does not
depend on K: it reads the map and the shield only. Each case runs ``--repeats`` times and the
median is reported, with the peak resident memory of the process.

    python benchmarks/bench_compositional.py [--repeats 3] [--features frozen] [--skip-warehouse]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

from shieldkit.envs.gridworld import Layout, load_layout
from shieldkit.envs.local_view import ViewSpec
from shieldkit.local_shield import LearnedLocalShield
from shieldkit.verify.compositional import verify_compositional


def warehouse_layout(
    blocks_down: int = 19, blocks_across: int = 10, shelf: int = 10, side: int = 10
) -> Layout:
    """Shelf blocks 2 rows x ``shelf`` columns separated by one-cell aisles, with open areas of
    ``side`` columns left and right; one goal digit (the check ignores goals)."""
    height = 3 * blocks_down + 1
    width = 2 * side + blocks_across * (shelf + 1) + 1
    rows = []
    for r in range(height):
        line = []
        for c in range(width):
            inner = c - side
            shelf_col = side <= c < width - side and inner % (shelf + 1) != 0
            line.append("#" if r % 3 != 0 and shelf_col else ".")
        rows.append("".join(line))
    rows[0] = "0" + rows[0][1:]
    return Layout.parse("\n".join(rows), "warehouse")


def run(layout: Layout, spec: ViewSpec, freeze: bool, repeats: int) -> None:
    """Check a random 128-128 local shield ``repeats`` times; print the median."""
    shield = LearnedLocalShield(spec, (128, 128), seed=0, freeze_on_goal=freeze)
    times = []
    result = None
    for _ in range(repeats):
        start = time.perf_counter()
        result = verify_compositional(shield, layout, max_listed=100)
        times.append(time.perf_counter() - start)
    assert result is not None
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(
        f"{layout.name:10s} features={','.join(spec.features) or 'none':16s} "
        f"floor={result.floor_cells:5d} classes={result.classes:4d} "
        f"views={result.views_evaluated:10,d} pairs={result.pairs:6,d} "
        f"triples={result.triples:5,d} median={statistics.median(times):8.2f} s "
        f"(runs {', '.join(f'{t:.1f}' for t in times)}; plan {result.extra['plan_seconds']:.1f} "
        f"s, join {result.extra['join_seconds']:.1f} s) peak RSS {rss:.2f} GiB "
        f"violations={len(result.patterns):,}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--features", default="frozen", help="comma-separated view features")
    parser.add_argument("--skip-warehouse", action="store_true")
    args = parser.parse_args()
    feats = tuple(f for f in args.features.split(",") if f)
    spec = ViewSpec(feats)
    freeze = "frozen" in feats
    run(load_layout("isr"), spec, freeze, args.repeats)
    if not args.skip_warehouse:
        run(warehouse_layout(), spec, freeze, max(1, args.repeats // 3))


if __name__ == "__main__":
    main()
