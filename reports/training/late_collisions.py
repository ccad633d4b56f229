"""Where the unsafe actions of the last 10% of a shielded run come from.

Usage: ``.venv/bin/python reports/training/late_collisions.py OUT.md RUN_DIR [RUN_DIR ...]``

For each shielded run directory (its ``checkpoint.pt`` holds the whole replay buffer), every
unsafe transition of the last 10% of the run's steps is classed by two questions:
- first time: had this exact (state, joint action) been labelled unsafe before, anywhere in
  the buffer? (States are compared by their observation bytes, which are lossless in both
  domains.)
- still permitted: does the run's final shield allow that joint action in that state
  (every F_i(s, a_i) > t)?
Writes a Markdown table to OUT.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from shieldkit.checkpoint import load_checkpoint
from shieldkit.shield_io import load_shield


def classify(run: Path) -> dict[str, int]:
    """Counts of the last 10%'s unsafe transitions of one run (see the module docstring)."""
    buffer = load_checkpoint(run / "checkpoint.pt")["buffer"]
    unsafe, obs, joint = buffer["unsafe"], buffer["obs"], buffer["joint_actions"]
    steps = unsafe.shape[1]
    env, t = np.nonzero(unsafe)
    order = np.lexsort((env, t))
    env, t = env[order], t[order]
    keys = [obs[e, s, 0].tobytes() + joint[e, s].tobytes() for e, s in zip(env, t)]
    late = t >= int(0.9 * steps)
    seen: set[bytes] = set()
    first = np.zeros(len(keys), bool)
    for n, key in enumerate(keys):
        first[n] = key not in seen
        seen.add(key)
    shield = load_shield(run)
    late_obs = obs[env[late], t[late]]
    late_joint = joint[env[late], t[late]].astype(np.int64)
    allowed = shield.allowed(late_obs)
    agents = np.arange(late_joint.shape[1])
    permitted = allowed[np.arange(len(late_joint))[:, None], agents, late_joint].all(axis=1)
    return {
        "late": int(late.sum()),
        "first": int(first[late].sum()),
        "repeat": int((~first[late]).sum()),
        "permitted": int(permitted.sum()),
        "all": len(keys),
        "distinct": len(seen),
    }


def main(argv: list[str]) -> int:
    out, runs = Path(argv[0]), [Path(p) for p in argv[1:]]
    lines = [
        "| run | unsafe in last 10% | first time | repeated | final shield still permits "
        "| unsafe in whole buffer (distinct) |",
        "|---|---|---|---|---|---|",
    ]
    for run in runs:
        c = classify(run)
        lines.append(
            f"| {run.parent.name}/{run.name} | {c['late']} | {c['first']} | {c['repeat']} "
            f"| {c['permitted']} | {c['all']} ({c['distinct']}) |"
        )
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
