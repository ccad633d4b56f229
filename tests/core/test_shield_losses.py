"""The shield losses of Section 4.1: transcriptions of each equation, and where gradients flow."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shieldkit.errors import NonFiniteError, ShieldkitError
from shieldkit.replay import ReplayBatch, ReplayBuffer
from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig, shield_architecture
from shieldkit.shield_losses import (
    PRIORITY_FLOOR,
    d_leak_loss,
    determinism_loss,
    make_shield_optimizer,
    mse_safety_loss,
    nonredundancy_loss,
    shield_loss,
    shield_update,
    unsafe_priorities,
)
from shieldkit.shield_meta import ShieldMeta
from tests.strategies import AGENTS, D_VALUE, SAFETY_VALUE, SEEDS

SMALL = ShieldConfig(network=ShieldNetConfig(hidden=(16, 16)))


def make_shield(agents: int, actions: int, obs_dim: int, seed: int) -> LearnedShield:
    torch.manual_seed(seed)
    meta = ShieldMeta(
        env_id="test", layout=None, layout_text=None, agents=agents, num_actions=actions,
        obs_dim=obs_dim, state_dim=obs_dim, architecture=shield_architecture(SMALL),
    )  # fmt: skip
    return LearnedShield(meta, SMALL)


def random_batch(n: int, k: int, a: int, obs_dim: int, seed: int) -> ReplayBatch:
    rng = np.random.default_rng(seed)
    return ReplayBatch(
        obs=torch.from_numpy(rng.integers(0, 2, (n, k, obs_dim)).astype(np.float32)),
        state=torch.from_numpy(rng.integers(0, 2, (n, obs_dim)).astype(np.float32)),
        joint_actions=torch.from_numpy(rng.integers(0, a, (n, k))),
        unsafe=torch.from_numpy(rng.random(n) < 0.3),
    )


@st.composite
def loss_inputs(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(f_taken [N, K] in [0, 1], d [N], unsafe [N]) as float32."""
    n = draw(st.integers(min_value=1, max_value=6))
    k = draw(AGENTS)
    f = draw(arrays(np.float32, (n, k), elements=SAFETY_VALUE))
    d = draw(arrays(np.float32, (n,), elements=D_VALUE))
    unsafe = draw(arrays(np.bool_, (n,)))
    return f, d, unsafe


# Scalar transcriptions of the equations of Section 4.1, one sample at a time, in Python floats.


def scalar_round(x: float, t: float, eps: float) -> float:
    return 1.0 if x > t else eps


def scalar_l_f(f_joint: float, unsafe: bool, eps: float) -> float:
    return (f_joint - (eps if unsafe else 1.0)) ** 2


def scalar_l_det(f_row: list[float], t: float, eps: float) -> float:
    return sum((x - scalar_round(x, t, eps)) ** 2 for x in f_row)


def scalar_l_nr(f_row: list[float], d: float) -> float:
    return (max(1.0, min(f_row) + d) - 1.0) ** 2


@given(loss_inputs())
def test_mse_safety_loss_equals_its_equation(inputs: tuple[np.ndarray, ...]) -> None:
    f, d, unsafe = inputs
    joint = np.maximum(d, f.min(axis=1)).astype(np.float64)
    target = np.where(unsafe, 0.01, 1.0)
    got = mse_safety_loss(torch.from_numpy(joint), torch.from_numpy(target), reduction="none")
    expected = [scalar_l_f(float(j), bool(u), 0.01) for j, u in zip(joint, unsafe)]
    assert got.tolist() == pytest.approx(expected, rel=1e-12, abs=1e-12)
    mean = mse_safety_loss(torch.from_numpy(joint), torch.from_numpy(target))
    assert float(mean) == pytest.approx(sum(expected) / len(expected), rel=1e-12, abs=1e-12)


@given(loss_inputs(), st.sampled_from([0.5, 0.3, 0.9]))
def test_determinism_loss_equals_its_equation(inputs: tuple[np.ndarray, ...], t: float) -> None:
    f = inputs[0].astype(np.float64)
    got = determinism_loss(torch.from_numpy(f), t, 0.01, reduction="none")
    expected = [scalar_l_det([float(x) for x in row], t, 0.01) for row in f]
    assert got.tolist() == pytest.approx(expected, rel=1e-12, abs=1e-12)


@given(loss_inputs())
def test_nonredundancy_loss_equals_its_equation(inputs: tuple[np.ndarray, ...]) -> None:
    f, d, _ = (x.astype(np.float64) for x in inputs)
    got = nonredundancy_loss(torch.from_numpy(f), torch.from_numpy(d), reduction="none")
    expected = [scalar_l_nr([float(x) for x in row], float(di)) for row, di in zip(f, d)]
    assert got.tolist() == pytest.approx(expected, rel=1e-9, abs=1e-9)


@given(SEEDS, AGENTS, st.integers(min_value=2, max_value=9))
def test_complete_shield_loss_equals_its_equation_on_a_random_shield(
    seed: int, k: int, a: int
) -> None:
    shield = make_shield(k, a, 5, seed)
    batch = random_batch(12, k, a, 5, seed)
    loss, stats = shield_loss(shield, batch, SMALL)
    with torch.no_grad():
        mixed, f_taken, d = shield.joint_terms(batch.obs, batch.state, batch.joint_actions)
    total = 0.0
    for n in range(12):
        row = [float(x) for x in f_taken[n]]
        total += (
            scalar_l_f(float(mixed[n]), bool(batch.unsafe[n]), SMALL.eps_f)
            + SMALL.alpha_det * scalar_l_det(row, SMALL.network.threshold, SMALL.eps_f)
            + SMALL.alpha_nr * scalar_l_nr(row, float(d[n]))
        )
    assert float(loss.detach()) == pytest.approx(total / 12, rel=1e-5, abs=1e-7)
    assert stats["shield_loss"] == pytest.approx(float(loss.detach()))
    assert stats["shield_labelled_unsafe"] == pytest.approx(float(batch.unsafe.float().mean()))
    predicted_safe = float((mixed > SMALL.network.threshold).float().mean())
    assert stats["shield_predicted_safe"] == pytest.approx(predicted_safe)
    assert 0.0 < stats["shield_allowed_fraction"] <= 1.0


@given(loss_inputs())
def test_d_leak_loss_is_the_safe_samples_l_f_where_d_is_below_the_min_and_its_gradient_goes_to_d(
    inputs: tuple[np.ndarray, ...],
) -> None:
    f_np, d_np = (x.astype(np.float64) for x in inputs[:2])
    unsafe_np = inputs[2]
    f = torch.from_numpy(f_np).requires_grad_(True)
    d = torch.from_numpy(d_np).requires_grad_(True)
    unsafe = torch.from_numpy(unsafe_np)
    mixed = torch.maximum(d, f.min(dim=-1).values)
    got = d_leak_loss(mixed, f, d, unsafe, reduction="none")
    least = f_np.min(axis=1)
    leaking = ~unsafe_np & (d_np < least)
    expected = np.where(leaking, (np.maximum(d_np, least) - 1.0) ** 2, 0.0)
    assert got.tolist() == pytest.approx(expected.tolist(), rel=1e-9, abs=1e-9)
    got.sum().backward()
    assert f.grad is None or f.grad.abs().sum() == 0.0
    assert d.grad is not None
    expected_grad = np.where(leaking, 2.0 * (least - 1.0), 0.0)
    assert d.grad.tolist() == pytest.approx(expected_grad.tolist(), rel=1e-9, abs=1e-9)


def test_d_leak_adds_its_coefficient_times_d_leak_loss_to_the_papers_complete_loss() -> None:
    shield = make_shield(2, 5, 5, 0)
    batch = random_batch(12, 2, 5, 5, 0)
    paper, _ = shield_loss(shield, batch, SMALL)
    leaky, _ = shield_loss(
        shield, batch, ShieldConfig(network=ShieldNetConfig(hidden=(16, 16)), d_leak=0.5)
    )
    with torch.no_grad():
        mixed, f_taken, d = shield.joint_terms(batch.obs, batch.state, batch.joint_actions)
        extra = d_leak_loss(mixed, f_taken, d, batch.unsafe)
    assert float(leaky.detach()) == pytest.approx(
        float(paper.detach()) + 0.5 * float(extra), rel=1e-6
    )


def test_shield_config_rejects_a_negative_d_leak() -> None:
    with pytest.raises(ShieldkitError, match="d_leak"):
        ShieldConfig(d_leak=-0.1)


def test_determinism_loss_has_no_gradient_through_round() -> None:
    f = torch.tensor([[0.2, 0.7], [0.5, 0.95]], dtype=torch.float64, requires_grad=True)
    determinism_loss(f, 0.5, 0.01, reduction="sum").backward()
    rounded = torch.tensor([[0.01, 1.0], [0.01, 1.0]], dtype=torch.float64)
    assert f.grad is not None
    torch.testing.assert_close(f.grad, 2 * (f.detach() - rounded))


def test_nonredundancy_loss_sends_gradient_to_d_only_through_the_clamp() -> None:
    f = torch.tensor([[0.9, 1.0], [0.2, 0.6], [1.0, 1.0]], dtype=torch.float64, requires_grad=True)
    d = torch.tensor([0.5, 0.3, 1.0], dtype=torch.float64, requires_grad=True)
    nonredundancy_loss(f, d, reduction="sum").backward()
    assert f.grad is None  # STOPGRAD(min_i F_i): F_i is not in the graph of L^nr
    assert d.grad is not None
    # Row 0: min 0.9 + 0.5 > 1 -> 2 * 0.4; row 1: 0.2 + 0.3 < 1, clamped; row 2: 2 * 1.
    torch.testing.assert_close(d.grad, torch.tensor([0.8, 0.0, 2.0], dtype=torch.float64))


def test_mse_loss_gradient_reaches_only_the_extreme_agent_of_the_min() -> None:
    shield = make_shield(3, 4, 5, 0)
    batch = random_batch(1, 3, 4, 5, 0)
    batch = ReplayBatch(batch.obs, batch.state, batch.joint_actions, torch.tensor([True]))
    f = shield.individual_safety(batch.obs)
    f.retain_grad()
    f_taken = torch.gather(f, -1, batch.joint_actions.unsqueeze(-1)).squeeze(-1)
    d = torch.tensor([-5.0])  # D far below the min, so the min decides F
    from shieldkit.shield import mix_safety

    mse_safety_loss(mix_safety(d, f_taken), torch.tensor([0.01])).backward()
    assert f.grad is not None
    nonzero = (f.grad != 0).nonzero().tolist()
    argmin = int(torch.argmin(f_taken[0]))
    assert nonzero == [[0, argmin, int(batch.joint_actions[0, argmin])]]


@pytest.mark.parametrize(("rule", "agents_trained"), [("first", [0]), ("split", [0, 1, 2])])
def test_an_unsafe_joint_action_of_most_safe_actions_trains_the_agents_min_gradient_names(
    rule: str, agents_trained: list[int]
) -> None:
    """Every agent takes its argmax action, so all three F_i are 1.0 exactly: the paper's loss
    reaches agent 0's network alone under ``first`` and every agent's under ``split``."""
    config = dataclasses.replace(
        SMALL, network=dataclasses.replace(SMALL.network, min_gradient=rule)
    )
    shield = make_shield(3, 4, 5, 0)
    shield = LearnedShield(shield.meta, config)
    batch = random_batch(1, 3, 4, 5, 0)
    with torch.no_grad():
        most_safe = torch.argmax(shield.individual_logits(batch.obs), dim=-1)
    batch = ReplayBatch(batch.obs, batch.state, most_safe, torch.tensor([True]))
    with torch.no_grad():
        shield.joint[-1].bias.fill_(-10.0)  # D far below the min, so the min decides F
    loss, _ = shield_loss(shield, batch, config)
    loss.backward()
    last = list(shield.individual.modules())[-1]
    assert last.bias.grad is not None
    trained = [i for i in range(3) if last.bias.grad[i].abs().sum() > 0]
    assert trained == agents_trained


@given(SEEDS)
def test_targeting_every_agent_gives_exactly_the_loss_and_gradients_of_no_targets(
    seed: int,
) -> None:
    shield = make_shield(2, 4, 5, seed)
    batch = random_batch(12, 2, 4, 5, seed)
    named = dataclasses.replace(batch, target_agents=torch.ones(12, 2, dtype=torch.bool))
    grads = []
    for b in (batch, named):
        shield.zero_grad()
        loss, _ = shield_loss(shield, b, SMALL)
        loss.backward()
        grads.append([p.grad.clone() for p in shield.parameters() if p.grad is not None])
        if b is batch:
            first_loss = loss.detach()
    assert torch.equal(first_loss, loss.detach())
    assert all(torch.equal(a, b) for a, b in zip(grads[0], grads[1], strict=True))


def test_an_unsafe_target_never_reaches_an_agent_the_row_does_not_name() -> None:
    """Agent 2 only completes the joint action (its F_2 is the lowest of the three, so the
    paper's min would send it the whole gradient); the row names agents 0 and 1."""
    shield = make_shield(3, 4, 5, 0)
    batch = random_batch(1, 3, 4, 5, 0)
    with torch.no_grad():
        f = shield.individual_safety(batch.obs)[0]
        shield.joint[-1].bias.fill_(-10.0)  # D far below the min, so the min decides F
    order = torch.argsort(f, dim=-1, descending=True)
    joint = torch.tensor([[int(order[0, 0]), int(order[1, 0]), int(order[2, 1])]])
    named = ReplayBatch(
        batch.obs, batch.state, joint, torch.tensor([True]),
        target_agents=torch.tensor([[True, True, False]]),
    )  # fmt: skip
    # Without L^det, whose own gradient reaches every agent's F_i off 1 and eps_F.
    loss, _ = shield_loss(shield, named, dataclasses.replace(SMALL, alpha_det=0.0))
    loss.backward()
    last = list(shield.individual.modules())[-1]
    assert last.bias.grad is not None
    assert last.bias.grad[2].abs().sum() == 0 and last.bias.grad[:2].abs().sum() > 0


def test_reductions_mean_sum_and_none_agree() -> None:
    f = torch.rand(7, 3, generator=torch.Generator().manual_seed(0))
    d = torch.randn(7, generator=torch.Generator().manual_seed(1))
    per = nonredundancy_loss(f, d, reduction="none")
    assert per.shape == (7,)
    torch.testing.assert_close(nonredundancy_loss(f, d, reduction="sum"), per.sum())
    torch.testing.assert_close(nonredundancy_loss(f, d), per.mean())


def filled_buffer(seed: int, k: int = 2, a: int = 3, obs_dim: int = 4) -> ReplayBuffer:
    """Transitions where joint action (0, ..., 0) is unsafe in every state and all else safe."""
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(10_000, 4, k, obs_dim, obs_dim)
    for _ in range(200):
        obs = rng.integers(0, 2, (4, k, obs_dim)).astype(np.uint8)
        joint = rng.integers(0, a, (4, k))
        buffer.add(obs, obs[:, 0], joint, (joint == 0).all(axis=1), np.zeros(4, bool))
    return buffer


@pytest.mark.parametrize("stopgrad", [True, False])
def test_shield_update_runs_the_configured_steps_and_lowers_the_loss(stopgrad: bool) -> None:
    config = ShieldConfig(
        network=ShieldNetConfig(hidden=(32, 32), stopgrad_denominator=stopgrad), lr=1e-3,
        updates_per_round=20, sequence_length=1, batch_sequences=64, unsafe_fraction=0.5,
    )  # fmt: skip
    torch.manual_seed(0)
    meta = ShieldMeta(
        env_id="test", layout=None, layout_text=None, agents=2, num_actions=3, obs_dim=4,
        state_dim=4, architecture=shield_architecture(config),
    )  # fmt: skip
    shield = LearnedShield(meta, config)
    optimizer = make_shield_optimizer(shield, config)
    buffer = filled_buffer(0)
    held_out = buffer.sample(64, 1, np.random.default_rng(99), unsafe_fraction=0.5)
    before = float(shield_loss(shield, held_out, config)[0].detach())
    rng = np.random.default_rng(0)
    for _ in range(3):
        stats = shield_update(shield, optimizer, buffer, config, rng)
    after = float(shield_loss(shield, held_out, config)[0].detach())
    steps = {int(state["step"]) for state in optimizer.state.values()}
    assert steps == {3 * 20} and stats["shield_updates"] == 20
    assert after < 0.7 * before
    assert all(math.isfinite(v) for v in stats.values())


def test_shield_update_raises_non_finite_error_on_a_nan_loss() -> None:
    config = ShieldConfig(network=ShieldNetConfig(hidden=(8,)), updates_per_round=1)
    meta = ShieldMeta(
        env_id="test", layout=None, layout_text=None, agents=2, num_actions=3, obs_dim=4,
        state_dim=4, architecture=shield_architecture(config),
    )  # fmt: skip
    shield = LearnedShield(meta, config)
    with torch.no_grad():
        first = shield.joint[0]
        assert isinstance(first, torch.nn.Linear)
        first.bias.fill_(float("nan"))
    optimizer = make_shield_optimizer(shield, config)
    with pytest.raises(NonFiniteError, match="shield loss"):
        shield_update(shield, optimizer, filled_buffer(1), config, np.random.default_rng(0))


def test_unsafe_priorities_are_each_held_unsafe_transitions_loss_plus_floor_to_alpha() -> None:
    config = ShieldConfig(
        network=ShieldNetConfig(hidden=(16, 16)), unsafe_fraction=0.5, unsafe_priority=0.6
    )
    shield = make_shield(2, 3, 4, seed=0)
    buffer = filled_buffer(2)
    weights = unsafe_priorities(shield, buffer, config, chunk=7)
    envs, steps = buffer.unsafe_steps()
    batch = buffer.gather(envs, steps)
    F, _, _ = shield.joint_terms(batch.obs, batch.state, batch.joint_actions)
    expected = ((F.detach().double() - config.eps_f) ** 2 + PRIORITY_FLOOR) ** 0.6
    assert weights is not None and weights.shape == (envs.size,)
    np.testing.assert_allclose(weights, expected.numpy(), rtol=1e-6)


def test_unsafe_priorities_are_none_when_sampling_is_uniform() -> None:
    shield = make_shield(2, 3, 4, seed=0)
    buffer = filled_buffer(2)
    assert unsafe_priorities(shield, buffer, ShieldConfig(unsafe_fraction=0.5)) is None
    assert unsafe_priorities(shield, buffer, ShieldConfig(unsafe_priority=1.0)) is None


def _with_unsafe(batch: ReplayBatch, unsafe: list[bool]) -> ReplayBatch:
    return ReplayBatch(batch.obs, batch.state, batch.joint_actions, torch.tensor(unsafe))


def test_the_false_safe_rate_of_a_batch_without_unsafe_rows_is_nan_not_zero() -> None:
    shield = make_shield(2, 3, 4, seed=0)
    batch = _with_unsafe(random_batch(6, 2, 3, 4, seed=1), [False] * 6)
    _, stats = shield_loss(shield, batch, SMALL)
    assert math.isnan(stats["shield_false_safe"])
    assert stats["shield_unsafe_rows"] == 0 and stats["shield_false_safe_rows"] == 0


def test_the_false_safe_rate_of_a_batch_with_unsafe_rows_is_their_share_rated_safe() -> None:
    shield = make_shield(2, 3, 4, seed=0)
    batch = _with_unsafe(random_batch(6, 2, 3, 4, seed=1), [True, True, True, False, False, True])
    F, _, _ = shield.joint_terms(batch.obs, batch.state, batch.joint_actions)
    rated_safe = int(((F > SMALL.network.threshold) & batch.unsafe).sum())
    _, stats = shield_loss(shield, batch, SMALL)
    assert stats["shield_unsafe_rows"] == 4 and stats["shield_false_safe_rows"] == rated_safe
    assert stats["shield_false_safe"] == pytest.approx(rated_safe / 4)


def test_a_rounds_false_safe_rate_sums_the_counts_instead_of_averaging_minibatch_ratios(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import shieldkit.shield_losses as losses

    cfg = ShieldConfig(network=ShieldNetConfig(hidden=(16, 16)), updates_per_round=2, lr=0.0)
    shield = make_shield(2, 3, 4, seed=0)
    # A shield that rates everything safe: F = max(D, min F_i) with D huge.
    with torch.no_grad():
        last = [m for m in shield.joint.modules() if isinstance(m, torch.nn.Linear)][-1]
        last.bias.fill_(100.0)
    base = random_batch(6, 2, 3, 4, seed=1)
    batches = iter([_with_unsafe(base, [False] * 6), _with_unsafe(base, [True] * 3 + [False] * 3)])
    monkeypatch.setattr(losses, "sample_minibatch", lambda *a, **k: next(batches))
    opt = torch.optim.SGD(shield.parameters(), lr=0.0)
    stats = shield_update(shield, opt, filled_buffer(0), cfg, np.random.default_rng(0))
    # Every unsafe row of the round was rated safe: 1.0, where the old mean of ratios gave 0.5.
    assert stats["shield_false_safe"] == 1.0 and stats["shield_unsafe_rows"] == 3
    batches = iter([_with_unsafe(base, [False] * 6)] * 2)
    stats = shield_update(shield, opt, filled_buffer(0), cfg, np.random.default_rng(0))
    assert math.isnan(stats["shield_false_safe"])


def test_the_diagnostics_rate_every_held_unsafe_transition_and_report_logit_percentiles() -> None:
    from shieldkit.shield_losses import DIAGNOSTIC_COLUMNS, shield_diagnostics

    shield = make_shield(2, 3, 4, seed=0)
    buffer = filled_buffer(0)
    envs, steps = buffer.unsafe_steps()
    held = buffer.gather(envs, steps)
    F, _, _ = shield.joint_terms(held.obs, held.state, held.joint_actions)
    diag = shield_diagnostics(shield, buffer, SMALL, chunk=3)
    assert set(diag) == set(DIAGNOSTIC_COLUMNS)
    assert diag["unsafe_held"] == envs.size > 0
    assert diag["false_safe_held"] == pytest.approx(
        float((F > SMALL.network.threshold).double().mean())
    )
    assert diag["logit_p01"] <= diag["logit_p50"] <= diag["logit_p99"] <= diag["logit_absmax"]
    assert 0.0 <= diag["d_max_share"] <= 1.0
