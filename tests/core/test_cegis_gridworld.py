"""``shieldkit.cegis.gridworld``: the search of a gridworld shield on every state."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from shieldkit.cegis.gridworld import search_gridworld
from shieldkit.envs.gridworld import NUM_ACTIONS, enumerate_states, load_layout, unsafe
from shieldkit.table import TableShield, stay_only
from tests.core.cegis_fixtures import all_joint_actions


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_gridworld_round_finds_exactly_the_violations_of_a_planted_shield(seed: int) -> None:
    layout = load_layout("isr")
    states = enumerate_states(layout, 2)
    masks = np.random.default_rng(seed).random((len(states), 2, NUM_ACTIONS)) < 0.6
    masks[..., 0] = True  # nonempty sets
    shield = TableShield(layout, 2, states, masks, np.ones((2, NUM_ACTIONS), bool))
    found = search_gridworld(shield, liveness=False)
    # Brute force: every state x every joint action, allowed and unsafe by the simulator.
    joints = all_joint_actions(2)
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
    from shieldkit.cegis.gridworld import gridworld_replay_targets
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


def test_overblocked_rows_are_blocked_actions_that_could_be_allowed_without_a_violation() -> None:
    from shieldkit.cegis.gridworld import gridworld_overblocked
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
