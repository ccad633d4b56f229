"""The shield's equations and architectural guarantees (Sections 3.1, 4.1 of the paper)."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
import torch
from hypothesis import example, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shieldkit.errors import NonFiniteError, ShieldkitError
from shieldkit.nets import GroupedLinear
from shieldkit.shield import (
    LearnedShield,
    ShieldConfig,
    ShieldNetConfig,
    allowed_actions,
    mix_safety,
    normalized_safety,
    round_safety,
    safety_target,
    shield_architecture,
)
from shieldkit.shield_meta import ShieldMeta
from shieldkit.testing import check_shield
from tests.strategies import (
    ACTIONS,
    AGENTS,
    D_VALUE,
    SAFETY_VALUE,
    SEEDS,
    logits_arrays,
    shield_sizes,
    uniform_rows,
)

SMALL = ShieldConfig(network=ShieldNetConfig(hidden=(16, 16)))


def make_shield(
    agents: int, actions: int, obs_dim: int, seed: int, config: ShieldConfig = SMALL
) -> LearnedShield:
    torch.manual_seed(seed)
    meta = ShieldMeta(
        env_id="test", layout=None, layout_text=None, agents=agents, num_actions=actions,
        obs_dim=obs_dim, state_dim=obs_dim, threshold=config.network.threshold,
        architecture=shield_architecture(config),
    )  # fmt: skip
    return LearnedShield(meta, config)


# --- F_i: the normalisation (Section 3.1.2) and constraint (2) ---------------------------------


@given(logits_arrays())
@example(np.full((1, 1, 2), -104.0, np.float32))
@example(np.full((1, 2, 3), -1e4, np.float32))
@example(np.array([[[-1e4, 1e4, -104.0, 0.0]]], np.float32))
@example(np.array([[[-104.0, -103.9, -110.0]]], np.float32))
def test_normalized_safety_is_exactly_one_at_the_largest_logit_and_in_unit_interval(
    logits: np.ndarray,
) -> None:
    f = normalized_safety(torch.from_numpy(logits)).numpy()
    assert f.dtype == np.float32
    assert not np.isnan(f).any()
    assert (f >= 0.0).all() and (f <= 1.0).all()
    assert (f.max(axis=-1) == np.float32(1.0)).all()
    top = np.argmax(logits, axis=-1)[..., None]
    assert (np.take_along_axis(f, top, axis=-1) == np.float32(1.0)).all()


@given(logits_arrays(), st.floats(min_value=0.0, max_value=1.0, exclude_max=True, width=32))
def test_allowed_sets_are_never_empty_for_any_threshold_below_one(
    logits: np.ndarray, threshold: float
) -> None:
    """Constraint (2): for every agent and state some action has F_i > t."""
    allowed = allowed_actions(normalized_safety(torch.from_numpy(logits)), threshold)
    assert allowed.any(dim=-1).all()


@given(uniform_rows())
def test_normalized_safety_of_equal_logits_allows_every_action(logits: np.ndarray) -> None:
    f = normalized_safety(torch.from_numpy(logits))
    assert (f == 1.0).all()


@given(arrays(np.float64, (3, 6), elements=st.floats(min_value=-60.0, max_value=60.0)))
def test_normalized_safety_equals_softplus_over_its_max_where_softplus_is_representable(
    logits: np.ndarray,
) -> None:
    x = torch.from_numpy(logits)
    p = torch.nn.functional.softplus(x)
    naive = p / p.max(dim=-1, keepdim=True).values
    # Below -20, log softplus(x) is taken as x; the relative error of that is
    # -log(log1p(e^x) / e^x) <= e^x / 2 < 1.1e-9, so the ratio agrees to 2.2e-9.
    torch.testing.assert_close(normalized_safety(x), naive, rtol=2.5e-9, atol=1e-12)


def test_normalized_safety_keeps_the_ratio_when_softplus_underflows_to_zero() -> None:
    logits = torch.tensor([[-200.0, -201.0, -1e4]], dtype=torch.float32)
    assert (torch.nn.functional.softplus(logits) == 0).all()  # the naive 0 / 0 case
    f = normalized_safety(logits)
    expected = torch.tensor([[1.0, float(np.exp(-1.0)), 0.0]])
    torch.testing.assert_close(f, expected)


def test_normalized_safety_saturates_infinities_and_propagates_nan_to_the_whole_row() -> None:
    inf = float("inf")
    logits = torch.tensor([[inf, 0.0, -inf], [-inf, -inf, -inf], [1.0, float("nan"), 2.0]])
    f = normalized_safety(logits)
    assert f[0].tolist() == pytest.approx([1.0, 0.0, 0.0], abs=1e-30)
    assert f[1].tolist() == [1.0, 1.0, 1.0]
    assert torch.isnan(f[2]).all()


def test_normalisation_denominator_is_cut_from_the_graph() -> None:
    """Footnote 2: dF_a/dx_b = 0 for a != b, and dF_a/dx_a = softplus'(x_a) / max softplus."""
    x = torch.tensor([[-30.0, 1.0, 2.0, -150.0]], dtype=torch.float64)
    jac = torch.autograd.functional.jacobian(normalized_safety, x).squeeze(2).squeeze(0)
    off_diagonal = jac - torch.diag(torch.diagonal(jac))
    assert (off_diagonal == 0).all()
    p_max = torch.nn.functional.softplus(x).max()
    expected = torch.sigmoid(x[0]) / p_max
    torch.testing.assert_close(torch.diagonal(jac), expected, rtol=1e-6, atol=1e-300)


@given(logits_arrays())
def test_normalisation_gradients_are_finite_for_extreme_logits(logits: np.ndarray) -> None:
    x = torch.from_numpy(logits).requires_grad_(True)
    normalized_safety(x).sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


# --- F: the IGS mixing (Section 3.1.1, Theorem 2) ------------------------------------------------


@st.composite
def mixing_inputs(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    b = draw(st.integers(min_value=1, max_value=6))
    k = draw(AGENTS)
    d = draw(arrays(np.float32, (b,), elements=D_VALUE))
    f = draw(arrays(np.float32, (b, k), elements=SAFETY_VALUE))
    return d, f


@given(mixing_inputs())
def test_mixing_satisfies_igs_some_agent_is_at_most_the_joint_safety(
    inputs: tuple[np.ndarray, np.ndarray],
) -> None:
    """Definition 6 / Theorem 2: for every joint action some F_i(s, a_i) <= F(s, a)."""
    d, f = inputs
    mixed = mix_safety(torch.from_numpy(d), torch.from_numpy(f)).numpy()
    assert (f <= mixed[:, None]).any(axis=1).all()
    np.testing.assert_array_equal(mixed, np.maximum(d, f.min(axis=1)))


@given(shield_sizes(), SEEDS, st.floats(min_value=1.0, max_value=1e4))
def test_learned_shield_satisfies_igs_for_every_joint_action(
    sizes: tuple[int, int, int], seed: int, weight_scale: float
) -> None:
    k, a, obs_dim = sizes
    shield = make_shield(k, a, obs_dim, seed)
    with torch.no_grad():
        for p in shield.parameters():
            p.mul_(weight_scale)  # drives the logits to extreme values
    rng = np.random.default_rng(seed)
    joint = np.array(list(itertools.product(range(a), repeat=k)))
    if len(joint) > 512:
        joint = joint[rng.choice(len(joint), 512, replace=False)]
    obs = torch.from_numpy(rng.integers(0, 2, (1, k, obs_dim)).astype(np.float32))
    obs = obs.expand(len(joint), k, obs_dim)
    state = obs[:, 0]
    with torch.no_grad():
        mixed, f_taken, _ = shield.joint_terms(obs, state, torch.from_numpy(joint))
    assert torch.isfinite(f_taken).all()
    assert (f_taken <= mixed[:, None]).any(dim=1).all()


def test_min_and_max_send_gradient_to_the_extreme_element_only() -> None:
    f = torch.tensor([[0.9, 0.2, 0.2, 0.7], [0.9, 0.3, 0.8, 0.7]], requires_grad=True)
    d = torch.tensor([0.1, 0.95], requires_grad=True)
    mixed = mix_safety(d, f)
    mixed.sum().backward()
    assert f.grad is not None and d.grad is not None
    # Row 0: the min (a tie of two agents) wins over D; exactly one agent gets the gradient.
    assert f.grad[0].sum() == 1.0 and (f.grad[0] != 0).sum() == 1
    assert f.grad[0][[0, 3]].eq(0).all() and d.grad[0] == 0
    # Row 1: D wins; no agent gets gradient.
    assert (f.grad[1] == 0).all() and d.grad[1] == 1.0


@given(mixing_inputs())
def test_both_min_gradient_rules_give_the_same_mixed_safety(
    inputs: tuple[np.ndarray, np.ndarray],
) -> None:
    d, f = inputs
    first = mix_safety(torch.from_numpy(d), torch.from_numpy(f), "first")
    split = mix_safety(torch.from_numpy(d), torch.from_numpy(f), "split")
    torch.testing.assert_close(first, split, rtol=0, atol=0)


@pytest.mark.parametrize(
    ("rule", "expected"), [("first", [1.0, 0.0, 0.0]), ("split", [0.5, 0.0, 0.5])]
)
def test_a_tie_for_the_min_sends_the_gradient_where_min_gradient_says(
    rule: str, expected: list[float]
) -> None:
    """Agents 0 and 2 both take their most-safe action (F_i = 1.0 exactly): ``first`` lowers
    agent 0 alone on an unsafe target, ``split`` both tied agents equally, never agent 1."""
    f = torch.tensor([[1.0, 1.0, 1.0]], requires_grad=True)
    with torch.no_grad():
        f[0, 1] = 1.0 + 1e-3  # agent 1 is above the tie: the min's gradient must not reach it
    d = torch.tensor([0.0])
    mix_safety(d, f, rule).sum().backward()
    assert f.grad is not None
    torch.testing.assert_close(f.grad[0], torch.tensor(expected))


def test_shield_config_refuses_an_unknown_min_gradient_rule() -> None:
    with pytest.raises(ShieldkitError, match="min_gradient"):
        ShieldConfig(network=ShieldNetConfig(min_gradient="random"))


# --- Theorem 1 on finite tables ------------------------------------------------------------------


def joint_allowed_unsafe(allowed: np.ndarray, unsafe: np.ndarray) -> bool:
    """Constraint (1) fails: some joint action in H_1 x ... x H_K is unsafe. Shapes [K, A], [A]*K."""
    k = allowed.shape[0]
    for joint in itertools.product(range(allowed.shape[1]), repeat=k):
        if unsafe[joint] and all(allowed[i, joint[i]] for i in range(k)):
            return True
    return False


def indicator_satisfies_igs(f: np.ndarray, indicator: np.ndarray) -> bool:
    """Definition 6 for a table: for every joint action some F_i(a_i) <= F~(a)."""
    k = f.shape[0]
    return all(
        any(f[i, joint[i]] <= indicator[joint] for i in range(k))
        for joint in itertools.product(range(f.shape[1]), repeat=k)
    )


@st.composite
def finite_tables(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, float]:
    """Random F_i tables [K, A] (zeros likely) and unsafe tables [A]^K, small enough to enumerate."""
    k = draw(st.integers(min_value=1, max_value=3))
    a = draw(st.integers(min_value=2, max_value=5))
    values = st.one_of(st.just(0.0), st.floats(min_value=0.0, max_value=1.0, width=32))
    f = draw(arrays(np.float32, (k, a), elements=values))
    unsafe = draw(arrays(np.bool_, (a,) * k))
    threshold = draw(st.floats(min_value=0.01, max_value=0.99))
    return f, unsafe, threshold


@given(finite_tables(), st.booleans())
def test_theorem_1_igs_of_the_indicator_implies_constraint_1(
    tables: tuple[np.ndarray, np.ndarray, float], restrict_to_blockable: bool
) -> None:
    f, unsafe, threshold = tables
    if restrict_to_blockable:
        # Keep only the unsafe joint actions that some agent blocks with F_i = 0, so that the
        # indicator satisfies IGS by construction and the implication is exercised.
        blockable = np.zeros_like(unsafe)
        for joint in itertools.product(range(f.shape[1]), repeat=f.shape[0]):
            blockable[joint] = any(f[i, joint[i]] <= 0.0 for i in range(f.shape[0]))
        unsafe = unsafe & blockable
    indicator = np.where(unsafe, 0.0, 1.0)
    allowed = allowed_actions(torch.from_numpy(f), threshold).numpy()
    if indicator_satisfies_igs(f, indicator):
        assert not joint_allowed_unsafe(allowed, unsafe)
    if restrict_to_blockable:
        assert indicator_satisfies_igs(f, indicator)


def test_theorem_1_needs_its_premise_an_unblocked_unsafe_action_is_allowed() -> None:
    f = np.array([[1.0, 0.0], [1.0, 0.0]], np.float32)
    unsafe = np.zeros((2, 2), bool)
    unsafe[0, 0] = True  # both agents allow action 0 and nobody blocks it
    indicator = np.where(unsafe, 0.0, 1.0)
    assert not indicator_satisfies_igs(f, indicator)
    assert joint_allowed_unsafe(allowed_actions(torch.from_numpy(f), 0.5).numpy(), unsafe)


# --- targets and ROUND ---------------------------------------------------------------------------


def test_safety_target_is_one_for_safe_and_eps_f_for_unsafe() -> None:
    target = safety_target(torch.tensor([False, True, False]), 0.01)
    assert target.dtype == torch.float32
    assert target.tolist() == pytest.approx([1.0, 0.01, 1.0])


def test_round_sends_values_above_threshold_to_one_and_the_rest_to_eps_f() -> None:
    f = torch.tensor([0.0, 0.3, 0.5, 0.5001, 1.0], requires_grad=True)
    rounded = round_safety(f, 0.5, 0.01)
    assert rounded.tolist() == pytest.approx([0.01, 0.01, 0.01, 1.0, 1.0])
    assert not rounded.requires_grad


# --- the LearnedShield module and the Shield protocol --------------------------------------------


def test_shield_config_defaults_are_the_paper_hyperparameters() -> None:
    c = ShieldConfig()
    assert c.network.hidden == (1024, 1024, 256)
    assert (c.network.threshold, c.eps_f, c.alpha_det, c.alpha_nr, c.lr) == (
        0.5,
        0.01,
        0.01,
        0.01,
        1e-4,
    )
    assert (c.update_every, c.updates_per_round) == (1000, 10)
    assert (c.batch_sequences, c.sequence_length, c.buffer_capacity) == (16, 10, 2_000_000)
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.lr = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("network", "overrides"),
    [
        ({"threshold": 0.005}, {}),
        ({"threshold": 1.0}, {}),
        ({"hidden": ()}, {}),
        ({}, {"update_every": 0}),
        ({}, {"unsafe_fraction": 1.5}),
        ({}, {"unsafe_priority": -1.0}),
    ],
)
def test_shield_config_rejects_invalid_values(
    network: dict[str, object], overrides: dict[str, object]
) -> None:
    with pytest.raises(ShieldkitError):
        ShieldConfig(network=ShieldNetConfig(**network), **overrides)  # type: ignore[arg-type]


def test_learned_shield_rejects_metadata_that_disagrees_with_its_config() -> None:
    shield = make_shield(2, 5, 8, 0)
    with pytest.raises(ShieldkitError, match="threshold"):
        LearnedShield(dataclasses.replace(shield.meta, threshold=0.6), SMALL)
    with pytest.raises(ShieldkitError, match="architecture"):
        LearnedShield(shield.meta, ShieldConfig(network=ShieldNetConfig(hidden=(8,))))


def test_the_network_part_is_what_the_shield_keeps_and_gives_the_same_shield() -> None:
    network = dataclasses.replace(SMALL.network, argmax_gradient=True)
    full = dataclasses.replace(SMALL, network=network, lr=3e-3, d_leak=0.5)
    assert full.network == ShieldNetConfig(
        hidden=(16, 16), threshold=0.5, stopgrad_denominator=True, argmax_gradient=True
    )
    shield = make_shield(2, 5, 8, 0)
    torch.manual_seed(0)
    from_full = LearnedShield(shield.meta, full)
    torch.manual_seed(0)
    from_net = LearnedShield(shield.meta, full.network)
    assert from_full.config == from_net.config == full.network
    obs = torch.rand(4, 2, 8)
    assert torch.equal(from_full.individual_safety(obs), from_net.individual_safety(obs))
    with pytest.raises(ShieldkitError, match="hidden"):
        ShieldNetConfig(hidden=())


@given(shield_sizes(), SEEDS)
def test_learned_shield_has_the_shield_protocol_shapes_and_a_nonempty_set_per_agent(
    sizes: tuple[int, int, int], seed: int
) -> None:
    k, a, obs_dim = sizes
    shield = make_shield(k, a, obs_dim, seed)
    obs = np.random.default_rng(seed).integers(0, 3, (7, k, obs_dim)).astype(np.uint8)
    # Shapes, dtypes, F_i in [0, 1] with max exactly 1, allowed = F_i > t, round trips.
    check_shield(shield, obs, normalized=True)
    allowed = shield.allowed(obs)
    assert allowed.any(-1).all()
    with torch.no_grad():
        mask = shield.allowed_mask(torch.from_numpy(obs.astype(np.float32))).numpy()
    np.testing.assert_array_equal(mask, allowed)


def test_shield_keeps_constraint_2_when_every_logit_underflows_softplus() -> None:
    shield = make_shield(3, 6, 5, 0)
    last = shield.individual.layers[-1]
    assert isinstance(last, GroupedLinear)
    with torch.no_grad():
        last.weight.mul_(10.0)
        last.bias.fill_(-1000.0)
    obs = np.random.default_rng(0).integers(0, 2, (64, 3, 5))
    with torch.no_grad():
        logits = shield.individual_logits(torch.from_numpy(obs.astype(np.float32)))
    assert (logits < -104).all()
    safety = shield.safety(obs)
    assert (safety.max(-1) == 1.0).all() and shield.allowed(obs).any(-1).all()


def test_each_agent_safety_depends_only_on_its_own_observation() -> None:
    shield = make_shield(3, 4, 6, 1)
    rng = np.random.default_rng(1)
    obs = rng.integers(0, 2, (5, 3, 6))
    changed = obs.copy()
    changed[:, 1:] = rng.integers(0, 2, (5, 2, 6))
    np.testing.assert_array_equal(shield.safety(obs)[:, 0], shield.safety(changed)[:, 0])


@pytest.mark.parametrize("dtype", [np.uint8, np.int64, np.bool_, np.float64, np.float32])
def test_shield_accepts_any_numeric_observation_dtype(dtype: type[np.generic]) -> None:
    shield = make_shield(2, 5, 6, 2)
    obs = np.random.default_rng(2).integers(0, 2, (9, 2, 6))
    np.testing.assert_array_equal(shield.safety(obs.astype(dtype)), shield.safety(obs))


def test_shield_gives_the_same_answer_in_any_evaluation_batch_size() -> None:
    shield = make_shield(2, 5, 6, 3)
    obs = np.random.default_rng(3).integers(0, 2, (37, 2, 6))
    np.testing.assert_allclose(shield.safety(obs, batch_size=5), shield.safety(obs), atol=1e-6)


@pytest.mark.parametrize("shape", [(4, 6), (4, 3, 6), (4, 2, 7)])
def test_shield_rejects_observations_of_the_wrong_shape(shape: tuple[int, ...]) -> None:
    shield = make_shield(2, 5, 6, 0)
    with pytest.raises(ShieldkitError, match="shape"):
        shield.safety(np.zeros(shape, np.uint8))


def test_shield_raises_non_finite_error_on_nan_weights() -> None:
    shield = make_shield(2, 5, 6, 0)
    with torch.no_grad():
        first = shield.individual.layers[0]
        assert isinstance(first, GroupedLinear)
        first.bias.fill_(float("nan"))
    with pytest.raises(NonFiniteError):
        shield.allowed(np.zeros((2, 2, 6), np.uint8))


@given(SEEDS, AGENTS, ACTIONS)
def test_joint_terms_match_a_transcription_of_the_mixing_equation(
    seed: int, k: int, a: int
) -> None:
    shield = make_shield(k, a, 4, seed)
    rng = np.random.default_rng(seed)
    obs = torch.from_numpy(rng.integers(0, 2, (6, k, 4)).astype(np.float32))
    state = torch.from_numpy(rng.integers(0, 2, (6, 4)).astype(np.float32))
    joint = torch.from_numpy(rng.integers(0, a, (6, k)))
    with torch.no_grad():
        mixed, f_taken, d = shield.joint_terms(obs, state, joint)
        f = shield.individual_safety(obs)
        one_hot = torch.zeros(6, k * a)
        for n in range(6):
            for i in range(k):
                one_hot[n, i * a + int(joint[n, i])] = 1.0
        expected_d = shield.joint(torch.cat([state, one_hot], 1)).squeeze(1)
    for n in range(6):
        expected_f = [float(f[n, i, int(joint[n, i])]) for i in range(k)]
        assert f_taken[n].tolist() == pytest.approx(expected_f, abs=0)
        assert float(d[n]) == pytest.approx(float(expected_d[n]), abs=0)
        assert float(mixed[n]) == max(float(d[n]), min(expected_f))


def test_without_the_stop_gradient_the_values_agree_and_the_jacobian_is_the_true_one() -> None:
    x = torch.tensor([[-30.0, 1.0, 2.0, -150.0]], dtype=torch.float64)
    torch.testing.assert_close(normalized_safety(x, False), normalized_safety(x))
    jac = torch.autograd.functional.jacobian(lambda v: normalized_safety(v, False), x)
    p = torch.nn.functional.softplus(x)

    def naive(v: torch.Tensor) -> torch.Tensor:
        q = torch.nn.functional.softplus(v)
        return q / q.max(dim=-1, keepdim=True).values

    expected = torch.autograd.functional.jacobian(naive, x)
    torch.testing.assert_close(jac, expected, rtol=1e-6, atol=1e-300)
    assert float(jac[0, 2, 0, 2]) == 0.0 and float(jac[0, 1, 0, 2]) < 0.0  # d F_1 / d x_max
    assert p.argmax() == 2


def test_argmax_gradient_lowers_the_largest_logit_where_the_true_gradient_is_zero() -> None:
    """With ``argmax_gradient``, the argmax row of the Jacobian is the paper's (denominator
    stopped) and every other row the true one; the values never change."""
    x = torch.tensor([[-30.0, 1.0, 2.0, -150.0]], dtype=torch.float64)
    torch.testing.assert_close(normalized_safety(x, False, True), normalized_safety(x))

    def jacobian(stopgrad: bool, argmax: bool) -> torch.Tensor:
        jac = torch.autograd.functional.jacobian(
            lambda v: normalized_safety(v, stopgrad, argmax), x
        )
        return jac.squeeze(2).squeeze(0)

    hybrid, true, paper = jacobian(False, True), jacobian(False, False), jacobian(True, False)
    assert float(true[2, 2]) == 0.0  # F_max = x_max / x_max: an unsafe target cannot move it
    torch.testing.assert_close(hybrid[2], paper[2], rtol=0, atol=0)
    assert float(hybrid[2, 2]) > 0.0
    others = [0, 1, 3]
    torch.testing.assert_close(hybrid[others], true[others], rtol=0, atol=0)


def test_argmax_gradient_lets_an_unsafe_target_lower_a_shields_most_safe_action() -> None:
    """One agent, one state: the unsafe target on the argmax action moves the logits only
    with ``argmax_gradient`` (its F stays 1, but the logit falls towards the others)."""
    obs = torch.ones(1, 1, 3)
    moved = {}
    for argmax in (False, True):
        network = dataclasses.replace(
            SMALL.network, stopgrad_denominator=False, argmax_gradient=argmax
        )
        cfg = dataclasses.replace(SMALL, network=network)
        shield = make_shield(1, 4, 3, seed=0, config=cfg)
        logits = shield.individual_logits(obs)
        top = int(logits.argmax())
        f = shield.individual_safety(obs)[0, 0, top]
        assert f.item() == 1.0
        (f - 0.01).square().backward()
        grads = [p.grad for p in shield.individual.parameters() if p.grad is not None]
        moved[argmax] = sum(float(g.abs().sum()) for g in grads)
    assert moved[False] == 0.0 and moved[True] > 0.0
