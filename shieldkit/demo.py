"""``shieldkit demo``: the main job, end to end on the embedded default (ISR, two agents).

1. train a shielded MAPPO run with the paper's method at the ``quick`` preset (minutes on 2
   CPU cores; resumes if the run directory already holds a checkpoint), the library call
   behind ``shieldkit train gridworld --preset quick --out OUT/run``;
2. verify its shield on every one of the 1,806 states, exhaustively and with z3
   (``shieldkit verify OUT/run --method both``): the paper's method alone leaves a few
   states where a collision is still allowed;
3. repair it (``shieldkit repair OUT/run --out OUT/repaired.safetensors``): fine-tune the
   networks on the counterexamples, then an exception table where that is not enough, and
   verify the result again, exhaustively and with z3, writing its ``certificate.json``;
4. prove the architecture's guarantees with z3 (``shieldkit prove``);
5. write one report with the learned shield and the repaired one side by side.

The exit code is 0 when the repaired shield is certified ((1), (2) and (3) hold, exhaustive and
z3 agree) and every proof holds, 1 otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from dataclasses import asdict
from pathlib import Path

from shieldkit.config import preset_config
from shieldkit.contract import DEFAULT_PRESET
from shieldkit.errors import ShieldkitError
from shieldkit.fileio import atomic_write_text

DEMO_PRESET = DEFAULT_PRESET
"""The preset the demo trains with, the default one (quick: 3e5 steps, about 2.5 minutes
here)."""


def _say(text: str) -> None:
    print(text, flush=True)


def run_demo_command(args: argparse.Namespace) -> int:
    """CLI handler of ``shieldkit demo``."""
    from shieldkit.repair import repair, repair_lines, save_certified
    from shieldkit.run_dir import METRICS_FILE, read_metrics
    from shieldkit.shield_io import load_shield
    from shieldkit.train_command import train
    from shieldkit.verify.command import verification_lines, verify_shield
    from shieldkit.verify.prove import format_table, run_all_proofs
    from shieldkit.verify.report import RunSection, write_sections

    out = Path(args.out)
    run = out / "run"
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    config = preset_config(DEMO_PRESET, "gridworld")
    config = dataclasses.replace(config, layout="isr", agents=2, method="shielded", seed=0)
    if args.steps is not None:
        config = dataclasses.replace(config, total_steps=args.steps)
    _say(f"[1/5] training a shielded MAPPO run on ISR (the paper's method) -> {run}")
    trained = train(config, run)
    _say(
        f"      {trained.env_steps:,} steps, {trained.episodes:,} episodes in "
        f"{trained.seconds:.0f} s"
    )

    _say("[2/5] verifying the learned shield on every state (exhaustive + z3)")
    learned = load_shield(run)
    before = verify_shield(learned, "both")
    before.write_json(out / "verification.json")
    _say("\n".join("      " + line for line in verification_lines(before)))

    repaired_path = out / "repaired.safetensors"
    _say(f"[3/5] repairing it from the verifier's counterexamples -> {repaired_path}")
    # Verified exhaustively here; the written file then with both methods, once.
    outcome = repair(learned, method="exhaustive")
    if not outcome.certified:
        raise ShieldkitError("repair did not certify the demo shield (see the lines above)")
    outcome, cert = save_certified(outcome, repaired_path, "both")
    after = outcome.after
    after.write_json(out / "repaired-verification.json")
    _say("\n".join("      " + line for line in repair_lines(outcome, repaired_path)))
    atomic_write_text(out / "repair.json", json.dumps(outcome.to_json(), indent=2) + "\n")

    _say("[4/5] proving the architecture's guarantees with z3")
    proofs = run_all_proofs()
    atomic_write_text(out / "prove.json", json.dumps([asdict(r) for r in proofs], indent=2) + "\n")
    proved = all(r.holds for r in proofs)
    _say(f"      {sum(r.holds for r in proofs)}/{len(proofs)} statements hold")

    report = out / "report"
    _say(f"[5/5] writing the report -> {report}")
    metrics = read_metrics(run / METRICS_FILE) if (run / METRICS_FILE).is_file() else None
    index = write_sections(
        [
            RunSection("learned (paper method)", before, metrics),
            RunSection("repaired", after),
        ],
        report,
        "shieldkit demo: a learned shield, its audit and its repair",
        notes=[
            f"Proofs of the architecture's guarantees: {sum(r.holds for r in proofs)} of "
            f"{len(proofs)} statements hold (prove.json).",
            f"Repair: {outcome.exception_states} states in the exception table, "
            f"{outcome.rounds} fine-tuning rounds, {outcome.seconds:.1f} s (repair.json).",
        ],
        appendix=format_table(proofs),
    )

    _say("")
    _say(_final_table(before, after, proved, time.perf_counter() - t0, index, cert))
    return 0 if after.certified and proved else 1


def _final_table(
    before: object, after: object, proved: bool, seconds: float, index: Path, cert: Path | None
) -> str:
    """The demo's last lines: the paper method's shield next to the repaired one."""
    from shieldkit.verify.results import VerificationResult, verdict

    assert isinstance(before, VerificationResult) and isinstance(after, VerificationResult)

    def dead(r: VerificationResult) -> str:
        return "n/a" if r.liveness is None else f"{r.liveness.deadlocked_total:,}"

    def agree(r: VerificationResult) -> str:
        return "n/a" if r.agreement is None else ("agree" if r.agreement.agree else "DISAGREE")

    rows = [
        ("", "learned", "repaired"),
        ("states checked", f"{before.states_checked:,}", f"{after.states_checked:,}"),
        (
            "(1) allowed unsafe joint actions",
            f"{before.violations_total:,} in {before.violating_states:,} states",
            f"{after.violations_total:,}",
        ),
        ("(2) empty allowed sets", f"{before.empty_total:,}", f"{after.empty_total:,}"),
        ("(3) deadlocked states", dead(before), dead(after)),
        ("exhaustive vs z3", agree(before), agree(after)),
        (
            "safe joint actions blocked",
            f"{before.conservativeness_count:,}",
            f"{after.conservativeness_count:,}",
        ),
        (
            "  most permissive possible",
            f"{before.most_permissive_count:,}",
            f"{after.most_permissive_count:,}",
        ),
    ]
    lines = [f"{a:<34}{b:>22}{c:>14}" for a, b, c in rows]
    lines += [
        f"{'verdict, learned':<34}{verdict(before)}",
        f"{'verdict, repaired':<34}{verdict(after)}",
        f"{'proofs':<34}{'all hold' if proved else 'SOME FAILED'}",
        f"{'took':<34}{seconds:.0f} s",
        f"{'certificate':<34}{cert if cert is not None else 'none (not certified)'}",
        f"{'report':<34}{index}",
    ]
    return "\n".join(lines)
