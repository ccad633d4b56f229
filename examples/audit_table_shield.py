"""Audit a hand-written shield before deploying it: write it as a table, run ``shieldkit verify``.

The hand-written rule gives agent 0 priority on ISR: agent 0 may take any action that does not
move it into agent 1's cell; agent 1 may take any action whose next cell agent 0 cannot reach.
The "buggy" variant forgets that an agent frozen on its goal still occupies its cell — the
verifier finds every state where that permits a collision, with the offending joint action.

    python examples/audit_table_shield.py --out audit/
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from shieldkit.cli import main as shieldkit
from shieldkit.envs.gridworld import enumerate_states, load_layout, successor_table


def priority_shield(buggy: bool) -> dict[str, object]:
    """The table shield file (format ``shieldkit.table/1``) of the priority rule on ISR."""
    layout = load_layout("isr")
    states = enumerate_states(layout, 2)
    succ = successor_table(layout, states)  # [N, K=2, A, 2]: next cell under each own action
    goal1 = np.array(layout.goals[1])
    entries = []
    for n, pos in enumerate(states):
        into_1 = np.all(succ[n, 0] == pos[1], axis=-1)
        if buggy and np.array_equal(pos[1], goal1):
            into_1[:] = False  # the bug: "agent 1 is done, ignore it"
        allowed0 = np.flatnonzero(~into_1)
        reach0 = {tuple(succ[n, 0, a]) for a in allowed0}
        allowed1 = [a for a in range(5) if tuple(succ[n, 1, a]) not in reach0]
        if buggy and np.array_equal(pos[1], goal1):
            allowed1 = list(range(5))  # a frozen agent's actions are ignored anyway
        entries.append({"positions": pos.tolist(), "allowed": [allowed0.tolist(), allowed1]})
    return {
        "format": "shieldkit.table/1",
        "env": "gridworld",
        "layout": "isr",
        "agents": 2,
        "default": "none",
        "states": entries,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="audit")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, buggy in (("priority", False), ("priority-buggy", True)):
        table = out / f"{name}.json"
        table.write_text(json.dumps(priority_shield(buggy)))
        code = shieldkit(
            [
                "verify",
                str(table),
                "--method",
                "both",
                "--json",
                str(out / f"{name}-verification.json"),
                "--report",
                str(out / f"{name}-report"),
            ]
        )
        result = json.loads((out / f"{name}-verification.json").read_text())
        print(
            f"{name}: exit {code}, {len(result['constraint1']['violations'])} violations, "
            f"report in {out / f'{name}-report'}"
        )


if __name__ == "__main__":
    main()
