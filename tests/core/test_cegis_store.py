"""``shieldkit.cegis.store``: the counterexample store and the minibatches that draw from it."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.cegis.rows import CounterexampleRows
from shieldkit.cegis.store import CounterexampleStore, StoreSampler, store_sequences
from shieldkit.checkpoint import load_checkpoint, save_checkpoint
from shieldkit.errors import ShieldkitError
from shieldkit.replay import ReplayBuffer
from shieldkit.shield import ShieldConfig, ShieldNetConfig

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
    batch = StoreSampler(store, fraction)(_filled_buffer(), config, np.random.default_rng(1), None)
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
    a = StoreSampler(empty, 0.5)(buffer, config, np.random.default_rng(7), None)
    b = buffer.sample(6, 5, np.random.default_rng(7), 0.5)
    for name in ("obs", "state", "joint_actions", "unsafe"):
        assert torch.equal(getattr(a, name), getattr(b, name))


# -- gridworld -----------------------------------------------------------------------------------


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
