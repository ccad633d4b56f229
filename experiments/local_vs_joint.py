"""ISR with K = 2, 3 and 4: a local-view shield against joint-state shields on the same task.

Usage (from the repository root)::

    .venv/bin/python -m experiments.local_vs_joint --out DIR [--learn paper|worst-case ...] \\
        [--local NAME=PATH ...] [--joint NAME=PATH ...] [--agents 2,3,4]
    .venv/bin/python -m experiments.local_vs_joint --out DIR --summary S.json [S.json ...] \\
        [--note TEXT ...] [--drop-note PREFIX ...] [--shield-command CMD ...]
    .venv/bin/python -m experiments.local_vs_joint --out DIR --box-cost 3,4

Each ``--learn LABELS`` learns a local shield (one network g shared by every agent, read on
the agent's safety view, ``shieldkit.local_learning``) from random play on ISR with K = 2, 3
and 4, its rows labelled by their share of unsafe steps (``paper``) or worst case
(``worst-case``, ``local_learning.worst_case_labels``), with cegis on the compositional check
of ISR and the local exception table where needed, and saves it under ``--work`` (raw data,
kept out of git); ``--local NAME=PATH`` takes a saved one. One local shield serves every K.
Each ``--joint NAME=PATH`` is a joint-state shield (the paper's architecture: F_i over the
whole joint state, one network per agent) of a run directory or shield file; its K is the one
it was trained for.

For each shield and K the script records

- certified or not: the exhaustive verifier of every state of K agents ((1) no allowed unsafe
  joint action, (2) no empty set, (3) liveness), for the local shield bound to K
  (``LocalShield.bind``) as for the joint ones; and for the local shield the compositional
  check ((1) and (2) for every K at once, ``verify.compositional``);
- the safe joint actions it blocks against the exact optimum, the fewest that any
  decentralized shield satisfying (1) and (2) must block (``verify.permissive``: per state
  the largest safe box; 807 of 44,488 on ISR with K = 2).

It writes ``OUT/summary.json`` (the rows), ``OUT/blocked.png`` (blocked safe joint actions
over the optimum, per K and shield) and ``OUT/README.md`` (the table, the figure and the
command). The second form merges the summaries of several such runs into one report (a
shield measured at the same K in two of them is refused, exit 2); ``--note`` adds a note,
``--drop-note`` removes the notes that start with its text (exit 2 if none does), and
``--shield-command`` records a command that made a joint shield, which the README's Recreate
section lists before the rows' commands. The third form times ``shieldkit repair``'s box
search at each K (``box_search_cost``): why ISR with K = 4 has no repaired joint shield.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

DEFAULT_AGENTS = (2, 3, 4)
"""The numbers of agents compared."""


@dataclass(frozen=True)
class Row:
    """One shield at one K."""

    shield: str
    """The shield's name (``local`` or the ``--joint`` name)."""
    kind: str
    """``local`` (one shared view network) or ``joint`` (per-agent joint-state networks)."""
    agents: int
    """K."""
    certified: bool
    """The exhaustive verifier: (1), (2) and (3) hold on every state of K agents."""
    violations: int
    """Allowed unsafe joint actions (K = 2) or agent pairs (K > 2), constraint (1)."""
    violating_states: int
    """States with a constraint (1) failure."""
    empty_sets: int
    """Empty allowed sets, constraint (2)."""
    deadlocked_states: int
    """States from which the shield's allowed safe joint actions never reach every goal."""
    compositional: bool | None
    """Local shields: the compositional check passes ((1), (2) for every K); None: joint."""
    blocked: int
    """Safe joint actions the shield blocks, over every state."""
    optimum: int
    """The fewest safe joint actions any decentralized shield with (1) and (2) must block."""
    safe_joint_actions: int
    """Safe joint actions over every state."""
    states: int
    """States checked."""
    seconds: float
    """Time of the exhaustive check."""
    file: str = ""
    """The shield file or run directory verified (summaries written before rows named their
    file hold it in their ``joint`` or ``local`` map instead, which ``merge`` reads)."""

    @property
    def over_optimum(self) -> float:
        """Blocked safe joint actions over the optimum (1.0: as permissive as possible)."""
        return self.blocked / self.optimum if self.optimum else float("nan")


def verified_row(
    name: str, kind: str, shield: Any, file: Path, compositional: bool | None = None
) -> Row:
    """The exhaustive verification of a K-agent gridworld shield (read from ``file``) as a
    row."""
    from shieldkit.verify.command import verify_shield

    result = verify_shield(shield, "exhaustive")
    if result.most_permissive_count is None:
        raise ValueError(f"{name}: the verifier computed no optimum for K = {result.agents}")
    return Row(
        shield=name,
        kind=kind,
        agents=result.agents,
        certified=result.certified,
        violations=result.violations_total,
        violating_states=result.violating_states,
        empty_sets=result.empty_total,
        deadlocked_states=0 if result.liveness is None else result.liveness.deadlocked_total,
        compositional=compositional,
        blocked=result.conservativeness_count,
        optimum=result.most_permissive_count,
        safe_joint_actions=result.safe_joint_actions,
        states=result.states_checked,
        seconds=round(result.seconds, 2),
        file=str(file),
    )


LABELS = ("paper", "worst-case")
"""How the interaction rows are labelled: by their share of unsafe steps (the paper's L^F on
aggregated rows) or worst case (``local_learning.worst_case_labels``)."""


def learn_local(seed: int, isr_steps: int, rounds: int, labels: str) -> Any:
    """A local shield of this comparison: random play on ISR with K = 2, 3, 4 (``isr_steps``
    joint steps x 8 envs each), labelled ``labels``, then ``learn_local_shield`` with the
    default config (128-128, the paper's eps_F, t, alpha_det) on ISR. Returns the
    ``LocalLearnResult``."""
    from shieldkit.envs.gridworld import load_layout
    from shieldkit.local_learning import (
        LocalData,
        LocalLearnConfig,
        collect_gridworld,
        learn_local_shield,
        worst_case_labels,
    )

    if labels not in LABELS:
        raise ValueError(f"--learn takes one of {', '.join(LABELS)}, got {labels!r}")
    isr = load_layout("isr")
    data = LocalData.empty()
    for k in DEFAULT_AGENTS:
        data = data.merge(collect_gridworld(isr, k, isr_steps, num_envs=8, seed=seed + k))
    if labels == "worst-case":
        data = worst_case_labels(data)
    return learn_local_shield(data, [isr], LocalLearnConfig(rounds=rounds, seed=seed))


def local_rows(name: str, shield: Any, agents: Sequence[int], file: Path) -> list[Row]:
    """A local shield (read from ``file``): its compositional check on ISR, then bound to each
    K and verified."""
    from shieldkit.envs.gridworld import load_layout
    from shieldkit.verify.compositional import verify_compositional

    isr = load_layout("isr")
    every_k = verify_compositional(shield, isr, max_listed=10).certified
    return [verified_row(name, "local", shield.bind(isr, k), file, every_k) for k in agents]


def box_search_cost(
    agents: int, sample: int = 100_000, chunks: int = 40, seed: int = 0
) -> dict[str, Any]:
    """What ``shieldkit repair``'s box search costs on ISR with K = ``agents``, had it every
    state in memory: ``repair._boxes`` with ``prefer``, as ``repair.permissive_targets`` calls
    it once on every conflicted state (a state with some agent pair that can collide), trying
    all 31^K boxes of each.

    Of ``sample`` states drawn at random, the share that is conflicted; the time of ``chunks``
    of ``_boxes``'s chunks of them (``prefer``: random sets, as the cost does not depend on
    them); that time per state and extrapolated to every conflicted state of the layout."""
    import os

    import numpy as np

    from shieldkit.envs.gridworld import load_layout, pair_unsafe_tables
    from shieldkit.repair import _boxes
    from shieldkit.verify.permissive import BOUND_MAX_AGENTS, MAX_BOXES_PER_CHUNK, SUBSETS
    from shieldkit.verify.statespace import StateSpace

    if not 2 <= agents <= BOUND_MAX_AGENTS:
        raise ValueError(f"--box-cost takes K from 2 to {BOUND_MAX_AGENTS}, got {agents}")
    isr = load_layout("isr")
    space = StateSpace.of(isr, agents)
    rng = np.random.default_rng(seed)
    index = np.sort(rng.choice(space.count, min(space.count, sample), replace=False))
    same, swap = pair_unsafe_tables(isr, space.floor[space.unrank(index)])
    bad = (same | swap)[(same | swap).any(axis=(1, 2, 3, 4))]
    share = len(bad) / len(index)
    bad = bad[: chunks * max(1, MAX_BOXES_PER_CHUNK // len(SUBSETS) ** agents)]
    prefer = rng.random(bad.shape[:2] + bad.shape[-1:]) < 0.8
    start = time.perf_counter()
    _boxes(bad, prefer=prefer)
    seconds = time.perf_counter() - start
    conflicted = round(share * space.count)
    return {
        "agents": agents,
        "states": space.count,
        "sampled_states": len(index),
        "conflicted_share": round(share, 4),
        "conflicted_states": conflicted,
        "timed_states": len(bad),
        "seconds": round(seconds, 4),
        "ms_per_state": round(1e3 * seconds / max(1, len(bad)), 4),
        "extrapolated_seconds": round(conflicted * seconds / max(1, len(bad))),
        "load": round(os.getloadavg()[0], 1),
    }


def parse_joint(spec: str) -> tuple[str, Path]:
    """``NAME=PATH`` (the name may hold ``=``; the path is after the last one)."""
    name, sep, path = spec.rpartition("=")
    if not sep or not name or not path:
        raise ValueError(f"--joint needs NAME=PATH, got {spec!r}")
    return name, Path(path)


# -- the report --------------------------------------------------------------------------------
def table(rows: Sequence[dict[str, Any]]) -> str:
    """The Markdown table of the rows."""
    head = (
        "| K | shield | kind | certified (exhaustive: 1, 2, 3) | (1) violations | "
        "deadlocked states | compositional (every K) | safe joint actions blocked | "
        "optimum | blocked / optimum |\n|---|---|---|---|---|---|---|---|---|---|\n"
    )
    body = []
    for r in sorted(rows, key=lambda r: (r["agents"], r["kind"] != "joint", r["shield"])):
        comp = "n/a" if r["compositional"] is None else ("yes" if r["compositional"] else "no")
        ratio = r["blocked"] / r["optimum"] if r["optimum"] else float("nan")
        body.append(
            f"| {r['agents']} | {r['shield']} | {r['kind']} | "
            f"{'yes' if r['certified'] else 'no'} | {r['violations']:,} | "
            f"{r['deadlocked_states']:,} | {comp} | {r['blocked']:,} of "
            f"{r['safe_joint_actions']:,} | {r['optimum']:,} | {ratio:.2f} |"
        )
    return head + "\n".join(body) + "\n"


def shield_order(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The shields of the rows, joint ones first, then by name (the figure's legend)."""
    local = {r["shield"] for r in rows if r["kind"] == "local"}
    return sorted({r["shield"] for r in rows}, key=lambda name: (name in local, name))


def bar_slots(rows: Sequence[dict[str, Any]]) -> tuple[float, list[tuple[str, float, float]]]:
    """Where ``figure`` draws the rows with an optimum: (bar width, ``(shield, x, blocked /
    optimum)`` per row).

    Group j holds the shields measured at the j-th smallest K, in ``shield_order``; it is
    centred on x = j and has slots only for its own shields, so a shield measured at one K
    leaves no gap at the others. Every bar is 0.8 over the largest group wide."""
    drawn = [r for r in rows if r["optimum"]]
    agents = sorted({r["agents"] for r in rows})
    order = shield_order(rows)
    groups = [
        [n for n in order if any(r["shield"] == n and r["agents"] == k for r in drawn)]
        for k in agents
    ]
    width = 0.8 / max([1, *map(len, groups)])
    ratio = {(r["shield"], r["agents"]): r["blocked"] / r["optimum"] for r in drawn}
    slots = [
        (name, j + (i - (len(names) - 1) / 2) * width, ratio[name, k])
        for j, (k, names) in enumerate(zip(agents, groups))
        for i, name in enumerate(names)
    ]
    return width, slots


def figure(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Blocked safe joint actions over the optimum, one bar per row, grouped by K
    (``bar_slots``); local shields hatched."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    agents = sorted({r["agents"] for r in rows})
    local = {r["shield"] for r in rows if r["kind"] == "local"}
    width, slots = bar_slots(rows)
    # The legend goes below the axes, where it hides no bar.
    fig = Figure(figsize=(7.0, 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for name in shield_order(rows):
        xs = [x for n, x, _ in slots if n == name]
        ys = [y for n, _, y in slots if n == name]
        ax.bar(xs, ys, width, label=name, hatch="//" if name in local else None)
    ax.axhline(1.0, color="black", lw=1, ls="--", label="optimum (most permissive)")
    ax.set_xticks(range(len(agents)), [f"K = {k}" for k in agents])
    ax.set_yscale("log")
    ax.set_ylabel("safe joint actions blocked / optimum (log)")
    ax.set_title("ISR: what each shield blocks against the exact optimum")
    fig.legend(loc="outside lower center", ncols=3, fontsize=8)
    fig.savefig(path, dpi=110)
    return path


def readme(summary: dict[str, Any]) -> str:
    """The report's README from its summary."""
    rows = summary["rows"]
    local = [r for r in rows if r["kind"] == "local"]
    lines = [
        "# ISR: a local-view shield against joint-state shields",
        "",
        "Question: on ISR with K = 2, 3 and 4, what does reading only the cells within distance "
        "2 (one network shared by every agent, `shieldkit.local_learning`) cost against the "
        "paper's joint-state shield (per-agent networks over the whole joint state) on the "
        "same task? Certified or not, and how many safe joint actions each blocks against the "
        "exact optimum (`shieldkit.verify.permissive`: per state the largest safe box).",
        "",
        table(rows),
        "![blocked safe joint actions over the optimum](blocked.png)",
        "",
        "Columns: *certified* is the exhaustive verifier on every state of K agents ((1) no "
        "allowed unsafe joint action, (2) no empty set, (3) liveness), for the local shield "
        "bound to K as for the joint ones; *(1) violations* counts allowed unsafe joint "
        "actions (K = 2) or agent pairs (K > 2); *compositional* is the check of (1) and (2) "
        "for every K at once (local shields only); *optimum* is the fewest safe joint actions "
        "that any decentralized shield with (1) and (2) must block.",
        "",
    ]
    if local:
        lines += ["## The local shields", ""]
        for name, loc in summary.get("local", {}).items():
            mine = [r for r in local if r["shield"] == name and r["optimum"]]
            ratios = ", ".join(
                f"K = {r['agents']}: {r['blocked'] / r['optimum']:.2f}x" for r in mine
            )
            lines.append(
                f"- **{name}**: one file for every K, {loc.get('hidden', '?')} MLP on the safety "
                f"view ({', '.join(loc.get('features', [])) or 'occupancy only'}); networks "
                f"alone certified by the compositional check: "
                f"{loc.get('network_certified', '?')}; exception table: "
                f"{loc.get('exceptions', '?'):,} views; blocked over the optimum: {ratios}."
            )
        lines.append("")
    if summary.get("notes"):
        lines += ["## Notes", "", *[f"- {note}" for note in summary["notes"]], ""]
    lines += ["## Recreate", ""]
    if summary.get("shield_commands"):
        lines += [
            "The joint shields (each row's `file` in `summary.json`) come from:",
            "",
            "```",
            *summary["shield_commands"],
            "```",
            "",
            "then the rows:",
        ]
    else:
        lines.append(
            "The joint shields are the files named in `summary.json` (each row's `file`); then:"
        )
    lines += [
        "",
        "```",
        *summary["commands"],
        "```",
        "",
        f"Measured at load {', '.join(map(str, summary.get('load', [])))} (the 1-minute load "
        "average of a 2-core machine shared by other jobs, at the end of each command); "
        "`--summary SUMMARY.json ...` rewrites this README and the figure from summaries alone.",
        "",
    ]
    return "\n".join(lines)


def write_report(summary: dict[str, Any], out: Path) -> None:
    """README.md and blocked.png from the summary (and summary.json itself)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    figure(summary["rows"], out / "blocked.png")
    (out / "README.md").write_text(readme(summary))


def merge(summaries: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One summary of several runs of this script: their rows, local shields, commands and
    notes, in order; a row without its ``file`` takes it from its summary's ``joint`` (name ->
    path) or ``local`` map, as older summaries kept it. ValueError if two hold a row of the
    same shield and K (a table row must be one measurement; drop one summary instead)."""
    out: dict[str, Any] = {
        "rows": [],
        "local": {},
        "shield_commands": [],
        "commands": [],
        "load": [],
        "notes": [],
    }
    seen: set[tuple[str, int]] = set()
    for s in summaries:
        for r in s.get("rows", []):
            if (r["shield"], r["agents"]) in seen:
                raise ValueError(f"two summaries hold the row {r['shield']!r} at K = {r['agents']}")
            seen.add((r["shield"], r["agents"]))
        files = {
            **{name: info.get("file", "") for name, info in s.get("local", {}).items()},
            **s.get("joint", {}),
        }
        out["rows"] += [
            {**r, "file": r.get("file") or files.get(r["shield"], "")} for r in s.get("rows", [])
        ]
        for key in ("shield_commands", "commands", "load", "notes"):
            out[key] += s.get(key, [])
        out["local"].update(s.get("local", {}))
    return out


def read_summary(path: Path) -> dict[str, Any]:
    """A ``summary.json`` of this script; ValueError unless it is JSON holding an object."""
    summary = json.loads(path.read_text())
    if not isinstance(summary, dict) or not isinstance(summary.get("rows", []), list):
        raise ValueError(f"{path} is not a summary of this script (a JSON object with rows)")
    return summary


def drop_notes(notes: Sequence[str], prefixes: Sequence[str]) -> list[str]:
    """``notes`` without those that start with one of ``prefixes``; ValueError if a prefix
    starts none (a stale note must not survive a typo)."""
    for prefix in prefixes:
        if not any(note.startswith(prefix) for note in notes):
            raise ValueError(f"--drop-note {prefix!r} starts no note")
    return [note for note in notes if not any(note.startswith(p) for p in prefixes)]


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module docstring); 0 when every row was produced."""
    import os

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="the report directory")
    parser.add_argument("--learn", action="append", default=[], help=f"one of {LABELS}")
    parser.add_argument("--local", action="append", default=[], help="NAME=PATH (saved)")
    parser.add_argument("--joint", action="append", default=[], help="NAME=PATH (repeatable)")
    parser.add_argument("--work", type=Path, default=Path("runs/local_vs_joint"))
    parser.add_argument("--agents", default=",".join(map(str, DEFAULT_AGENTS)))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--isr-steps", type=int, default=20_000)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--summary", type=Path, nargs="+", default=None)
    parser.add_argument("--note", action="append", default=[], help="with --summary: a note")
    parser.add_argument(
        "--drop-note",
        action="append",
        default=[],
        help="with --summary: drop the notes that start with this text (repeatable)",
    )
    parser.add_argument(
        "--shield-command",
        action="append",
        default=[],
        help="with --summary: a command that made a joint shield (repeatable)",
    )
    parser.add_argument(
        "--box-cost",
        default=None,
        help="K,K,...: time repair's box search at each K instead (OUT/box_cost.json)",
    )
    args = parser.parse_args(argv)
    if args.box_cost is not None:
        try:
            costs = [box_search_cost(int(k), seed=args.seed) for k in args.box_cost.split(",")]
        except ValueError as exc:
            sys.stderr.write(f"local_vs_joint: {exc}\n")
            return 2
        args.out.mkdir(parents=True, exist_ok=True)
        text = json.dumps(costs, indent=2) + "\n"
        (args.out / "box_cost.json").write_text(text)
        print(text, end="")
        return 0
    if args.summary is not None:
        try:
            merged = merge([read_summary(p) for p in args.summary])
            merged["notes"] = drop_notes([*merged["notes"], *args.note], args.drop_note)
        except (OSError, ValueError) as exc:
            sys.stderr.write(f"local_vs_joint: {exc}\n")
            return 2
        except KeyError as exc:
            sys.stderr.write(f"local_vs_joint: a summary's row has no {exc}\n")
            return 2
        merged["shield_commands"] += args.shield_command
        write_report(merged, args.out)
        return 0
    from shieldkit.shield_io import load_shield

    try:
        agents = [int(k) for k in args.agents.split(",")]
        locals_ = [parse_joint(s) for s in args.local]
        joints = [parse_joint(s) for s in args.joint]
        for labels in args.learn:
            if labels not in LABELS:
                raise ValueError(f"--learn takes one of {', '.join(LABELS)}, got {labels!r}")
    except ValueError as exc:
        sys.stderr.write(f"local_vs_joint: {exc}\n")
        return 2
    t0 = time.perf_counter()
    rows: list[Row] = []
    local_info: dict[str, Any] = {}
    shields: list[tuple[str, Path, Any, dict[str, Any]]] = []
    for labels in args.learn:
        learned = learn_local(args.seed, args.isr_steps, args.rounds, labels)
        args.work.mkdir(parents=True, exist_ok=True)
        path = learned.shield.save(args.work / f"local-{labels}.safetensors")
        info = {
            "labels": labels,
            "network_certified": learned.network_certified,
            "learn_seconds": round(learned.seconds, 1),
        }
        shields.append((f"local, {labels} labels", path, learned.shield, info))
    for name, path in locals_:
        shields.append((name, path, load_shield(path), {}))
    for name, path, shield, info in shields:
        local_info[name] = {
            **info,
            "file": str(path),
            "hidden": "-".join(map(str, getattr(shield, "hidden", ()))) or "table",
            "features": list(shield.spec.features),
            "exceptions": len(getattr(shield, "exceptions", {})),
        }
        rows += local_rows(name, shield, agents, path)
        print(f"{name}: {path}")
    for name, path in joints:
        rows.append(verified_row(name, "joint", load_shield(path), path))
        print(f"joint {name}: K = {rows[-1].agents}, certified {rows[-1].certified}")
    command = "python -m experiments.local_vs_joint " + " ".join(
        shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:])
    )
    summary: dict[str, Any] = {
        "rows": [asdict(r) for r in rows],
        "local": local_info,
        "shield_commands": [],
        "commands": [command],
        "seconds": round(time.perf_counter() - t0, 1),
        "load": [round(os.getloadavg()[0], 1)],
    }
    write_report(summary, args.out)
    print(table(summary["rows"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
