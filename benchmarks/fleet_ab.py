"""The fleet step against an older commit's, in one process: same outputs, and the speed-up.

The older ``envs/fleet.py`` and ``envs/views.py`` (``--rev``, default ``d74ebf1``, the branch
point of the fast paths) are read with ``git show`` into a temporary package and imported next
to the current ones (both use today's ``local_view``, ``maps``, ``base``). Then:

- ``--check``: every case of ``tests/envs/test_fleet_golden.py``'s matrix (both goal rules, both
  collision rules, both observations, B = 1 and 4, K = 2, 100, 1,000) stepped ``--steps`` times
  by both, every returned array compared byte for byte (the rows of ``final_obs`` of a step that
  terminated on a collision under ``obs="local"`` excepted: the old code raised there);
- ``--wide``: the same comparison over 25 steps of 512 more cases: K = 1, 3 (open 3 x 4), 9
  (``random-12-12-25``) and 300 (warehouse), B = 1 and 3, window radii 0, 2 and 5, rewards with
  signed zeros, every term and no term, horizon 7;
- ``--golden``: the old code's digests of that test, to paste into its ``GOLDEN``;
- ``--time``: env steps/s of both at B = 1 (warehouse and random 64x64 at K = 100; warehouse at
  K = 1,000), window observations, lifelong goals, blocked collisions (``bench_fleet.py``'s
  setting), in ``--rounds`` interleaved rounds.

Run from the repository root: ``.venv/bin/python benchmarks/fleet_ab.py --check --time``
"""

from __future__ import annotations

import argparse
import importlib
import itertools
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.bench_fleet import median_step_rate  # noqa: E402
from shieldkit.envs.fleet import FleetConfig, FleetVecEnv  # noqa: E402
from shieldkit.envs.maps import GridMap, load_map  # noqa: E402
from tests.envs.test_fleet_golden import CASES, HORIZON, case_digest, case_grid  # noqa: E402


def load_old(rev: str, where: Path) -> Any:
    """The FleetVecEnv class of ``rev``, as module ``oldfleet.fleet`` under ``where``."""
    pkg = where / "oldfleet"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for name in ("fleet", "views"):
        text = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"{rev}:envs/{name}.py"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        (pkg / f"{name}.py").write_text(text.replace("shieldkit.envs.views", "oldfleet.views"))
    sys.path.insert(0, str(where))
    cls: Any = importlib.import_module("oldfleet.fleet").FleetVecEnv

    class Old(cls):  # type: ignore[misc, valid-type]
        """The old env, whose local view is built row by row under terminate, and left zero
        on a row where two agents share a cell (the old builder raised there)."""

        def _observe(self, rows: np.ndarray) -> np.ndarray:
            if self.config.obs != "local" or self.config.collision != "terminate":
                out: np.ndarray = super()._observe(rows)
                return out
            k = self.num_agents
            res = np.zeros((len(rows), k, self.obs_dim), dtype=np.uint8)
            for i, r in enumerate(np.asarray(rows).tolist()):
                if len(np.unique(self._cells[r])) == k:
                    res[i] = super()._observe(np.array([r]))[0]
            return res

    return Old


def _maker(cls: Any) -> Any:
    def make_env(grid: GridMap, k: int, b: int, seed: int, config: FleetConfig) -> Any:
        return cls(grid, k, num_envs=b, seed=seed, config=config)

    return make_env


def _same_run(old: Any, grid: GridMap, k: int, b: int, config: FleetConfig, steps: int) -> bool:
    """Step the old and the new env alike; True when every returned array is byte-identical
    (the rows of ``final_obs`` of a step that terminated on a collision under ``obs="local"``
    excepted: the old code raised there)."""
    envs = [cls(grid, k, num_envs=b, seed=3, config=config) for cls in (old, FleetVecEnv)]
    firsts = [e.reset(seed=3)[0] for e in envs]
    same = firsts[0].tobytes() == firsts[1].tobytes()
    rng = np.random.default_rng(5)
    for _ in range(steps):
        acts = rng.integers(0, 5, (b, k))
        outs = [e.step(acts) for e in envs]
        for a, n in zip(outs[0][:4], outs[1][:4]):
            same &= a.dtype == n.dtype and a.shape == n.shape and a.tobytes() == n.tobytes()
        ia, ib = outs[0][4], outs[1][4]
        same &= sorted(ia) == sorted(ib)
        for key in ia:
            a, n = ia[key], ib[key]
            if key == "final_obs" and config.obs == "local" and config.collision == "terminate":
                keep = ~(outs[0][2] & ia["unsafe"])
                a, n = a[keep], n[keep]
            same &= a.dtype == n.dtype and a.shape == n.shape and a.tobytes() == n.tobytes()
        same &= np.array_equal(envs[0].positions, envs[1].positions)
        same &= np.array_equal(envs[0].goals, envs[1].goals)
    return bool(same)


def check(old: Any, steps: int) -> int:
    """Step both over every case of the golden test; the number that differ (each printed)."""
    bad = 0
    for on_goal, collision, obs, b, k in CASES:
        config = FleetConfig(on_goal=on_goal, collision=collision, obs=obs, horizon=HORIZON)
        if not _same_run(old, case_grid(k), k, b, config, steps):
            bad += 1
            print(f"DIFFERENT: {on_goal}/{collision}/{obs}/B{b}/K{k}")
    print(f"{len(CASES) - bad} of {len(CASES)} cases byte-identical over {steps} steps")
    return bad


REWARDS: list[dict[str, float]] = [
    {},
    {"step_reward": -0.0, "wall_penalty": 0.0},
    {"step_reward": -0.01, "wall_penalty": -0.1, "goal_reward": 0.5, "collision_penalty": -0.25},
    {"wall_penalty": -0.0, "collision_penalty": 0.0, "goal_reward": 0.0},
]
"""``--wide``'s reward settings: the defaults, signed zeros, every term, no term."""


def wide(old: Any, steps: int) -> int:
    """Also K = 1, 3, 9, 300, B = 1 and 3, radii 0, 2, 5 and ``REWARDS``, horizon 7."""
    grids = {
        1: GridMap("open-3x4", np.zeros((3, 4), dtype=bool)),
        3: GridMap("open-3x4", np.zeros((3, 4), dtype=bool)),
        9: load_map("random-12-12-25"),
        300: load_map("warehouse-10-20-10-2-1"),
    }
    bad = total = 0
    for k, grid in grids.items():
        for on_goal, collision, obs, b, radius, rewards in itertools.product(
            ("freeze", "restart"), ("block", "terminate"), ("window", "local"), (1, 3),
            (0, 2, 5), REWARDS,
        ):  # fmt: skip
            if obs == "local" and radius != 5:
                continue
            config = FleetConfig(
                on_goal=on_goal, collision=collision, obs=obs, obs_radius=radius, horizon=7,
                **rewards,  # type: ignore[arg-type]
            )  # fmt: skip
            total += 1
            if not _same_run(old, grid, k, b, config, steps):
                bad += 1
                print(f"DIFFERENT: K{k} {on_goal}/{collision}/{obs}/B{b}/r{radius} {rewards}")
    print(f"{total - bad} of {total} wide cases byte-identical over {steps} steps")
    return bad


def _rate(cls: Any, grid: GridMap, k: int, steps: int, repeats: int) -> float:
    config = FleetConfig(on_goal="restart", collision="block", obs="window", horizon=10**9)
    env = cls(grid, k, num_envs=1, seed=0, config=config)
    return median_step_rate(env, 1, k, steps, repeats)


def timing(old: Any, rounds: int, repeats: int) -> None:
    """Interleaved rounds of old and new env steps/s at B = 1, printed per case."""
    for layout, k in (
        ("warehouse-10-20-10-2-1", 100),
        ("random-64-64-30", 100),
        ("warehouse-10-20-10-2-1", 1000),
    ):
        grid = load_map(layout)
        steps = 400 if k <= 100 else 60
        pairs = [
            (_rate(old, grid, k, steps, repeats), _rate(FleetVecEnv, grid, k, steps, repeats))
            for _ in range(rounds)
        ]
        o = statistics.median(p[0] for p in pairs)
        n = statistics.median(p[1] for p in pairs)
        ratios = sorted(p[1] / p[0] for p in pairs)
        print(
            f"{layout} K={k}: old {o * k:,.0f}, new {n * k:,.0f} agent-steps/s "
            f"({n / o:.2f}x; rounds {ratios[0]:.2f}-{ratios[-1]:.2f}); new {1e6 / n:.0f} us/step"
        )  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rev", default="d74ebf1")
    parser.add_argument("--check", action="store_true")
    parser.add_argument("--wide", action="store_true")
    parser.add_argument("--golden", action="store_true")
    parser.add_argument("--time", action="store_true")
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        old = load_old(args.rev, Path(tmp))
        status = 0
        if args.golden:
            for case in CASES:
                key = "{}/{}/{}/B{}/K{}".format(*case)
                print(f'    "{key}": "{case_digest(_maker(old), *case)}",')
        if args.check:
            status = 1 if check(old, args.steps) else 0
        if args.wide:
            status = 1 if wide(old, min(args.steps, 25)) or status else 0
        if args.time:
            timing(old, args.rounds, args.repeats)
    return status


if __name__ == "__main__":
    raise SystemExit(main())
