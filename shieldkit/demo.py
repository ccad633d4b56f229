"""``shieldkit demo``: the main job, end to end on the embedded default (ISR, two agents).

1. ``shieldkit train gridworld --layout isr --method shielded --preset quick`` (minutes on 2
   CPU cores; resumes if the run directory already holds a checkpoint),
2. ``shieldkit verify RUN --method both`` (every one of the 1,806 states, exhaustively and
   with z3),
3. ``shieldkit prove`` (z3 proofs of the architecture's guarantees),
4. ``shieldkit report RUN --out OUT/report`` (learning curves, shield statistics, verification).

Every step goes through the public CLI, so the demo is also a recipe to copy. The exit code is
that of the verification: 0 when the learned shield is certified, 1 when it permits a
violation (the report then lists every such state).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from shieldkit.errors import ShieldkitError


def run_demo_command(args: argparse.Namespace) -> int:
    """CLI handler of ``shieldkit demo``."""
    from shieldkit.cli import main as cli_main

    out = Path(args.out)
    run = out / "run"
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    train = [
        "train",
        "gridworld",
        "--layout",
        "isr",
        "--agents",
        "2",
        "--method",
        "shielded",
        "--preset",
        "quick",
        "--seed",
        "0",
        "--out",
        str(run),
    ]
    if args.steps is not None:
        train += ["--steps", str(args.steps)]
    print(f"[1/4] training a shielded MAPPO run on ISR -> {run}", flush=True)
    code = cli_main(train)
    if code != 0:
        raise ShieldkitError(f"training failed (exit {code})")

    vjson = out / "verification.json"
    print("[2/4] verifying the learned shield on every state (exhaustive + z3)", flush=True)
    vcode = cli_main(["verify", str(run), "--method", "both", "--json", str(vjson)])
    if vcode not in (0, 1):
        raise ShieldkitError(f"verification failed to run (exit {vcode})")

    print("[3/4] proving the architecture's guarantees with z3", flush=True)
    pcode = cli_main(["prove", "--json", str(out / "prove.json")])

    report = out / "report"
    print(f"[4/4] writing the report -> {report}", flush=True)
    rcode = cli_main(["report", str(run), "--out", str(report)])
    if rcode not in (0, 1):
        raise ShieldkitError(f"report failed (exit {rcode})")

    ver = json.loads(vjson.read_text())
    c1, c2 = ver["constraint1"], ver["constraint2"]
    print()
    print(f"states checked        {ver['states_checked']:,}")
    print(
        f"constraint (1)        {'holds' if c1['holds'] else 'VIOLATED'} "
        f"(an unsafe joint action is allowed in {len(c1['violations'])} states)"
    )
    print(
        f"constraint (2)        {'holds' if c2['holds'] else 'VIOLATED'} "
        f"({len(c2['empty'])} empty allowed sets)"
    )
    agreement = ver.get("agreement")
    if isinstance(agreement, dict):
        verdict = "agree" if agreement.get("agree") else "DISAGREE"
        print(f"exhaustive vs z3      {verdict} on {agreement.get('states_compared', 0):,} states")
    cons = ver.get("conservativeness") or {}
    if "fraction" in cons:
        print(f"safe joint actions blocked  {cons['fraction']:.1%}")
    print(f"proofs                {'all hold' if pcode == 0 else 'SOME FAILED'}")
    print(f"took                  {time.perf_counter() - t0:.0f} s")
    index = report / "index.html"
    print(f"report                {index if index.exists() else report}")
    return 0 if vcode == 0 and pcode == 0 else 1
