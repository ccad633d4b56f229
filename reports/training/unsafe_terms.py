"""Two extra shield-loss terms on unsafe transitions, tried in training_v6 and not adopted.

On an unsafe joint action, L^F's gradient reaches one agent only: the one whose F_i(s, a_i)
is the min (or D). These terms add ``weight`` times the mean over the minibatch of

- ``yield``: (F_1(s, a_1) - eps_F)^2 on unsafe transitions, so agent 1 is the one that
  gives way;
- ``blame_all``: sum_i (F_i(s, a_i) - eps_F)^2 on unsafe transitions, so every agent's
  network learns from every collision.

``with_unsafe_term(kind, weight)`` patches ``shieldkit.shield_losses.shield_loss`` (the loss
``shield_update`` calls) while it is open; the logged statistics stay those of the paper's
loss. Run as a script, it trains with the term through the normal CLI (the run's
config.json does not record the term):

    .venv/bin/python reports/training/unsafe_terms.py blame_all 0.1 train gridworld ...
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from typing import Any

import torch

import shieldkit.shield_losses as shield_losses
from shieldkit.shield import LearnedShield, ShieldConfig

KINDS = ("yield", "blame_all")


@contextlib.contextmanager
def with_unsafe_term(kind: str, weight: float) -> Iterator[None]:
    """While open, ``shield_update`` trains on the paper's loss plus ``weight`` times the
    ``kind`` term (see the module docstring)."""
    if kind not in KINDS:
        raise SystemExit(f"unknown term {kind!r}; choose from {', '.join(KINDS)}")
    agents = slice(0, 1) if kind == "yield" else slice(None)
    paper_loss = shield_losses.shield_loss

    def loss(shield: LearnedShield, batch: Any, config: ShieldConfig) -> Any:
        value, stats = paper_loss(shield, batch, config)
        f = shield.individual_safety(batch.obs)
        taken = torch.gather(f, -1, batch.joint_actions.unsqueeze(-1)).squeeze(-1)
        per_sample = ((taken[:, agents] - config.eps_f) ** 2).sum(-1)
        term = torch.where(batch.unsafe, per_sample, torch.zeros_like(per_sample))
        return value + weight * term.mean(), stats

    shield_losses.shield_loss = loss  # type: ignore[assignment]
    try:
        yield
    finally:
        shield_losses.shield_loss = paper_loss  # type: ignore[assignment]


def main(argv: list[str]) -> int:
    from shieldkit.cli import main as cli_main

    if len(argv) < 3:
        raise SystemExit(__doc__)
    with with_unsafe_term(argv[0], float(argv[1])):
        return cli_main(argv[2:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
