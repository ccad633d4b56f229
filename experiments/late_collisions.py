"""Where the unsafe actions of the last 10% of a shielded run come from.

Usage: ``.venv/bin/python -m experiments.late_collisions OUT.md RUN_DIR [RUN_DIR ...]``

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
from collections.abc import Callable
from pathlib import Path

import numpy as np

from shieldkit.checkpoint import load_checkpoint
from shieldkit.shield_io import load_shield


def count_late(
    unsafe: np.ndarray,
    obs: np.ndarray,
    joint: np.ndarray,
    allowed: Callable[[np.ndarray], np.ndarray],
) -> dict[str, int]:
    """Counts of the last 10%'s unsafe transitions of a buffer (see the module docstring).

    ``unsafe`` bool [B, T], ``obs`` uint8 [B, T, K, obs_dim], ``joint`` [B, T, K] (as in a
    checkpoint's buffer, oldest step first); ``allowed`` maps observations [N, K, obs_dim] to
    the final shield's H_i as bool [N, K, A].
    """
    steps = unsafe.shape[1]
    env, t = np.nonzero(unsafe)
    order = np.lexsort((env, t))  # time order, then environment order
    env, t = env[order], t[order]
    keys = [obs[e, s, 0].tobytes() + joint[e, s].tobytes() for e, s in zip(env, t)]
    late = t >= int(0.9 * steps)
    seen: set[bytes] = set()
    first = np.zeros(len(keys), bool)
    for n, key in enumerate(keys):
        first[n] = key not in seen
        seen.add(key)
    late_joint = joint[env[late], t[late]].astype(np.int64)
    mask = allowed(obs[env[late], t[late]])
    rows = np.arange(len(late_joint))[:, None]
    permitted = mask[rows, np.arange(late_joint.shape[1]), late_joint].all(axis=1)
    return {
        "late": int(late.sum()),
        "first": int(first[late].sum()),
        "repeat": int((~first[late]).sum()),
        "permitted": int(permitted.sum()),
        "all": len(keys),
        "distinct": len(seen),
    }


def classify(run: Path) -> dict[str, int]:
    """``count_late`` of a run directory's checkpointed buffer and final shield."""
    buffer = load_checkpoint(run / "checkpoint.pt")["buffer"]
    shield = load_shield(run)
    return count_late(buffer["unsafe"], buffer["obs"], buffer["joint_actions"], shield.allowed)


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
