"""How much of an Overcooked shield's blocking a decentralized shield could give back.

Usage: ``.venv/bin/python -m experiments.overcooked_blocking OUT.md RUN_DIR [RUN_DIR ...]``

For each Overcooked run directory (its ``checkpoint.pt`` holds the replay buffer), the newest
``STEPS_PER_ENV`` steps of every environment stream are taken, and the run's final shield is
evaluated on them. Per state it counts:
- blocked: chef actions outside H_i(s) (of 2 x 6);
- over-blocked: blocked actions that are unsafe with no allowed action of the other chef
  (``counterexamples.overcooked_overblocked``), i.e. that a shield could add to H_i(s)
  without permitting a collision there. A shield with none is *locally maximal*: every box it
  could grow into holds a collision, so its remaining blocking is the price of deciding each
  chef's set on its own, not excess conservativeness;
- near: states where some joint action collides (the chefs are close);
- safe joint actions blocked, against the fewest that any shield with H_0 x H_1 safe must
  block in the same states (the largest safe box, ``verify.permissive.largest_box_sizes``).
Writes a Markdown table to OUT.md and prints it.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.checkpoint import load_checkpoint
from shieldkit.shield_io import load_shield

STEPS_PER_ENV = 2_000
"""Newest steps of each environment stream that are evaluated."""


def blocking_counts(
    layout: Any, obs: np.ndarray, state: np.ndarray, allowed: np.ndarray
) -> dict[str, float]:
    """Per-state means over M states: ``obs`` [M, 2, obs_dim], ``state`` [M, S], ``allowed``
    bool [M, 2, A] (the shield's H_i). Returns ``states``, ``near`` (share), ``blocked``,
    ``overblocked``, ``blocked_far`` (blocked actions in states with no possible collision),
    ``joint_blocked`` (safe joint actions outside H_0 x H_1) and ``joint_blocked_min`` (the
    fewest any safe decentralized shield blocks there: the largest safe box), per state."""
    from shieldkit.cegis.overcooked import overcooked_overblocked
    from shieldkit.cegis.overcooked_geometry import overcooked_unsafe_table
    from shieldkit.envs.overcooked import NUM_ACTIONS
    from shieldkit.verify.permissive import largest_box_sizes, mask_codes

    m, a = len(state), NUM_ACTIONS
    bad = overcooked_unsafe_table(layout, state).reshape(m, a, a)
    over, _ = overcooked_overblocked(bad, allowed, limit=allowed.size)
    near = bad.any(axis=(1, 2))
    blocked = ~allowed
    box = allowed[:, 0, :, None] & allowed[:, 1, None, :]  # [M, A, A]: H_0 x H_1
    safe = ~bad
    largest = largest_box_sizes({(0, 1): mask_codes(bad)}, 2, m)
    return {
        "states": float(m),
        "near": float(near.mean()),
        "blocked": float(blocked.sum() / m),
        "overblocked": float(over.size / m),
        "blocked_far": float(blocked[~near].sum() / m),
        "joint_blocked": float((safe & ~box).sum() / m),
        "joint_blocked_min": float((safe.sum(axis=(1, 2)) - largest).sum() / m),
    }


def run_counts(run: Path, steps_per_env: int = STEPS_PER_ENV) -> dict[str, float]:
    """``blocking_counts`` of a run directory's newest buffered states and final shield."""
    from shieldkit.envs.overcooked import make_overcooked

    buffer = load_checkpoint(run / "checkpoint.pt")["buffer"]
    shield = load_shield(run)
    # The checkpointed buffer is [B, steps held, ...], oldest step first.
    obs_all, state_all = np.asarray(buffer["obs"]), np.asarray(buffer["state"])
    obs = obs_all[:, -steps_per_env:].reshape(-1, *obs_all.shape[2:])
    state = state_all[:, -steps_per_env:].reshape(-1, state_all.shape[-1])
    layout = make_overcooked(shield.meta.layout or "", 2, 1, 0).layout
    allowed = np.asarray(shield.allowed(obs.astype(np.float32)))
    return blocking_counts(layout, obs, state, allowed)


def main(argv: list[str]) -> int:
    out, runs = Path(argv[0]), [Path(p) for p in argv[1:]]
    lines = [
        "| run | states | chefs near (share) | blocked actions / state | over-blocked / state "
        "| blocked far from the other chef / state | safe joint actions blocked / state "
        "| the most permissive safe shield / state |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        c = run_counts(run)
        lines.append(
            f"| {run.name} | {int(c['states']):,} | {c['near']:.3f} | {c['blocked']:.3f} "
            f"| {c['overblocked']:.4f} | {c['blocked_far']:.4f} | {c['joint_blocked']:.3f} "
            f"| {c['joint_blocked_min']:.3f} |"
        )
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
