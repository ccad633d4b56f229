"""Two extra shield-loss terms on unsafe transitions, tried in training_v6 and not adopted.

On an unsafe joint action, L^F's gradient reaches one agent only: the one whose F_i(s, a_i)
is the min (or D). These terms add ``weight`` times the mean over the minibatch of

- ``yield``: (F_1(s, a_1) - eps_F)^2 on unsafe transitions, so agent 1 is the one that
  gives way;
- ``blame_all``: sum_i (F_i(s, a_i) - eps_F)^2 on unsafe transitions, so every agent's
  network learns from every collision.

``loss_with_unsafe_term(kind, weight)`` is the paper's ``shield_loss`` plus the term, as a
loss function of its own; ``update_round`` is one shield update round with an explicit loss
function (the paper's minibatch draw), which ``offline_shield.py`` uses to retrain shields
with a term. Nothing in shieldkit is patched; the logged statistics stay those of the
paper's loss.

Training a whole run with a term needs shieldkit to take the loss as a hook (the trainer
calls ``shield_losses.shield_update``, which calls ``shield_loss``). Until it does, the online
runs of ``reports/training_v6/README.md`` are recreated with the earlier, patching version of
this script: ``git show aac60ff:reports/training/unsafe_terms.py > /tmp/unsafe_terms.py``, then
``.venv/bin/python /tmp/unsafe_terms.py blame_all 0.1 train gridworld ...``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from shieldkit.errors import NonFiniteError
from shieldkit.replay import ReplayBatch, ReplayBuffer
from shieldkit.shield import LearnedShield, ShieldConfig
from shieldkit.shield_losses import round_statistics, shield_loss, unsafe_priorities

KINDS = ("yield", "blame_all")

ShieldLoss = Callable[
    [LearnedShield, ReplayBatch, ShieldConfig], tuple[torch.Tensor, dict[str, float]]
]
"""A shield loss: (shield, minibatch, config) -> (scalar loss, statistics)."""


def loss_with_unsafe_term(kind: str, weight: float, base: ShieldLoss = shield_loss) -> ShieldLoss:
    """``base`` (the paper's ``shield_loss``, or another term's loss) plus ``weight`` times the
    ``kind`` term (see the module docstring); its statistics are those of ``base``."""
    if kind not in KINDS:
        raise ValueError(f"unknown term {kind!r}; choose from {', '.join(KINDS)}")
    agents = slice(0, 1) if kind == "yield" else slice(None)

    def loss(
        shield: LearnedShield, batch: ReplayBatch, config: ShieldConfig
    ) -> tuple[torch.Tensor, dict[str, float]]:
        value, stats = base(shield, batch, config)
        f = shield.individual_safety(batch.obs)
        taken = torch.gather(f, -1, batch.joint_actions.unsqueeze(-1)).squeeze(-1)
        per_sample = ((taken[:, agents] - config.eps_f) ** 2).sum(-1)
        term = torch.where(batch.unsafe, per_sample, torch.zeros_like(per_sample))
        return value + weight * term.mean(), stats

    return loss


def update_round(
    shield: LearnedShield,
    optimizer: torch.optim.Optimizer,
    buffer: ReplayBuffer,
    config: ShieldConfig,
    rng: np.random.Generator,
    loss: ShieldLoss = shield_loss,
) -> dict[str, float]:
    """One shield update round as ``shieldkit.shield_losses.shield_update`` runs it without a
    counterexample store (``updates_per_round`` Adam steps, minibatches drawn by
    ``unsafe_priorities`` once per round), on ``loss`` instead of the paper's. Returns the
    round's statistics as ``shield_update`` does (``round_statistics``)."""
    shield.train()
    totals: dict[str, float] = {}
    weights = unsafe_priorities(shield, buffer, config)
    for _ in range(config.updates_per_round):
        batch = buffer.sample(
            config.batch_sequences, config.sequence_length, rng, config.unsafe_fraction, weights
        ).to(shield.device)
        value, stats = loss(shield, batch, config)
        if not torch.isfinite(value):
            raise NonFiniteError(f"shield loss is not finite ({stats})")
        optimizer.zero_grad(set_to_none=True)
        value.backward()
        optimizer.step()
        for name, stat in stats.items():
            totals[name] = totals.get(name, 0.0) + stat
    return round_statistics(totals, config.updates_per_round)
