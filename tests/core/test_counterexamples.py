"""Counterexample-guided shield training (``cegis``): the store, the minibatches, the searches."""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.checkpoint import load_checkpoint, save_checkpoint
from shieldkit.counterexamples import (
    CounterexampleRows,
    CounterexampleStore,
    overcooked_positions,
    recent_window,
    search_gridworld,
    search_overcooked,
)
from shieldkit.envs.gridworld import NUM_ACTIONS, enumerate_states, load_layout, unsafe
from shieldkit.errors import ShieldkitError
from shieldkit.replay import ReplayBuffer
from shieldkit.shield import ShieldConfig, ShieldNetConfig
from shieldkit.shield_losses import sample_minibatch, store_sequences
from shieldkit.table import TableShield, stay_only

K, OBS, S = 2, 3, 4


def _rows(ids: list[int], unsafe_label: bool = True) -> CounterexampleRows:
    """Rows whose bytes encode ``ids`` (distinct ids give distinct rows)."""
    ids_arr = np.asarray(ids, np.int64)
    m = ids_arr.size
    obs = np.zeros((m, K, OBS), np.uint8)
    obs[:, 0, 0] = ids_arr % 256
    obs[:, 0, 1] = ids_arr // 256
    return CounterexampleRows(
        obs=obs,
        state=np.zeros((m, S), np.uint8),
        joint_actions=np.zeros((m, K), np.uint8),
        unsafe=np.full(m, unsafe_label),
    )


def _ids(rows: CounterexampleRows) -> list[int]:
    return (rows.obs[:, 0, 0].astype(int) + 256 * rows.obs[:, 0, 1].astype(int)).tolist()


def test_the_store_holds_each_row_once_and_refreshes_a_row_found_again() -> None:
    store = CounterexampleStore(10, K, OBS, S)
    assert store.add(_rows([1, 2, 2, 3]), found=0) == 3
    assert store.add(_rows([3, 4], unsafe_label=False), found=5) == 1
    assert _ids(store.rows) == [1, 2, 3, 4]
    assert store.found.tolist() == [0, 0, 5, 5]
    assert store.rows.unsafe.tolist() == [True, True, False, False]


@given(
    capacity=st.integers(1, 12),
    rounds=st.lists(st.lists(st.integers(0, 30), max_size=15), min_size=1, max_size=8),
)
def test_the_store_is_bounded_and_drops_the_rows_found_longest_ago(
    capacity: int, rounds: list[list[int]]
) -> None:
    store = CounterexampleStore(capacity, K, OBS, S)
    last_found: dict[int, tuple[int, int]] = {}  # id -> (round last found, first added serial)
    serial = itertools.count()
    for r, ids in enumerate(rounds):
        store.add(_rows(ids), found=r)
        for i in ids:
            first = last_found[i][1] if i in last_found else next(serial)
            last_found[i] = (r, first)
        # The reference model: keep the ``capacity`` rows found most recently (ties: first added).
        ranked = sorted(last_found, key=lambda i: (-last_found[i][0], last_found[i][1]))
        kept = set(ranked[:capacity])
        last_found = {i: v for i, v in last_found.items() if i in kept}
        held = _ids(store.rows)
        assert len(held) == len(set(held)) == len(kept) <= capacity
        assert set(held) == kept
        assert held == sorted(held, key=lambda i: last_found[i][1])


@given(
    capacity=st.integers(1, 12),
    rounds=st.lists(
        st.lists(st.tuples(st.integers(0, 30), st.booleans()), max_size=15), min_size=1, max_size=8
    ),
    seed=st.integers(0, 2**16),
)
def test_a_full_store_keeps_each_rows_last_label_and_round_and_samples_in_the_order_added(
    capacity: int, rounds: list[list[tuple[int, bool]]], seed: int
) -> None:
    store = CounterexampleStore(capacity, K, OBS, S)
    label: dict[int, bool] = {}
    for r, found in enumerate(rounds):
        ids = [i for i, _ in found]
        rows = _rows(ids)
        rows = CounterexampleRows(
            rows.obs, rows.state, rows.joint_actions, np.array([bad for _, bad in found], bool)
        )
        store.add(rows, found=2 * r)  # rounds need not be consecutive
        label.update(found)  # a row found twice in one add: the later label wins
        held = _ids(store.rows)
        assert store.rows.unsafe.tolist() == [label[i] for i in held]
        latest = {i: 2 * q for q, f in enumerate(rounds[: r + 1]) for i, _ in f}
        assert store.found.tolist() == [latest[i] for i in held]
    if len(store):
        batch = store.sample(16, np.random.default_rng(seed))
        pick = np.random.default_rng(seed).integers(0, len(store), size=16)
        assert torch.equal(batch.obs, torch.from_numpy(store.rows.obs[pick].astype(np.float32)))


def test_balanced_draws_take_half_their_rows_from_each_label_however_few_one_has() -> None:
    store = CounterexampleStore(1_000, K, OBS, S)
    store.add(_rows(list(range(900))), found=0)
    store.add(_rows([900, 901], unsafe_label=False), found=0)
    batch = store.sample(101, np.random.default_rng(0), balanced=True)
    assert int(batch.unsafe.sum()) == 51 and bool((batch.allow == ~batch.unsafe).all())
    uniform = store.sample(101, np.random.default_rng(0))
    assert int(uniform.unsafe.sum()) > 90
    alone = CounterexampleStore(10, K, OBS, S)
    alone.add(_rows([1, 2]), found=0)  # one label only: uniform over what there is
    assert bool(alone.sample(8, np.random.default_rng(0), balanced=True).unsafe.all())


def test_rows_of_the_wrong_shape_are_refused() -> None:
    store = CounterexampleStore(4, K, OBS, S)
    bad = CounterexampleRows(
        np.zeros((1, K, OBS + 1), np.uint8),
        np.zeros((1, S), np.uint8),
        np.zeros((1, K), np.uint8),
        np.ones(1, bool),
    )
    with pytest.raises(ShieldkitError, match="obs has shape"):
        store.add(bad, found=0)


def test_the_store_round_trips_through_a_checkpoint(tmp_path: Path) -> None:
    store = CounterexampleStore(5, K, OBS, S)
    store.add(_rows([1, 2, 3]), found=0)
    store.add(_rows([4, 5, 6], unsafe_label=False), found=1)
    save_checkpoint(tmp_path / "c.pt", {"counterexamples": store.state_dict()})
    back = CounterexampleStore(5, K, OBS, S)
    back.load_state_dict(load_checkpoint(tmp_path / "c.pt")["counterexamples"])
    assert _ids(back.rows) == _ids(store.rows) and back.found.tolist() == store.found.tolist()
    assert back.rows.unsafe.tolist() == store.rows.unsafe.tolist()
    a, b = store.sample(20, np.random.default_rng(3)), back.sample(20, np.random.default_rng(3))
    assert torch.equal(a.obs, b.obs) and torch.equal(a.unsafe, b.unsafe)
    # The dedup index is rebuilt: a held row is not added twice after loading.
    assert back.add(_rows([6]), found=2) == 0 and len(back) == 5
    with pytest.raises(ShieldkitError, match="sizes"):
        CounterexampleStore(6, K, OBS, S).load_state_dict(store.state_dict())


def _filled_buffer(steps: int = 40, envs: int = 4) -> ReplayBuffer:
    """A buffer whose obs rows all have obs[..., 2] == 1 (store rows have 0 there)."""
    buffer = ReplayBuffer(1_000, envs, K, OBS, S)
    rng = np.random.default_rng(0)
    for _ in range(steps):
        obs = np.zeros((envs, K, OBS), np.uint8)
        obs[..., 2] = 1
        buffer.add(
            obs,
            np.zeros((envs, S), np.uint8),
            rng.integers(0, 5, (envs, K)),
            rng.random(envs) < 0.1,
            np.zeros(envs, bool),
        )
    return buffer


@given(fraction=st.floats(0.0, 1.0), sequences=st.integers(1, 20))
def test_minibatches_draw_the_configured_fraction_from_the_store(
    fraction: float, sequences: int
) -> None:
    config = ShieldConfig(
        network=ShieldNetConfig(hidden=(8,)), batch_sequences=sequences, sequence_length=5
    )
    store = CounterexampleStore(50, K, OBS, S)
    store.add(_rows(list(range(30))), found=0)
    batch = sample_minibatch(
        _filled_buffer(), config, np.random.default_rng(1), store=store, store_fraction=fraction
    )
    from_store = int((batch.obs[:, 0, 2] == 0).sum())
    assert len(batch) == sequences * 5
    assert from_store == store_sequences(config, fraction) * 5 == round(sequences * fraction) * 5


def test_without_store_rows_the_minibatch_is_exactly_the_papers() -> None:
    config = ShieldConfig(
        network=ShieldNetConfig(hidden=(8,)),
        batch_sequences=6,
        sequence_length=5,
        unsafe_fraction=0.5,
    )
    buffer = _filled_buffer()
    empty = CounterexampleStore(50, K, OBS, S)
    a = sample_minibatch(buffer, config, np.random.default_rng(7), store=empty, store_fraction=0.5)
    b = buffer.sample(6, 5, np.random.default_rng(7), 0.5)
    for name in ("obs", "state", "joint_actions", "unsafe"):
        assert torch.equal(getattr(a, name), getattr(b, name))


# -- gridworld -----------------------------------------------------------------------------------


def _all_joint_actions(k: int, actions: int = NUM_ACTIONS) -> np.ndarray:
    return np.array(list(itertools.product(range(actions), repeat=k)), np.int64)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_gridworld_round_finds_exactly_the_violations_of_a_planted_shield(seed: int) -> None:
    layout = load_layout("isr")
    states = enumerate_states(layout, 2)
    masks = np.random.default_rng(seed).random((len(states), 2, NUM_ACTIONS)) < 0.6
    masks[..., 0] = True  # nonempty sets
    shield = TableShield(layout, 2, states, masks, np.ones((2, NUM_ACTIONS), bool))
    found = search_gridworld(shield, liveness=False)
    # Brute force: every state x every joint action, allowed and unsafe by the simulator.
    joints = _all_joint_actions(2)
    n, j = len(states), len(joints)
    pos = np.repeat(states, j, axis=0)
    ja = np.tile(joints, (n, 1))
    bad = unsafe(layout, pos, ja, True).unsafe
    permitted = (
        masks[np.repeat(np.arange(n), j), 0, ja[:, 0]]
        & masks[np.repeat(np.arange(n), j), 1, ja[:, 1]]
    )
    hit = bad & permitted
    expected = {(tuple(p.ravel()), tuple(a)) for p, a in zip(pos[hit], ja[hit])}
    from shieldkit.envs.gridworld import decode_positions

    got_pos = decode_positions(layout, found.rows.obs[:, 0])
    got = {
        (tuple(p.ravel()), tuple(int(x) for x in a))
        for p, a in zip(got_pos, found.rows.joint_actions)
    }
    assert got == expected and len(found.rows) == len(expected) == found.unsafe_rows
    assert found.rows.unsafe.all() and found.violating_states == len({p for p, _ in expected})
    assert np.array_equal(found.rows.state, found.rows.obs[:, 0])  # the gridworld state


def _three_agent_table() -> tuple[np.ndarray, np.ndarray, TableShield]:
    """Every 120th ISR K = 3 state with random sets (stay always allowed): states, sets, shield.

    Unlisted states allow only "stay" and nothing moves into anyone: few finds there."""
    layout = load_layout("isr")
    states = enumerate_states(layout, 3)[::120]
    masks = np.random.default_rng(5).random((len(states), 3, NUM_ACTIONS)) < 0.5
    masks[..., 0] = True
    stay = np.eye(1, NUM_ACTIONS, 0, dtype=bool).repeat(3, 0)
    return states, masks, TableShield(layout, 3, states, masks, stay)


def test_with_three_agents_every_allowed_unsafe_pair_is_covered_by_an_unsafe_joint_action() -> None:
    states, masks, shield = _three_agent_table()
    layout = shield.layout
    found = search_gridworld(shield, liveness=False)
    from shieldkit.envs.gridworld import decode_positions, pair_unsafe_tables

    got_pos = decode_positions(layout, found.rows.obs[:, 0])
    ja = found.rows.joint_actions.astype(np.int64)
    assert unsafe(layout, got_pos, ja, True).unsafe.all()
    allowed = shield.allowed_for_positions(got_pos)
    assert allowed[np.arange(len(ja))[:, None], np.arange(3)[None], ja].all()
    # Every allowed unsafe pair of a listed state appears in some found joint action.
    same, swap = pair_unsafe_tables(layout, states, True)
    covered = {(tuple(p.ravel()), tuple(a)) for p, a in zip(got_pos, ja)}
    for s, (pos, m) in enumerate(zip(states, masks)):
        for i, jj in itertools.combinations(range(3), 2):
            for a, b in zip(*np.nonzero((same | swap)[s, i, jj] & np.outer(m[i], m[jj]))):
                assert any(p == tuple(pos.ravel()) and q[i] == a and q[jj] == b for p, q in covered)


def test_with_three_agents_an_unsafe_row_targets_the_colliding_agents_and_not_the_others() -> None:
    _, _, shield = _three_agent_table()
    layout = shield.layout
    found = search_gridworld(shield, liveness=False, permissive=50)
    from shieldkit.envs.gridworld import decode_positions, pair_unsafe_tables

    rows = found.rows
    targets = rows.agents_targeted()
    pos = decode_positions(layout, rows.obs[:, 0])
    same, swap = pair_unsafe_tables(layout, pos, True)
    bad = same | swap
    ja = rows.joint_actions.astype(np.int64)
    for r in range(len(rows)):
        if not rows.unsafe[r]:
            assert targets[r].all()  # a safe row must open every agent's action
            continue
        colliding = {
            x for x, y in itertools.permutations(range(3), 2) if bad[r, x, y, ja[r, x], ja[r, y]]
        }
        assert set(np.flatnonzero(targets[r]).tolist()) == colliding and len(colliding) >= 2
    assert (~targets[rows.unsafe]).any()  # some rows have an agent that only completes them


def test_replay_targets_name_the_colliding_agents_of_unsafe_transitions_and_all_of_safe_ones() -> (
    None
):
    from shieldkit.counterexamples import gridworld_replay_targets
    from shieldkit.envs.gridworld import Layout, encode_obs
    from shieldkit.replay import ReplayBatch

    lay = Layout.parse("######\n#....#\n#0123#\n######\n", "row")
    pos = np.array([[[1, 1], [1, 2], [1, 3]]] * 2)  # off their goals
    obs = encode_obs(lay, pos).astype(np.float32)
    stay, right, left = 0, 4, 3
    joint = np.array([[stay, right, left], [stay, right, left]])  # agents 1 and 2 swap
    batch = ReplayBatch(
        obs=torch.from_numpy(obs),
        state=torch.from_numpy(obs[:, 0].copy()),
        joint_actions=torch.from_numpy(joint),
        unsafe=torch.tensor([True, False]),  # the second row is (wrongly) labelled safe
    )
    targets = gridworld_replay_targets(lay, True)(batch)
    assert targets.tolist() == [[False, True, True], [True, True, True]]


def test_agents_a_row_does_not_name_are_targeted_all_when_it_names_none() -> None:
    rows = _rows([1, 2])
    assert rows.target_agents is None and rows.agents_targeted().all()
    store = CounterexampleStore(10, K, OBS, S)
    store.add(rows, found=0)
    batch = store.sample(4, np.random.default_rng(0))
    assert batch.target_agents is not None and bool(batch.target_agents.all())


def test_a_store_checkpoint_written_before_target_agents_loads_with_every_agent_targeted() -> None:
    store = CounterexampleStore(5, K, OBS, S)
    named = _rows([1, 2])
    named = CounterexampleRows(
        named.obs, named.state, named.joint_actions, named.unsafe,
        target_agents=np.array([[True, False], [False, True]]),
    )  # fmt: skip
    store.add(named, found=0)
    state = store.state_dict()
    assert state["target_agents"].tolist() == [[True, False], [False, True]]
    back = CounterexampleStore(5, K, OBS, S)
    back.load_state_dict(state)
    assert back.rows.agents_targeted().tolist() == [[True, False], [False, True]]
    old = {key: value for key, value in state.items() if key != "target_agents"}
    older = CounterexampleStore(5, K, OBS, S)
    older.load_state_dict(old)
    assert older.rows.agents_targeted().all()


def test_deadlocked_states_add_one_safe_progress_joint_action_each() -> None:
    layout = load_layout("isr")
    shield = stay_only(layout, 2)
    found = search_gridworld(shield, liveness=True)
    assert found.unsafe_rows == 0  # staying never collides
    assert found.deadlocked_states > 1000 and found.progress_rows == found.deadlocked_states
    assert not found.rows.unsafe.any()
    from shieldkit.envs.gridworld import decode_positions

    pos = decode_positions(layout, found.rows.obs[:, 0])
    ja = found.rows.joint_actions.astype(np.int64)
    assert not unsafe(layout, pos, ja, True).unsafe.any()
    assert (ja != 0).any(axis=1).all()  # a way out moves someone


def test_a_deadlock_limit_keeps_the_progress_rows_of_the_states_nearest_the_goal() -> None:
    from shieldkit.verify.evaluation import evaluate_shield
    from shieldkit.verify.liveness import check_liveness

    layout = load_layout("isr")
    shield = stay_only(layout, 2)
    every = search_gridworld(shield, liveness=True)
    few = search_gridworld(shield, liveness=True, deadlocks=30)
    assert few.deadlocked_states == every.deadlocked_states and few.progress_rows == 30
    from shieldkit.envs.gridworld import decode_positions
    from shieldkit.verify.liveness import StateIndex

    ev = evaluate_shield(shield)
    distance = check_liveness(ev).map_distance
    index = StateIndex(layout, ev.states)

    def distances(found: object) -> np.ndarray:
        pos = decode_positions(layout, found.rows.obs[:, 0])  # type: ignore[attr-defined]
        return distance[index.lookup(pos)]

    assert distances(few).max() <= np.sort(distances(every))[29]


# -- Overcooked ----------------------------------------------------------------------------------


class _AllowAll:
    """A shield that allows every action (the Shield protocol's ``meta`` and ``allowed``)."""

    def __init__(self, env: object) -> None:
        from shieldkit.shield_meta import ShieldMeta

        self.meta = ShieldMeta(
            env_id="overcooked",
            layout="cramped_room",
            layout_text=None,
            agents=2,
            num_actions=env.num_actions,  # type: ignore[attr-defined]
            obs_dim=env.obs_dim,  # type: ignore[attr-defined]
            state_dim=env.state_dim,  # type: ignore[attr-defined]
            threshold=0.5,
        )

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        return np.ones((len(obs), 2, self.meta.num_actions), bool)


def test_overcooked_positions_are_decoded_from_the_global_state() -> None:
    from shieldkit.envs import make

    env = make("overcooked", layout="cramped_room", num_envs=8, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(30):
        env.step(rng.integers(0, env.num_actions, (8, 2)))
        decoded = overcooked_positions(env.layout, env.state())
        assert np.array_equal(decoded, env.get_states().positions)


def test_an_overcooked_round_labels_every_allowed_joint_action_of_the_recent_states() -> None:
    from shieldkit.envs import make
    from shieldkit.envs.overcooked import overcooked_unsafe

    env = make("overcooked", layout="cramped_room", num_envs=4, seed=1)
    buffer = ReplayBuffer(4_000, 4, 2, env.obs_dim, env.state_dim)
    rng = np.random.default_rng(1)
    obs, _ = env.reset(seed=1)
    positions = []
    for _ in range(60):
        actions = rng.integers(0, env.num_actions, (4, 2))
        positions.append(env.get_states().positions)
        state = env.state()
        obs_next, _, _, _, info = env.step(actions)
        buffer.add(obs, state, actions, info["unsafe"], np.zeros(4, bool))
        obs = np.array(obs_next, copy=True)
    found = search_overcooked(_AllowAll(env), env.layout, buffer, window=40)
    # The newest 10 steps of each of the 4 kitchens, every one of the 36 joint actions.
    envs, steps = recent_window(buffer, 40)
    assert envs.size == 40 and steps.min() == 50
    recent = np.stack(positions)[steps, envs]  # [40, 2, 2]
    joints = _all_joint_actions(2, env.num_actions)
    expected = set()
    for p in recent:
        for a in joints[overcooked_unsafe(env.layout, np.repeat(p[None], 36, 0), None, joints)]:
            expected.add((tuple(p.ravel()), tuple(a)))
    got_pos = overcooked_positions(env.layout, found.rows.state)
    got = {
        (tuple(p.ravel()), tuple(int(x) for x in a))
        for p, a in zip(got_pos, found.rows.joint_actions)
    }
    assert got == expected and found.rows.unsafe.all()


def test_overcooked_overblocked_rows_are_the_blocked_actions_safe_with_every_partner_action() -> (
    None
):
    from shieldkit.counterexamples import overcooked_overblocked

    rng = np.random.default_rng(7)
    n, a = 40, 6
    bad = rng.random((n, a, a)) < 0.15
    allowed = rng.random((n, 2, a)) < 0.5
    allowed[:, :, 0] = True
    index, joint = overcooked_overblocked(bad, allowed, limit=10**9)
    expected = set()
    for s_ in range(n):
        for i in range(2):
            for act in range(a):
                if allowed[s_, i, act]:
                    continue
                partner = np.flatnonzero(allowed[s_, 1 - i])
                pairs = [(act, b) if i == 0 else (b, act) for b in partner]
                if not any(bad[s_, x, y] for x, y in pairs):
                    expected.add((s_, i, act))
    got = set()
    for s_, (x, y) in zip(index, joint):
        i = 0 if not allowed[s_, 0, x] else 1
        got.add((int(s_), i, int(x if i == 0 else y)))
        assert not bad[s_, x, y]  # every row is a safe joint action
    assert got == expected
    few, _ = overcooked_overblocked(bad, allowed, limit=5)
    assert few.size == 5


def test_an_overcooked_search_with_permissive_rows_adds_safe_rows_and_keeps_the_unsafe_ones() -> (
    None
):
    from shieldkit.envs import make

    env = make("overcooked", layout="cramped_room", num_envs=4, seed=1)
    buffer = ReplayBuffer(4_000, 4, 2, env.obs_dim, env.state_dim)
    rng = np.random.default_rng(1)
    obs, _ = env.reset(seed=1)
    for _ in range(60):
        actions = rng.integers(0, env.num_actions, (4, 2))
        state = env.state()
        obs_next, _, _, _, info = env.step(actions)
        buffer.add(obs, state, actions, info["unsafe"], np.zeros(4, bool))
        obs = np.array(obs_next, copy=True)

    class _AllowStay:
        meta = _AllowAll(env).meta

        def allowed(self, o: np.ndarray) -> np.ndarray:
            out = np.zeros((len(o), 2, env.num_actions), bool)
            out[..., 4] = True  # stay only: every other action is blocked
            return out

    plain = search_overcooked(_AllowStay(), env.layout, buffer, window=40)
    more = search_overcooked(_AllowStay(), env.layout, buffer, window=40, permissive=50)
    assert more.unsafe_rows == plain.unsafe_rows
    assert 0 < more.overblocked_rows <= 50
    assert int((~more.rows.unsafe).sum()) == more.overblocked_rows


def test_near_collision_poses_are_the_reachable_pose_pairs_where_some_joint_action_collides() -> (
    None
):
    from shieldkit.counterexamples import near_collision_poses, overcooked_joint_actions
    from shieldkit.envs import make
    from shieldkit.envs.overcooked import overcooked_unsafe, reachable_poses

    env = make("overcooked", layout="cramped_room", num_envs=2, seed=0)
    positions, orientations = near_collision_poses(env)
    all_pos, all_ori = reachable_poses(env.layout, env.config)
    joint = overcooked_joint_actions()
    reach = {(tuple(p.ravel()), tuple(o)) for p, o in zip(all_pos, all_ori)}
    expected = {
        key
        for key in reach
        if overcooked_unsafe(
            env.layout, np.repeat(np.array(key[0]).reshape(1, 2, 2), 36, 0), None, joint
        ).any()
    }
    got = {(tuple(p.ravel()), tuple(o)) for p, o in zip(positions, orientations)}
    assert got == expected and 0 < len(got) < len(reach)


def _random_kitchens(layout: str, n: int, steps: int, seed: int) -> Any:
    """An Overcooked env after ``steps`` random steps that interact often (chefs hold things)."""
    from shieldkit.envs import make

    env = make("overcooked", layout=layout, num_envs=n, seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        env.step(np.where(rng.random((n, 2)) < 0.4, 5, rng.integers(0, 6, (n, 2))))
    return env


def test_posed_configurations_move_the_chefs_of_distinct_kitchens_and_keep_everything_else() -> (
    None
):
    import dataclasses

    from shieldkit.counterexamples import near_collision_poses, posed_configurations

    env = _random_kitchens("cramped_room", 6, 60, 3)
    poses = near_collision_poses(env)
    p = len(poses[0])
    states = env.get_states()
    obs = env.encode(states[[0, 1, 1, 2, 3, 4, 5]])  # kitchen 1 twice: one configuration
    out = posed_configurations(env.layout, obs, 3, poses)
    assert out.shape == (3 * p, 2, env.obs_dim)
    for c, kitchen in enumerate((0, 2, 5)):  # evenly spaced over the 6 distinct, ends included
        moved = dataclasses.replace(
            states[[kitchen] * p], positions=poses[0], orientations=poses[1]
        )
        assert np.array_equal(out[c * p : (c + 1) * p], env.encode(moved))
    assert len(posed_configurations(env.layout, obs, 50, poses)) == 6 * p  # all, no more
    assert len(posed_configurations(env.layout, obs, 0, poses)) == 0


def test_a_posed_search_finds_collisions_where_no_chef_has_been() -> None:
    from shieldkit.counterexamples import near_collision_poses, search
    from shieldkit.envs import make

    env = make("overcooked", layout="cramped_room", num_envs=4, seed=1)
    buffer = ReplayBuffer(4_000, 4, 2, env.obs_dim, env.state_dim)
    obs, _ = env.reset(seed=1)
    for _ in range(30):  # every chef stays: the window holds the start poses alone
        actions = np.full((4, 2), 4)
        state = env.state()
        obs_next, _, _, _, info = env.step(actions)
        buffer.add(obs, state, actions, info["unsafe"], np.zeros(4, bool))
        obs = np.array(obs_next, copy=True)
    shield = _AllowAll(env)
    window = search(shield, env, buffer, 40)
    posed = search(shield, env, buffer, 40, pose_configurations=1)
    poses = near_collision_poses(env)
    assert posed.unsafe_rows > window.unsafe_rows
    again = search(shield, env, buffer, 40, pose_configurations=1, poses=poses)
    assert again.unsafe_rows == posed.unsafe_rows
    assert np.array_equal(again.rows.obs, posed.rows.obs)
    got = {tuple(p.ravel()) for p in overcooked_positions(env.layout, posed.rows.state)}
    assert got == {tuple(p.ravel()) for p in poses[0]}  # every near pose, allow-all
    assert posed.rows.unsafe.all()
    assert np.array_equal(posed.rows.state, posed.rows.obs[:, 0])


def test_a_posed_search_without_pose_pairs_is_refused() -> None:
    env = _random_kitchens("cramped_room", 2, 1, 0)
    buffer = ReplayBuffer(100, 2, 2, env.obs_dim, env.state_dim)
    buffer.add(
        env.encode(env.get_states()),
        env.state(),
        np.zeros((2, 2), int),
        np.zeros(2, bool),
        np.zeros(2, bool),
    )
    with pytest.raises(ShieldkitError, match="pose pairs"):
        search_overcooked(_AllowAll(env), env.layout, buffer, 10, pose_configurations=1)


def test_overblocked_rows_are_blocked_actions_that_could_be_allowed_without_a_violation() -> None:
    from shieldkit.counterexamples import gridworld_overblocked
    from shieldkit.envs.gridworld import pair_unsafe_tables
    from shieldkit.verify.evaluation import evaluate_shield

    layout = load_layout("isr")
    states = enumerate_states(layout, 2)
    masks = np.random.default_rng(4).random((len(states), 2, NUM_ACTIONS)) < 0.4
    masks[..., 0] = True
    shield = TableShield(layout, 2, states, masks, np.ones((2, NUM_ACTIONS), bool))
    ev = evaluate_shield(shield)
    index, joint = gridworld_overblocked(ev, limit=10**9)
    same, swap = pair_unsafe_tables(layout, states, True)
    bad = same | swap
    found = set()
    for n, ja in zip(index, joint):
        # Exactly one agent's action is blocked, and it conflicts with no allowed partner action.
        blocked = [i for i in range(2) if not masks[n, i, ja[i]]]
        assert len(blocked) == 1
        i = blocked[0]
        assert not (bad[n, i, 1 - i, ja[i]] & masks[n, 1 - i]).any()
        found.add((int(n), i, int(ja[i])))
    expected = {
        (n, i, a)
        for n in range(len(states))
        for i in range(2)
        for a in range(NUM_ACTIONS)
        if not masks[n, i, a] and not (bad[n, i, 1 - i, a] & masks[n, 1 - i]).any()
    }
    assert found == expected
    few, _ = gridworld_overblocked(ev, limit=7)
    assert len(few) == 7
    result = search_gridworld(shield, liveness=False, permissive=7)
    assert result.overblocked_rows == 7 and int((~result.rows.unsafe).sum()) == 7


@pytest.mark.parametrize(
    "field",
    [
        "every",
        "permissive",
        "final_rounds",
        "certify_rounds",
        "deadlocks",
        "final_repair",
        "pose_configurations",
    ],
)
def test_a_negative_counterexample_count_is_refused_naming_its_field(field: str) -> None:
    from shieldkit.config import CounterexampleConfig

    with pytest.raises(ShieldkitError, match=f"counterexamples.{field} must be >= 0"):
        CounterexampleConfig(**{field: -1})  # type: ignore[arg-type]


def test_a_search_cache_reuses_the_states_until_the_buffer_changes_and_finds_the_same() -> None:
    from shieldkit.counterexamples import SearchCache, near_collision_poses
    from shieldkit.envs import make

    env = make("overcooked", layout="cramped_room", num_envs=4, seed=2)
    buffer = ReplayBuffer(4_000, 4, 2, env.obs_dim, env.state_dim)
    rng = np.random.default_rng(2)

    def steps(n: int) -> None:
        for _ in range(n):
            actions = rng.integers(0, env.num_actions, (4, 2))
            obs, state = env.encode(env.get_states()), env.state()
            _, _, _, _, info = env.step(actions)
            buffer.add(obs, state, actions, info["unsafe"], np.zeros(4, bool))

    steps(30)
    poses, cache, shield = near_collision_poses(env), SearchCache(), _AllowAll(env)
    first = cache.states(env.layout, buffer, 80, 2, poses)
    assert cache.states(env.layout, buffer, 80, 2, poses) is first
    cached = search_overcooked(shield, env.layout, buffer, 80, 10, 2, poses, cache)
    plain = search_overcooked(shield, env.layout, buffer, 80, 10, 2, poses)
    assert cached.unsafe_rows == plain.unsafe_rows > 0
    assert np.array_equal(cached.rows.obs, plain.rows.obs)
    steps(1)
    assert cache.states(env.layout, buffer, 80, 2, poses) is not first
    assert cache.states(env.layout, buffer, 40, 2, poses) is not first
