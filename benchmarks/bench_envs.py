"""Environment throughput: our vectorized Overcooked and gridworld against the reference.

Issue 2's speed targets on 2 cores: Overcooked >= 1,000,000 env steps/s with observations
(B = 4096), gridworld >= 5,000,000. One run measures, with uniformly random joint actions:

- our Overcooked (``make("overcooked")``, observations returned every step) at B = 1024 and
  4096, and a breakdown of one B = 4096 step into parts;
- the reference ``overcooked-ai`` (``get_state_transition`` + ``lossless_state_encoding`` for
  both players, one environment), run as a subprocess with ``--ref-python`` (default: the
  throw-away venv ``/tmp/ocref``); "not installed" when it cannot be imported;
- our PettingZoo view (``parallel_env``) stepped in a Python loop, for gridworld and Overcooked;
- our vectorized gridworld (``make("gridworld", layout="isr", agents=2, num_envs=4096)``).

Every number is the median over ``--repeats`` timed blocks. Run:
``.venv/bin/python benchmarks/bench_envs.py [--repeats 7] [--ref-python /tmp/ocref/bin/python]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np

from shieldkit.envs import make, parallel_env
from shieldkit.envs.base import check_actions

REFERENCE_SCRIPT = r"""
import json, sys, time, warnings
warnings.filterwarnings("ignore")
import numpy as np
from overcooked_ai_py.mdp.actions import Action
from overcooked_ai_py.mdp.overcooked_mdp import OvercookedGridworld
layout, steps, repeats = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
mdp = OvercookedGridworld.from_layout_name(layout)
rng = np.random.default_rng(0)
acts = [[Action.INDEX_TO_ACTION[a] for a in pair] for pair in rng.integers(0, 6, (steps, 2))]
rates = {"transition": [], "lossless": []}
for _ in range(repeats):
    for key in rates:
        state = mdp.get_standard_start_state()
        start = time.perf_counter()
        for t in range(steps):
            state, _ = mdp.get_state_transition(state, acts[t])
            if key == "lossless":
                mdp.lossless_state_encoding(state, horizon=500)
        rates[key].append(steps / (time.perf_counter() - start))
print(json.dumps({k: [sorted(v)[len(v) // 2], min(v), max(v)] for k, v in rates.items()}))
"""


class Rate(NamedTuple):
    """Steps per second over the repeats: the median and the slowest / fastest repeat."""

    median: float
    low: float
    high: float


def median_rate(run: Callable[[], int], repeats: int, warmup: int = 1) -> Rate:
    """``steps / seconds`` over ``repeats`` calls of ``run`` (which returns steps)."""
    for _ in range(warmup):
        run()
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        steps = run()
        rates.append(steps / (time.perf_counter() - start))
    return Rate(statistics.median(rates), min(rates), max(rates))


def vec_env_rate(env_id: str, layout: str, batch: int, steps: int, repeats: int) -> Rate:
    """Env steps per second of ``make(env_id)`` at ``batch`` with random joint actions."""
    env = make(env_id, layout=layout, agents=2, num_envs=batch, seed=0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = rng.integers(0, env.num_actions, (16, batch, 2))

    def run() -> int:
        for t in range(steps):
            env.step(acts[t % 16])
        return steps * batch

    return median_rate(run, repeats)


def overcooked_parts(batch: int, steps: int, repeats: int) -> list[tuple[str, float]]:
    """Microseconds per B-step of the parts of one Overcooked step (cramped_room)."""
    env = make("overcooked", layout="cramped_room", agents=2, num_envs=batch, seed=0)
    rng = np.random.default_rng(0)
    random_acts = rng.integers(0, 6, (16, batch, 2))
    move_acts = rng.integers(0, 5, (16, batch, 2))
    stay = np.full((batch, 2), 4)
    buf = np.zeros((batch, 2, env.obs_dim), np.uint8)

    def per_step(fn: Callable[[int], object]) -> float:
        def run() -> int:
            for t in range(steps):
                fn(t)
            return steps

        return 1e6 / median_rate(run, repeats).median

    check = per_step(lambda t: check_actions(random_acts[t % 16], batch, 2, 6))
    copy = per_step(lambda t: buf.copy())
    env.reset()
    all_stay = per_step(lambda t: env.step(stay))
    env.reset()
    moves = per_step(lambda t: env.step(move_acts[t % 16]))
    env.reset()
    full = per_step(lambda t: env.step(random_acts[t % 16]))
    return [
        ("check_actions", check),
        ("copy of the returned obs buffer", copy),
        ("step, all stay (no obs record changes)", all_stay),
        ("step, random moves, no interact", moves),
        ("step, random actions (1/6 interact)", full),
        ("  => fixed cost per step, excl. copy and check", all_stay - copy - check),
        ("  => moving chefs and their obs records", moves - all_stay),
        ("  => interacts (counters, dispensers, pots, serving)", full - moves),
    ]


def pettingzoo_rate(env_id: str, layout: str, steps: int, repeats: int) -> Rate:
    """Env steps per second of ``parallel_env`` in a plain Python loop (one environment)."""
    env = parallel_env(env_id, layout=layout, agents=2, seed=0)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    n_act = env.action_space(env.possible_agents[0]).n

    def run() -> int:
        for _ in range(steps):
            if not env.agents:
                env.reset()
            env.step({a: int(rng.integers(n_act)) for a in env.agents})
        return steps

    return median_rate(run, repeats)


def reference_rates(python: str, steps: int, repeats: int) -> dict[str, Rate] | str:
    """The reference's steps/s (``transition`` and ``lossless``) or why it could not run."""
    if not Path(python).exists():
        return f"not installed ({python} missing)"
    try:
        out = subprocess.run(
            [python, "-c", REFERENCE_SCRIPT, "cramped_room", str(steps), str(repeats)],
            capture_output=True,
            text=True,
            timeout=600,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"not installed ({exc})"
    if out.returncode != 0:
        last = (out.stderr.strip().splitlines() or ["?"])[-1]
        return f"not installed ({last})"
    rates = json.loads(out.stdout.strip().splitlines()[-1])
    return {key: Rate(*values) for key, values in rates.items()}


def main() -> None:
    """Measure everything in one run and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--ref-python", default="/tmp/ocref/bin/python")
    ap.add_argument("--quick", action="store_true", help="fewer steps (a smoke run)")
    args = ap.parse_args()
    scale = 0.2 if args.quick else 1.0
    reps = args.repeats

    def n(steps: int) -> int:
        return max(5, int(steps * scale))

    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"machine: nproc={affinity} ({platform.processor() or platform.machine()}), "
        f"load average {load:.1f} at start, "
        f"python {platform.python_version()}, numpy {np.__version__}; medians of {reps} repeats, "
        "uniformly random joint actions"
    )
    rows: list[tuple[str, str, Rate | str]] = []
    oc_1024 = vec_env_rate("overcooked", "cramped_room", 1024, n(400), reps)
    oc_4096 = vec_env_rate("overcooked", "cramped_room", 4096, n(150), reps)
    ring_4096 = vec_env_rate("overcooked", "coordination_ring", 4096, n(150), reps)
    rows += [
        ("shieldkit Overcooked cramped_room, obs", "1024", oc_1024),
        ("shieldkit Overcooked cramped_room, obs", "4096", oc_4096),
        ("shieldkit Overcooked coordination_ring, obs", "4096", ring_4096),
    ]
    ref = reference_rates(args.ref_python, n(3000), reps)
    if isinstance(ref, dict):
        rows.append(("overcooked-ai 1.1.0, transition + lossless x2", "1", ref["lossless"]))
        rows.append(("overcooked-ai 1.1.0, transition only", "1", ref["transition"]))
    else:
        rows.append(("overcooked-ai 1.1.0, transition + lossless x2", "1", ref))
    pz_oc = pettingzoo_rate("overcooked", "cramped_room", n(3000), reps)
    pz_gw = pettingzoo_rate("gridworld", "isr", n(3000), reps)
    gw_4096 = vec_env_rate("gridworld", "isr", 4096, n(300), reps)
    rows += [
        ("shieldkit PettingZoo parallel_env Overcooked (Python loop)", "1", pz_oc),
        ("shieldkit PettingZoo parallel_env gridworld ISR (Python loop)", "1", pz_gw),
        ("shieldkit gridworld ISR, K=2, obs", "4096", gw_4096),
    ]
    ref_rate = ref["lossless"].median if isinstance(ref, dict) else None
    width = max(len(r[0]) for r in rows)
    print(
        f"\n{'environment':<{width}}  {'B':>5}  {'env steps/s':>13}  {'x reference':>11}  "
        "range over repeats"
    )
    for name, batch, rate in rows:
        if isinstance(rate, str):
            print(f"{name:<{width}}  {batch:>5}  {rate}")
            continue
        ratio = f"{rate.median / ref_rate:,.1f}" if ref_rate else "-"
        print(
            f"{name:<{width}}  {batch:>5}  {rate.median:>13,.0f}  {ratio:>11}  "
            f"{rate.low:,.0f} - {rate.high:,.0f}"
        )
    print(
        f"\ntargets: Overcooked B=4096 >= 1,000,000/s: {oc_4096.median / 1e6:.2f}x of target; "
        f"gridworld B=4096 >= 5,000,000/s: {gw_4096.median / 5e6:.2f}x of target; "
        "JaxMARL's JAX Overcooked on this CPU: 500,000-680,000/s (reference note)"
    )
    print("\nOvercooked step at B=4096, parts (microseconds per step of all B kitchens):")
    for name, micros in overcooked_parts(4096, n(150), reps):
        print(f"  {name:<50} {micros:>8.0f}")


if __name__ == "__main__":
    main()
