"""Shielded MAPPO at fleet scale: the pair extraction, the adapted losses, the replay, files."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from shieldkit.envs.fleet import transition_tables, unsafe
from shieldkit.envs.maps import GoalDistances, load_map
from shieldkit.errors import ShieldFileError, ShieldkitError
from shieldkit.fleet_mappo import (
    AgentBatch,
    FleetMappoConfig,
    FleetPolicy,
    agent_gae,
    interacting_pairs,
    isolated_agents,
    pair_determinism_loss,
    pair_safety,
    pair_safety_loss,
    pair_unsafe,
    policy_loss,
)
from shieldkit.fleet_train import (
    PairReplay,
    load_policy,
    masked_sampler,
    progress_shaping,
    save_policy,
    step_rows,
)
from shieldkit.mappo import sample_actions
from tests.strategies import SEEDS

GRID = load_map("random-8-8-15")
FREE = np.flatnonzero(~GRID.walls.ravel())


def _state(seed: int, envs: int, agents: int) -> tuple[np.ndarray, np.ndarray]:
    """Distinct random free cells [B, K] and random actions [B, K]."""
    rng = np.random.default_rng(seed)
    cells = np.stack([rng.choice(FREE, agents, replace=False) for _ in range(envs)])
    return cells, rng.integers(0, 5, size=(envs, agents))


@settings(max_examples=60, deadline=None)
@given(seed=SEEDS, envs=st.integers(1, 3), agents=st.integers(1, 12))
def test_interacting_pairs_are_exactly_the_pairs_within_distance_two(
    seed: int, envs: int, agents: int
) -> None:
    cells, _ = _state(seed, envs, agents)
    got = {tuple(r) for r in interacting_pairs(cells, GRID.height, GRID.width).tolist()}
    want = set()
    for e in range(envs):
        for i, j in itertools.permutations(range(agents), 2):
            (ri, ci), (rj, cj) = (
                divmod(int(cells[e, i]), GRID.width),
                divmod(int(cells[e, j]), GRID.width),
            )
            d = (rj - ri, cj - ci)
            if 1 <= abs(d[0]) + abs(d[1]) <= 2 and (d[0] > 0 or (d[0] == 0 and d[1] > 0)):
                want.add((e, i, j))
    assert got == want


@settings(max_examples=60, deadline=None)
@given(seed=SEEDS, envs=st.integers(1, 3), agents=st.integers(2, 14))
def test_the_unsafe_pairs_mark_exactly_the_agents_the_env_finds_colliding(
    seed: int, envs: int, agents: int
) -> None:
    cells, acts = _state(seed, envs, agents)
    target, _ = transition_tables(GRID.walls)
    nxt = target[cells, acts]
    pairs = interacting_pairs(cells, GRID.height, GRID.width)
    bad = pairs[pair_unsafe(cells, nxt, pairs)]
    mine = np.zeros((envs, agents), dtype=bool)
    mine[bad[:, 0], bad[:, 1]] = True
    mine[bad[:, 0], bad[:, 2]] = True
    pos = np.stack(np.divmod(cells, GRID.width), axis=-1)
    truth = unsafe(pos, acts, np.zeros((envs, agents), bool), GRID.walls)
    assert np.array_equal(mine, truth.colliding)
    assert len(bad) == int(truth.pairs.sum())


def test_an_agent_is_isolated_exactly_when_it_is_in_no_pair() -> None:
    pairs = np.array([[0, 0, 2], [1, 1, 0]])
    alone = isolated_agents(pairs, 2, 3)
    assert alone.tolist() == [[False, True, False], [False, False, True]]


@settings(max_examples=50, deadline=None)
@given(seed=SEEDS, n=st.integers(1, 20))
def test_the_pair_safety_is_the_min_of_the_pair_and_its_gradient_reaches_only_the_weaker(
    seed: int, n: int
) -> None:
    g = torch.Generator().manual_seed(seed)
    f_i = torch.rand(n, generator=g).requires_grad_()
    f_j = torch.rand(n, generator=g).requires_grad_()
    partner = torch.rand(n, generator=g) < 0.6
    f = pair_safety(f_i, f_j, partner)
    want = torch.where(partner, torch.minimum(f_i, f_j), f_i)
    assert torch.equal(f, want)
    f.sum().backward()
    assert f_i.grad is not None and f_j.grad is not None
    # Each row's gradient goes to one of its own two entries, never to another row's agents.
    assert torch.equal(f_i.grad + f_j.grad, torch.ones(n))
    assert not bool(f_j.grad[~partner].any())


def test_the_pair_loss_pulls_an_unsafe_pair_to_eps_and_a_safe_one_to_one() -> None:
    f = torch.tensor([0.01, 1.0, 0.5])
    assert pair_safety_loss(f[:2], torch.tensor([True, False]), 0.01).item() == 0.0
    got = pair_safety_loss(f[2:], torch.tensor([True]), 0.01).item()
    assert got == pytest.approx(0.49**2)


def test_the_determinism_loss_counts_an_isolated_agent_once() -> None:
    f_i, f_j = torch.tensor([0.7]), torch.tensor([0.7])
    alone = pair_determinism_loss(f_i, f_j, torch.tensor([False]), 0.5, 0.01).item()
    pair = pair_determinism_loss(f_i, f_j, torch.tensor([True]), 0.5, 0.01).item()
    assert alone == pytest.approx(0.09)
    assert pair == pytest.approx(0.18)


@settings(max_examples=40, deadline=None)
@given(seed=SEEDS, n=st.integers(1, 30))
def test_the_masked_policy_never_samples_an_action_outside_the_shields_set(
    seed: int, n: int
) -> None:
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(n, 1, 5, generator=g) * 30
    mask = torch.rand(n, 1, 5, generator=g) < 0.4
    mask[..., 0] |= ~mask.any(-1)
    acts, logp = sample_actions(logits, mask, g)
    assert bool(mask.gather(-1, acts[..., None]).all())
    assert bool(torch.isfinite(logp).all())


def test_agent_gae_with_lambda_one_is_the_discounted_return_with_bootstrap() -> None:
    rewards = np.array([[1.0], [0.0], [2.0]], dtype=np.float32)
    values = np.zeros((3, 1), dtype=np.float32)
    nxt = np.array([[0.0], [0.0], [4.0]], dtype=np.float32)
    trunc = np.zeros((3, 1), dtype=bool)
    _adv, ret = agent_gae(rewards, values, nxt, trunc, 0.5, 1.0)
    assert ret[:, 0].tolist() == pytest.approx([1 + 0.25 * 2 + 0.125 * 4, 0.5 * 2 + 0.25 * 4, 4.0])
    cut = trunc.copy()
    cut[0, 0] = True
    adv2, _ = agent_gae(rewards, values, nxt, cut, 0.5, 1.0)
    assert adv2[0, 0] == pytest.approx(1.0)


def test_the_policy_loss_is_finite_and_has_gradients_for_actor_and_critic() -> None:
    torch.manual_seed(0)
    policy = FleetPolicy(11, 5, (8,))
    n = 16
    mask = torch.rand(n, 5) < 0.5
    mask[:, 0] = True
    batch = AgentBatch(
        torch.randint(0, 2, (n, 11), dtype=torch.uint8),
        torch.zeros(n, dtype=torch.int64),
        mask,
        torch.full((n,), -1.0),
        torch.randn(n),
        torch.randn(n),
    )
    loss, terms = policy_loss(policy, batch, FleetMappoConfig())
    loss.backward()
    assert np.isfinite(loss.item()) and set(terms) >= {"loss_ppo", "loss_us", "entropy"}
    assert all(p.grad is not None for p in policy.parameters())


def test_the_replay_keeps_the_newest_rows_when_full() -> None:
    replay = PairReplay(4)
    for start in (0, 3):
        n = np.arange(start, start + 3)
        replay.add(n, n % 5, n, n % 5, n % 2 == 0)
    assert replay.size == 4
    assert sorted(replay.code_i.tolist()) == [2, 3, 4, 5]


def test_step_rows_give_every_pair_once_and_every_isolated_agent_a_safe_row() -> None:
    # Two free cells side by side and one far from both.
    left = next(int(c) for c in FREE if c + 1 in FREE and c % GRID.width < GRID.width - 1)
    cells = np.array([[left, left + 1, int(FREE[-1])]])
    codes = np.array([[10, 11, 12]])
    acts = np.array([[4, 3, 0]])
    target, _ = transition_tables(GRID.walls)
    nxt = target[cells, acts]
    ci, _ai, cj, _aj, bad = step_rows(codes, acts, cells, nxt, GRID.walls.shape)
    pairs = interacting_pairs(cells, GRID.height, GRID.width)
    assert len(ci) == len(pairs) + int(isolated_agents(pairs, 1, 3).sum())
    assert not bad[len(pairs) :].any()
    assert (cj[len(pairs) :] == -1).all()


def test_a_policy_file_round_trips_and_a_foreign_file_is_refused(tmp_path) -> None:  # type: ignore[no-untyped-def]
    torch.manual_seed(1)
    policy = FleetPolicy(7, 5, (6, 4))
    path = save_policy(policy, tmp_path / "p.safetensors", 3)
    back, radius = load_policy(path)
    x = torch.rand(3, 7)
    assert radius == 3 and torch.equal(back.logits(x), policy.logits(x))
    (tmp_path / "junk.safetensors").write_bytes(b"not a file")
    with pytest.raises(ShieldFileError):
        load_policy(tmp_path / "junk.safetensors")


@pytest.mark.parametrize(
    "field, value",
    [
        ("agents", 0),
        ("rollout_steps", 0),
        ("eps_f", 0.7),
        ("gamma", 0.0),
        ("lr", -1.0),
        ("progress_reward", -0.1),
    ],
)
def test_a_bad_fleet_config_value_is_refused(field: str, value: float) -> None:
    with pytest.raises(ShieldkitError):
        FleetMappoConfig(**{field: value})  # type: ignore[arg-type]


@settings(max_examples=20, deadline=None)
@given(seed=SEEDS)
def test_the_progress_shaping_of_a_walk_telescopes_to_the_distance_gained(seed: int) -> None:
    grid = load_map("warehouse-4-2-2-1-1")
    target, _ = transition_tables(grid.walls)
    distances = GoalDistances(target)
    rng = np.random.default_rng(seed)
    free = np.flatnonzero(~grid.walls.ravel())
    goals = rng.choice(free, (2, 3))
    cells = rng.choice(free, (2, 3))
    start, total = cells.copy(), np.zeros((2, 3), np.float32)
    for _ in range(30):
        nxt = target[cells, rng.integers(0, 5, cells.shape)]
        step = progress_shaping(distances, goals, cells, nxt, 0.1)
        assert step.dtype == np.float32 and step.shape == (2, 3)
        # One move changes the distance by at most one cell; staying (or a wall) gains 0.
        assert (np.abs(step) <= 0.1 + 1e-6).all() and (step[nxt == cells] == 0).all()
        total += step
        cells = nxt
    d = np.array([[distances(int(g))[c] for g, c in zip(gr, cr)] for gr, cr in zip(goals, start)])
    e = np.array([[distances(int(g))[c] for g, c in zip(gr, cr)] for gr, cr in zip(goals, cells)])
    np.testing.assert_allclose(total, 0.1 * (d - e), atol=1e-4)


@settings(max_examples=20, deadline=None)
@given(seed=SEEDS)
def test_the_masked_sampler_acts_only_inside_each_allowed_set(seed: int) -> None:
    rng = np.random.default_rng(seed)
    allowed = rng.random((3, 4, 5)) < 0.4
    allowed[..., 0] = True  # stay is always allowed, as constraint (2) guarantees
    obs = rng.integers(0, 2, (3, 4, 16), dtype=np.uint8)
    act = masked_sampler(FleetPolicy(16, 5, (8,)), seed)
    actions = act(obs, allowed)
    assert actions.shape == (3, 4)
    assert np.take_along_axis(allowed, actions[..., None], axis=-1).all()
