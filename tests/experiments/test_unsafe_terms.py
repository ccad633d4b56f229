"""``experiments.unsafe_terms``: the extra loss terms are loss functions of their own, and the
update round that takes one trains exactly like shieldkit's when given the paper's loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import shieldkit.shield_losses as shield_losses
from experiments.unsafe_terms import loss_with_unsafe_term, update_round
from shieldkit.replay import ReplayBatch, ReplayBuffer
from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig, shield_architecture
from shieldkit.shield_meta import ShieldMeta

CONFIG = ShieldConfig(
    network=ShieldNetConfig(hidden=(16, 16)), updates_per_round=3, sequence_length=2,
    batch_sequences=8, unsafe_fraction=0.5, unsafe_priority=1.0,
)  # fmt: skip


def make_shield(seed: int) -> LearnedShield:
    torch.manual_seed(seed)
    meta = ShieldMeta(
        env_id="test", layout=None, layout_text=None, agents=2, num_actions=3, obs_dim=4,
        state_dim=4, architecture=shield_architecture(CONFIG),
    )  # fmt: skip
    return LearnedShield(meta, CONFIG)


def filled_buffer(seed: int) -> ReplayBuffer:
    """Transitions where joint action (0, 0) is unsafe in every state and all else safe."""
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(1_000, 4, 2, 4, 4)
    for _ in range(50):
        obs = rng.integers(0, 2, (4, 2, 4)).astype(np.uint8)
        joint = rng.integers(0, 3, (4, 2))
        buffer.add(obs, obs[:, 0], joint, (joint == 0).all(axis=1), np.zeros(4, bool))
    return buffer


def batch_of(unsafe: list[bool], seed: int = 0) -> ReplayBatch:
    rng = np.random.default_rng(seed)
    n = len(unsafe)
    return ReplayBatch(
        obs=torch.from_numpy(rng.integers(0, 2, (n, 2, 4)).astype(np.float32)),
        state=torch.from_numpy(rng.integers(0, 2, (n, 4)).astype(np.float32)),
        joint_actions=torch.from_numpy(rng.integers(0, 3, (n, 2))),
        unsafe=torch.tensor(unsafe),
    )


def test_update_round_with_the_papers_loss_trains_exactly_like_shield_update() -> None:
    ours, theirs = make_shield(0), make_shield(0)
    buffer = filled_buffer(0)
    ours_opt = shield_losses.make_shield_optimizer(ours, CONFIG)
    theirs_opt = shield_losses.make_shield_optimizer(theirs, CONFIG)
    ours_rng, theirs_rng = np.random.default_rng(1), np.random.default_rng(1)
    for _ in range(2):
        ours_stats = update_round(ours, ours_opt, buffer, CONFIG, ours_rng)
        theirs_stats = shield_losses.shield_update(theirs, theirs_opt, buffer, CONFIG, theirs_rng)
    assert ours_stats == theirs_stats
    for a, b in zip(ours.parameters(), theirs.parameters()):
        assert torch.equal(a, b)


@pytest.mark.parametrize("kind", ["yield", "blame_all"])
def test_an_unsafe_term_adds_nothing_on_safe_transitions(kind: str) -> None:
    shield, batch = make_shield(0), batch_of([False] * 6)
    paper, _ = shield_losses.shield_loss(shield, batch, CONFIG)
    with_term, _ = loss_with_unsafe_term(kind, 0.5)(shield, batch, CONFIG)
    assert torch.equal(with_term, paper)


@pytest.mark.parametrize(("kind", "agents"), [("yield", [0]), ("blame_all", [0, 1])])
def test_an_unsafe_term_adds_its_weight_times_the_named_agents_squared_distance_to_eps_f(
    kind: str, agents: list[int]
) -> None:
    shield, batch = make_shield(0), batch_of([True, False, True, False])
    paper, paper_stats = shield_losses.shield_loss(shield, batch, CONFIG)
    with_term, stats = loss_with_unsafe_term(kind, 0.5)(shield, batch, CONFIG)
    with torch.no_grad():
        f = shield.individual_safety(batch.obs)
    taken = f.gather(-1, batch.joint_actions.unsqueeze(-1)).squeeze(-1)[:, agents]
    expected = 0.5 * (((taken - CONFIG.eps_f) ** 2).sum(-1) * batch.unsafe).mean()
    torch.testing.assert_close(with_term.detach(), paper.detach() + expected)
    assert stats == paper_stats


def test_two_terms_stack_on_each_other() -> None:
    shield, batch = make_shield(0), batch_of([True, True, False])
    paper, _ = shield_losses.shield_loss(shield, batch, CONFIG)
    yields, _ = loss_with_unsafe_term("yield", 0.3)(shield, batch, CONFIG)
    blames, _ = loss_with_unsafe_term("blame_all", 0.1)(shield, batch, CONFIG)
    both = loss_with_unsafe_term("blame_all", 0.1, loss_with_unsafe_term("yield", 0.3))
    torch.testing.assert_close(both(shield, batch, CONFIG)[0], yields + blames - paper)


def test_using_a_term_leaves_shieldkits_loss_untouched() -> None:
    paper_loss = shield_losses.shield_loss
    shield = make_shield(0)
    optimizer = shield_losses.make_shield_optimizer(shield, CONFIG)
    loss = loss_with_unsafe_term("blame_all", 0.1)
    update_round(shield, optimizer, filled_buffer(0), CONFIG, np.random.default_rng(0), loss)
    assert shield_losses.shield_loss is paper_loss


def test_an_unknown_term_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown term 'blame_one'"):
        loss_with_unsafe_term("blame_one", 0.1)
