"""Fleet throughput: our vectorized fleet gridworld against POGEMA 1.4.0, in one run.

Each case steps uniformly random actions with observations computed every step (the square
window of radius 5, POGEMA's default ``obs_radius``), in the lifelong setting (a new goal on
arrival) with colliding moves blocked, which is POGEMA's ``on_target="restart"`` and
``collision_system="block_both"``:

- K = 100 on a 64 x 64 random map (density 0.3) and K = 1,000 on 128 x 128 (density 0.3):
  ours on ``random-64-64-30`` / ``random-128-128-30`` (the largest connected region of a
  seeded draw), POGEMA on its own draw of the same size and density;
- K = 100 and 1,000 on the warehouse map ``warehouse-10-20-10-2-1`` (61 x 129, 3,869 free
  cells), given to POGEMA as its ``map`` string.

Ours is measured at B = 1 (one environment per step call, as POGEMA) and batched (B
environments per call, ``--batch-100`` / ``--batch-1000``); agent-steps/s = env steps/s x K.
Each case runs ``--rounds`` interleaved rounds (ours, then POGEMA, so that both see the same
load); a round's number is the median over ``--repeats`` timed blocks, the table's the median
over the rounds.

POGEMA pins ``gymnasium==0.28.1`` and ``numpy<=1.26.4``, which shieldkit's own requirements
exclude, so it runs in its own environment as a subprocess: ``python3 -m venv /tmp/pogema &&
/tmp/pogema/bin/pip install pogema==1.4.0``, then ``--pogema-python /tmp/pogema/bin/python``
(default: that path, else this interpreter). When it cannot import ``pogema`` the POGEMA
columns say "not installed" and the rest still runs.

Run: ``.venv/bin/python benchmarks/bench_fleet.py [--repeats 5] [--json FILE]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from shieldkit.envs import make
from shieldkit.envs.maps import load_map

POGEMA_SCRIPT = r"""
import json, sys, time, warnings
warnings.filterwarnings("ignore")
import numpy as np
from pogema import GridConfig, pogema_v0
spec = json.loads(sys.argv[1])
kw = dict(num_agents=spec["agents"], obs_radius=spec["radius"], seed=0, on_target="restart",
          collision_system="block_both", max_episode_steps=10**9)
if spec.get("map_file"):
    kw["map"] = open(spec["map_file"]).read()
else:
    kw.update(size=spec["size"], density=spec["density"])
env = pogema_v0(grid_config=GridConfig(**kw))
env.reset(seed=0)
rng = np.random.default_rng(0)
steps, k = spec["steps"], spec["agents"]
acts = rng.integers(0, 5, (steps, k)).tolist()
for t in range(min(3, steps)):
    env.step(acts[t])
rates = []
for _ in range(spec["repeats"]):
    start = time.perf_counter()
    for t in range(steps):
        env.step(acts[t])
    rates.append(steps / (time.perf_counter() - start))
rates.sort()
print(json.dumps([rates[len(rates) // 2], rates[0], rates[-1]]))
"""


class Case(NamedTuple):
    """One benchmark case."""

    label: str
    """How the table names it."""
    layout: str
    """Our map name (``load_map``)."""
    agents: int
    """K."""
    batch: int
    """B for our batched measurement."""
    pogema: dict[str, object]
    """The map part of POGEMA's ``GridConfig`` (``size`` and ``density``, or ``map_file``)."""


def _fmt(x: float | None) -> str:
    return "not installed" if x is None else f"{x:,.0f}"


class Result(NamedTuple):
    """The measured rates of one case (env steps/s; agent-steps/s = that x K)."""

    case: str
    """The case's label."""
    agents: int
    """K."""
    batch: int
    """B of the batched measurement."""
    ours: float
    """Our env steps/s at B = 1."""
    ours_batched: float
    """Our env steps/s at B = ``batch`` (environments stepped per second)."""
    pogema: float | None
    """POGEMA's env steps/s, None when it is not installed."""

    def line(self) -> str:
        """One row of the printed table, in agent-steps/s."""
        k = self.agents
        text = (
            f"{self.case:<20} K={k:<5} ours B=1 {_fmt(self.ours * k)}, B={self.batch} "
            f"{_fmt(self.ours_batched * k)}; POGEMA {_fmt(None if self.pogema is None else self.pogema * k)}"
        )
        if self.pogema is not None:
            text += f"  ratio B=1 {self.ours / self.pogema:.1f}x, B={self.batch} {self.ours_batched / self.pogema:.1f}x"
        return text + "  (agent-steps/s)"

    def as_json(self) -> dict[str, object]:
        """The rates in env steps/s and agent-steps/s."""
        k = self.agents
        pog = self.pogema
        return {
            "case": self.case,
            "agents": k,
            "batch": self.batch,
            "ours_env_steps_s": self.ours,
            "ours_agent_steps_s": self.ours * k,
            "ours_batched_env_steps_s": self.ours_batched,
            "ours_batched_agent_steps_s": self.ours_batched * k,
            "pogema_env_steps_s": pog,
            "pogema_agent_steps_s": None if pog is None else pog * k,
        }


def ours_rate(layout: str, agents: int, batch: int, steps: int, repeats: int, radius: int) -> float:
    """Median env steps/s of ``make("fleet")`` with random actions (window observations)."""
    env = make(
        "fleet",
        layout=layout,
        agents=agents,
        num_envs=batch,
        seed=0,
        on_goal="restart",
        collision="block",
        obs="window",
        obs_radius=radius,
        horizon=10**9,
    )
    return batch * median_step_rate(env, batch, agents, steps, repeats)


def median_step_rate(env: Any, batch: int, agents: int, steps: int, repeats: int) -> float:
    """Median ``env.step`` calls per second over ``repeats`` blocks of ``steps`` calls, with
    16 fixed random joint actions ``[batch, agents]`` cycled, after a reset and 3 warm-up
    steps (``fleet_ab.py`` times the old and the new step the same way)."""
    env.reset(seed=0)
    acts = np.random.default_rng(0).integers(0, 5, (16, batch, agents))
    for t in range(3):
        env.step(acts[t])
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        for t in range(steps):
            env.step(acts[t % 16])
        rates.append(steps / (time.perf_counter() - start))
    return statistics.median(rates)


def pogema_rate(
    python: str, spec: dict[str, object], steps: int, repeats: int, radius: int
) -> float | None:
    """Median env steps/s of POGEMA in ``python``; None when it is not installed there."""
    args = {**spec, "steps": steps, "repeats": repeats, "radius": radius}
    try:
        out = subprocess.run(
            [python, "-c", POGEMA_SCRIPT, json.dumps(args)],
            capture_output=True,
            text=True,
            timeout=1800,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0:
        if "No module named 'pogema'" not in out.stderr:
            print(f"  pogema failed: {out.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
        return None
    return float(json.loads(out.stdout.strip().splitlines()[-1])[0])


def main() -> int:
    default_py = "/tmp/pogema/bin/python"
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--radius", type=int, default=5)
    parser.add_argument("--batch-100", type=int, default=16)
    parser.add_argument("--batch-1000", type=int, default=4)
    parser.add_argument(
        "--pogema-python", default=default_py if Path(default_py).exists() else sys.executable
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    warehouse = load_map("warehouse-10-20-10-2-1")
    with tempfile.TemporaryDirectory() as tmp:
        map_file = Path(tmp) / "warehouse.txt"
        map_file.write_text(warehouse.to_text())
        cases = [
            Case("random 64x64 d0.3", "random-64-64-30", 100, args.batch_100, {"size": 64, "density": 0.3}),
            Case("random 128x128 d0.3", "random-128-128-30", 1000, args.batch_1000, {"size": 128, "density": 0.3}),
            Case("warehouse 61x129", warehouse.name, 100, args.batch_100, {"map_file": str(map_file)}),
            Case("warehouse 61x129", warehouse.name, 1000, args.batch_1000, {"map_file": str(map_file)}),
        ]  # fmt: skip
        rows: list[Result] = []
        for case in cases:
            steps = 200 if case.agents <= 100 else 40
            rounds: list[tuple[float, float, float | None]] = []
            # Interleaved rounds (ours, then POGEMA), so that both see the same load.
            for _ in range(args.rounds):
                ours1 = ours_rate(case.layout, case.agents, 1, steps, args.repeats, args.radius)
                oursb = ours_rate(
                    case.layout,
                    case.agents,
                    case.batch,
                    max(steps // 4, 10),
                    args.repeats,
                    args.radius,
                )
                pog = pogema_rate(
                    args.pogema_python,
                    {**case.pogema, "agents": case.agents},
                    steps // 2,
                    args.repeats,
                    args.radius,
                )
                rounds.append((ours1, oursb, pog))
            pogs = [r[2] for r in rounds if r[2] is not None]
            rows.append(
                Result(
                    case.label,
                    case.agents,
                    case.batch,
                    statistics.median(r[0] for r in rounds),
                    statistics.median(r[1] for r in rounds),
                    statistics.median(pogs) if len(pogs) == len(rounds) else None,
                )
            )
            print(rows[-1].line(), flush=True)
    print(
        f"\n{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"load {os.getloadavg()[0]:.1f}; medians over {args.rounds} interleaved rounds of "
        f"medians of {args.repeats} blocks; POGEMA from {args.pogema_python}"
    )
    if args.json:
        args.json.write_text(json.dumps([r.as_json() for r in rows], indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
