"""MAPPO pieces: masked policy, PPO-Delta, L^US, GAE (Sections 3.2 and 4.2)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shieldkit import mappo
from shieldkit.config import MappoConfig
from shieldkit.errors import ShieldkitError
from shieldkit.mappo import (
    MappoPolicy,
    PolicyBatch,
    gae,
    logit_center_loss,
    mappo_update,
    masked_entropy,
    masked_log_probs,
    masked_logits,
    policy_logit_level,
    ppo_clip_loss,
    ppo_delta_loss,
    sample_actions,
    standardize,
    unsafe_logit_loss,
)

# -- masked policy ---------------------------------------------------------------------------


def test_masked_sampling_never_picks_a_disallowed_action() -> None:
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(4096, 3, 5, generator=gen) * 5
    # Make the disallowed actions the most attractive ones.
    mask = torch.rand(4096, 3, 5, generator=gen) < 0.4
    mask[..., 0] |= ~mask.any(dim=-1)
    logits = torch.where(mask, logits, logits + 1e4)
    actions, logp = sample_actions(logits, mask, gen)
    assert bool(mask.gather(-1, actions.unsqueeze(-1)).all())
    assert bool(torch.isfinite(logp).all())


def test_masked_sampling_covers_every_allowed_action() -> None:
    gen = torch.Generator().manual_seed(1)
    logits = torch.zeros(20000, 1, 5)
    mask = torch.tensor([True, False, True, False, True]).expand(20000, 1, 5)
    actions, _ = sample_actions(logits, mask, gen)
    counts = torch.bincount(actions.reshape(-1), minlength=5)
    assert counts[1] == 0 and counts[3] == 0
    assert all(abs(int(counts[a]) / 20000 - 1 / 3) < 0.02 for a in (0, 2, 4))


def test_masked_logits_are_minus_infinity_outside_the_mask() -> None:
    logits = torch.tensor([[1.0, 2.0, 3.0]])
    mask = torch.tensor([[True, False, True]])
    out = masked_logits(logits, mask)
    assert out[0, 1] == float("-inf") and out[0, 0] == 1.0 and out[0, 2] == 3.0


def test_an_all_false_mask_row_falls_back_to_the_unmasked_policy_without_nan() -> None:
    logits = torch.tensor([[0.5, -1.0, 2.0], [0.0, 1.0, 2.0]], requires_grad=True)
    mask = torch.tensor([[False, False, False], [True, False, False]])
    logp = masked_log_probs(logits, mask)
    assert torch.allclose(logp[0], torch.log_softmax(logits[0], -1))
    assert logp[1, 0] == 0.0
    ent = masked_entropy(logits, mask)
    (logp[:, 0].sum() + ent.sum()).backward()
    assert logits.grad is not None and bool(torch.isfinite(logits.grad).all())


finite_logits = st.floats(-1e4, 1e4, allow_nan=False, width=32)


@st.composite
def logits_and_mask(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    rows = draw(st.integers(1, 6))
    actions = draw(st.integers(2, 9))
    logits = draw(arrays(np.float32, (rows, actions), elements=finite_logits))
    mask = draw(arrays(np.bool_, (rows, actions)))
    pick = draw(arrays(np.int64, (rows,), elements=st.integers(0, actions - 1)))
    mask[np.arange(rows), pick] = True  # every row nonempty
    return logits, mask


@given(logits_and_mask())
def test_masked_policy_is_a_distribution_on_the_mask_with_finite_gradients(
    data: tuple[np.ndarray, np.ndarray],
) -> None:
    logits_np, mask_np = data
    logits = torch.from_numpy(logits_np).requires_grad_(True)
    mask = torch.from_numpy(mask_np)
    logp = masked_log_probs(logits, mask)
    probs = logp.exp()
    assert torch.allclose(probs.sum(-1), torch.ones(len(probs)), atol=1e-5)
    assert bool((probs[~mask] == 0).all())
    assert bool(torch.isfinite(logp[mask]).all())
    ent = masked_entropy(logits, mask)
    assert bool(torch.isfinite(ent).all()) and bool((ent >= -1e-6).all())
    allowed_logp = torch.where(mask, logp, torch.zeros_like(logp))
    (allowed_logp.sum() + ent.sum()).backward()
    assert logits.grad is not None and bool(torch.isfinite(logits.grad).all())


@given(logits_and_mask())
def test_masked_entropy_matches_the_entropy_of_the_renormalised_allowed_probabilities(
    data: tuple[np.ndarray, np.ndarray],
) -> None:
    logits_np, mask_np = data
    ent = masked_entropy(torch.from_numpy(logits_np), torch.from_numpy(mask_np)).numpy()
    for row in range(len(logits_np)):
        x = logits_np[row][mask_np[row]].astype(np.float64)
        p = np.exp(x - x.max())
        p /= p.sum()
        nz = p[p > 0]
        assert ent[row] == pytest.approx(-(nz * np.log(nz)).sum(), abs=1e-4)


# -- PPO-Delta ------------------------------------------------------------------------------


def _delta_grad(logits_row: list[float], action: int, advantage: float) -> torch.Tensor:
    logits = torch.tensor([[logits_row]], requires_grad=True)
    mask = torch.ones(1, 1, len(logits_row), dtype=torch.bool)
    actions = torch.tensor([[action]])
    logp_old = masked_log_probs(logits.detach(), mask)[:, :, action] - 0.05
    loss = ppo_delta_loss(
        logits, mask, actions, logp_old, torch.tensor([advantage]), clip=0.1, delta=20.0
    )
    loss.sum().backward()
    assert logits.grad is not None
    return logits.grad


def test_ppo_delta_stops_the_gradient_of_a_positive_advantage_on_a_logit_delta_above_the_min() -> (
    None
):
    assert torch.count_nonzero(_delta_grad([25.0, 0.0, 3.0], 0, 1.0)) == 0


def test_ppo_delta_stops_the_gradient_of_a_negative_advantage_on_a_logit_delta_below_the_max() -> (
    None
):
    assert torch.count_nonzero(_delta_grad([25.0, 0.0, 3.0], 1, -1.0)) == 0


def test_ppo_delta_keeps_the_gradient_in_every_other_case() -> None:
    # Gap above Delta but negative advantage; gap below Delta with either sign; A > 0 on the
    # low action of a wide gap (it may still rise).
    for row, action, adv in (
        ([25.0, 0.0, 3.0], 0, -1.0),
        ([25.0, 0.0, 3.0], 1, 1.0),
        ([10.0, 0.0, 3.0], 0, 1.0),
        ([10.0, 0.0, 3.0], 1, -1.0),
    ):
        grad = _delta_grad(row, action, adv)
        assert torch.count_nonzero(grad) > 0, (row, action, adv)


def test_ppo_delta_equals_the_ppo_loss_in_value_and_in_its_open_case_gradient() -> None:
    gen = torch.Generator().manual_seed(3)
    logits = (torch.randn(64, 2, 5, generator=gen) * 3).requires_grad_(True)
    mask = torch.ones(64, 2, 5, dtype=torch.bool)
    actions = torch.randint(0, 5, (64, 2), generator=gen)
    logp_all = masked_log_probs(logits, mask)
    logp_new = logp_all.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    logp_old = logp_new.detach() + 0.1 * torch.randn(64, 2, generator=gen)
    adv = torch.randn(64, generator=gen)
    delta_loss = ppo_delta_loss(logits, mask, actions, logp_old, adv, 0.1, 20.0)
    plain = ppo_clip_loss(logp_new, logp_old, adv[:, None].expand(64, 2), 0.1)
    assert torch.allclose(delta_loss, plain)
    g1 = torch.autograd.grad(delta_loss.sum(), logits, retain_graph=True)[0]
    g2 = torch.autograd.grad(plain.sum(), logits)[0]
    assert torch.allclose(g1, g2)  # all gaps < 20: no stop


def test_ppo_clip_loss_matches_a_scalar_transcription() -> None:
    for lp_new, lp_old, a in ((-1.0, -1.3, 2.0), (-1.0, -0.7, 2.0), (-0.2, -1.0, -1.5)):
        r = np.exp(lp_new - lp_old)
        expected = -min(r * a, float(np.clip(r, 0.9, 1.1)) * a)
        got = ppo_clip_loss(torch.tensor(lp_new), torch.tensor(lp_old), torch.tensor(a), 0.1)
        assert float(got) == pytest.approx(expected, rel=1e-5)


# -- L^US -----------------------------------------------------------------------------------


def test_unsafe_logit_loss_pulls_unsafe_logits_to_the_worst_safe_logit() -> None:
    logits = torch.tensor([[[4.0, 1.0, 3.0, -2.0, 6.0]]], requires_grad=True)
    mask = torch.tensor([[[True, False, True, False, False]]])  # worst safe logit = 3
    loss = unsafe_logit_loss(logits, mask)
    assert float(loss.detach()) == pytest.approx((1 - 3) ** 2 + (-2 - 3) ** 2 + (6 - 3) ** 2)
    loss.sum().backward()
    assert logits.grad is not None
    assert logits.grad[0, 0].tolist() == pytest.approx([0.0, -4.0, 0.0, -10.0, 6.0])
    # Descending it moves the unsafe logits onto 3 and leaves the safe ones alone.
    opt = torch.optim.SGD([logits], lr=0.1)
    for _ in range(200):
        opt.zero_grad()
        unsafe_logit_loss(logits, mask).sum().backward()
        opt.step()
    assert logits.detach()[0, 0].tolist() == pytest.approx([4.0, 3.0, 3.0, 3.0, 3.0], abs=1e-4)


def test_unsafe_logit_loss_is_zero_when_every_action_is_allowed_or_none_is() -> None:
    logits = torch.randn(3, 2, 5)
    assert float(unsafe_logit_loss(logits, torch.ones(3, 2, 5, dtype=torch.bool)).sum()) == 0
    assert float(unsafe_logit_loss(logits, torch.zeros(3, 2, 5, dtype=torch.bool)).sum()) == 0


# -- GAE ------------------------------------------------------------------------------------


def _reference_gae(
    rewards: list[float],
    values: list[float],
    next_values: list[float],
    terminated: list[bool],
    truncated: list[bool],
    gamma: float,
    lam: float,
) -> list[float]:
    """GAE of one environment with plain loops: a sum over the remaining steps of each episode."""
    steps = len(rewards)
    out = []
    for t in range(steps):
        total, weight = 0.0, 1.0
        for u in range(t, steps):
            bootstrap = 0.0 if terminated[u] else next_values[u]
            total += weight * (rewards[u] + gamma * bootstrap - values[u])
            if terminated[u] or truncated[u]:
                break
            weight *= gamma * lam
        out.append(total)
    return out


@given(
    st.integers(1, 25),
    st.integers(1, 3),
    st.sampled_from([1.0, 0.99]),
    st.sampled_from([0.95, 0.0, 1.0]),
    st.integers(0, 2**31 - 1),
)
def test_gae_matches_a_plain_python_reference(
    steps: int, envs: int, gamma: float, lam: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    rewards = rng.normal(size=(steps, envs)).astype(np.float32)
    values = rng.normal(size=(steps, envs)).astype(np.float32)
    next_values = rng.normal(size=(steps, envs)).astype(np.float32)
    terminated = rng.random((steps, envs)) < 0.15
    truncated = (rng.random((steps, envs)) < 0.15) & ~terminated
    adv, ret = gae(rewards, values, next_values, terminated, truncated, gamma, lam)
    for b in range(envs):
        expected = _reference_gae(
            rewards[:, b].tolist(),
            values[:, b].tolist(),
            next_values[:, b].tolist(),
            terminated[:, b].tolist(),
            truncated[:, b].tolist(),
            gamma,
            lam,
        )
        assert adv[:, b] == pytest.approx(expected, rel=1e-4, abs=1e-4)
    assert np.allclose(ret, adv + values)


def test_gae_bootstraps_a_truncation_but_not_a_termination() -> None:
    one = np.ones((1, 1), np.float32)
    zero = np.zeros((1, 1), np.float32)
    yes, no = np.ones((1, 1), bool), np.zeros((1, 1), bool)
    adv_trunc, _ = gae(zero, zero, 5 * one, no, yes)
    adv_term, _ = gae(zero, zero, 5 * one, yes, no)
    assert adv_trunc[0, 0] == 5.0 and adv_term[0, 0] == 0.0


# -- networks -------------------------------------------------------------------------------


def test_each_agent_has_its_own_actor_and_the_critic_reads_the_global_state() -> None:
    torch.manual_seed(0)
    policy = MappoPolicy(agents=3, obs_dim=7, state_dim=4, num_actions=5, hidden=(16, 16))
    obs = torch.rand(2, 1, 7).expand(2, 3, 7)  # the same observation for every agent
    logits = policy.actors(obs)
    assert logits.shape == (2, 3, 5)
    assert not torch.allclose(logits[:, 0], logits[:, 1])
    assert policy.critic(torch.rand(6, 4)).shape == (6,)


# -- advantage standardisation ----------------------------------------------------------------


def _segment(steps: int, envs: int, advantages: torch.Tensor) -> tuple[MappoPolicy, PolicyBatch]:
    torch.manual_seed(0)
    policy = MappoPolicy(agents=2, obs_dim=3, state_dim=4, num_actions=5, hidden=(8,))
    n = steps * envs
    batch = PolicyBatch(
        obs=torch.zeros(n, 2, 3, dtype=torch.uint8),
        state=torch.zeros(n, 4, dtype=torch.uint8),
        actions=torch.zeros(n, 2, dtype=torch.long),
        mask=torch.ones(n, 2, 5, dtype=torch.bool),
        logp_old=torch.full((n, 2), -float(np.log(5))),
        advantages=advantages,
        returns=torch.zeros(n),
    )
    return policy, batch


@pytest.mark.parametrize("scope", ["segment", "minibatch"])
def test_advantages_are_standardised_over_the_scope_the_config_names(
    scope: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A segment whose env 0 has advantage ~ +1 and env 1 ~ -1, with tiny noise: over the
    segment they standardise to about +-1; within a one-sequence minibatch only the noise is
    left, scaled up to unit variance."""
    steps, envs = 10, 2
    noise = 1e-6 * torch.randn(steps, envs, generator=torch.Generator().manual_seed(0))
    raw = (torch.tensor([1.0, -1.0]).expand(steps, envs) + noise).reshape(-1)
    policy, batch = _segment(steps, envs, raw)
    seen: list[tuple[torch.Tensor, bool]] = []

    def spy(
        policy: MappoPolicy, mb: PolicyBatch, config: MappoConfig, normalize: bool
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        seen.append((mb.advantages.clone(), normalize))
        return real(policy, mb, config, normalize)

    real = mappo.mappo_loss
    monkeypatch.setattr(mappo, "mappo_loss", spy)
    config = MappoConfig(hidden=(8,), updates=3, batch_sequences=1, advantage_scope=scope)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    mappo_update(policy, opt, batch, steps, envs, config, np.random.default_rng(0))
    assert len(seen) == 3
    for adv, normalize in seen:
        if scope == "segment":
            assert not normalize
            expected = float(standardize(raw).abs().max())  # 1 / sqrt(20 / 19), unbiased std
            assert torch.allclose(adv.abs(), torch.full_like(adv, expected), atol=1e-4)
        else:
            assert normalize
            assert float(adv.std()) < 1e-5


def test_mappo_config_rejects_an_unknown_advantage_scope() -> None:
    with pytest.raises(ShieldkitError, match="advantage_scope"):
        MappoConfig(advantage_scope="episode")


# -- logit centring (not in the paper) --------------------------------------------------------


@given(arrays(np.float32, (3, 2, 5), elements=st.floats(-50, 50, width=32)))
def test_logit_center_loss_moves_every_logit_of_a_row_alike_so_no_probability_changes(
    logits: np.ndarray,
) -> None:
    x = torch.from_numpy(logits.astype(np.float64)).requires_grad_(True)
    loss = logit_center_loss(x)
    expected = (x.detach().mean(dim=-1) ** 2).sum(dim=-1)
    torch.testing.assert_close(loss.detach(), expected)
    loss.sum().backward()
    assert x.grad is not None
    grad = x.grad
    torch.testing.assert_close(grad, grad[..., :1].expand_as(grad))
    stepped = x.detach() - 0.1 * grad
    torch.testing.assert_close(torch.softmax(stepped, -1), torch.softmax(x.detach(), -1))


def test_the_papers_losses_leave_the_logit_level_free_and_only_l_us_moves_it() -> None:
    """PPO and entropy gradients sum to zero over a row (softmax ignores shifts); L^US's do
    not, which is why the level can drift without ``center_coef``."""
    logits = torch.tensor([[[2.0, 0.5, -1.0, 0.0, 1.0]]], requires_grad=True)
    mask = torch.tensor([[[False, True, True, True, True]]])
    actions, logp_old = torch.tensor([[1]]), torch.tensor([[-1.5]])
    ppo = ppo_delta_loss(logits, mask, actions, logp_old, torch.tensor([1.0]), 0.1, 20.0).sum()
    entropy = masked_entropy(logits, mask).sum()
    us = unsafe_logit_loss(logits, mask).sum()
    row_sums = [float(torch.autograd.grad(loss, logits)[0].sum()) for loss in (ppo, entropy, us)]
    assert abs(row_sums[0]) < 1e-6 and abs(row_sums[1]) < 1e-6
    assert row_sums[2] == pytest.approx(2 * (2.0 - -1.0))


def test_mappo_config_rejects_a_negative_centring_coefficient() -> None:
    with pytest.raises(ShieldkitError, match="center_coef"):
        MappoConfig(center_coef=-0.1)


def test_mappo_loss_adds_the_centring_term_with_its_coefficient() -> None:
    policy, batch = _segment(4, 2, torch.linspace(-1.0, 1.0, 8))
    plain, plain_terms = mappo.mappo_loss(policy, batch, MappoConfig(hidden=(8,)), True)
    centred, terms = mappo.mappo_loss(
        policy, batch, MappoConfig(hidden=(8,), center_coef=0.5), True
    )
    assert "loss_center" not in plain_terms
    expected = logit_center_loss(policy.actors(batch.obs)).mean()
    torch.testing.assert_close(terms["loss_center"], expected.detach())
    torch.testing.assert_close(centred.detach(), (plain + 0.5 * expected).detach())


def test_the_policy_logit_level_is_the_percentiles_of_each_rows_mean_logit() -> None:
    rows = torch.arange(100, dtype=torch.float32).reshape(50, 2, 1)  # row means 0..99
    logits = rows + torch.tensor([-1.0, 0.0, 1.0])  # [50, 2, 3]: the spread changes no mean
    level = policy_logit_level(logits)
    assert level["policy_level_p50"] == pytest.approx(49.5)
    assert level["policy_level_p01"] == pytest.approx(0.99)
    shifted = policy_logit_level(logits - 1000.0)  # the softmax cannot see this drift
    assert shifted["policy_level_p50"] == pytest.approx(-950.5)
