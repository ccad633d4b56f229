"""The ``cegis`` counterexample store, and the shield minibatches that draw from it.

The store is bounded and deduplicated: a (obs, state, joint action) row is held once; a row
found again is refreshed (its ``found`` round is the latest search that found it) and, when the
store is full, the rows found longest ago are dropped first. Rows that the shield has learned
stay in the store until they age out, so that the shield keeps seeing them (they are retention
data as much as corrections). ``StoreSampler`` is the ``shield_losses.BatchSampler`` that draws
a fixed fraction of every shield minibatch from the store, next to the replay buffer.
Shapes: M rows, N transitions, K agents, S state features.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from shieldkit.cegis.rows import ROW_FIELDS, CounterexampleRows
from shieldkit.errors import ShieldkitError
from shieldkit.replay import ReplayBatch, ReplayBuffer
from shieldkit.shield import ShieldConfig


def _as_uint8(name: str, array: np.ndarray) -> np.ndarray:
    out = np.asarray(array)
    if out.dtype == np.uint8:  # the searches' rows: nothing to convert or check
        return out
    converted = out.astype(np.uint8)
    if not np.array_equal(converted, out):
        raise ShieldkitError(f"counterexample store: {name} must hold integers in [0, 255]")
    return converted


class CounterexampleStore:
    """A bounded, deduplicated store of labelled (obs, state, joint action) rows.

    ``capacity`` rows at most; ``num_agents`` K, ``obs_dim``, ``state_dim`` S. Rows are kept in
    the order they were first added. A row is identified by its bytes (obs, state, joint
    action); adding it again refreshes its ``found`` round and takes the new label. When more
    than ``capacity`` rows are held, those with the oldest ``found`` round go first (ties: the
    earliest added).

    The rows live in ``capacity`` preallocated slots: a new row takes a free slot or the slot
    of a row it evicts, so an ``add`` copies only the rows it adds (a full Overcooked store is
    about 100 MB). ``_order`` lists the slots in the order their rows were first added, which
    is the order that ``rows``, ``found``, ``sample`` and ``state_dict`` see.
    """

    def __init__(self, capacity: int, num_agents: int, obs_dim: int, state_dim: int) -> None:
        if min(capacity, num_agents, obs_dim) <= 0 or state_dim < 0:
            raise ShieldkitError("counterexample store sizes must be positive")
        self.capacity = capacity
        self.num_agents = num_agents
        self.obs_dim = obs_dim
        self.state_dim = state_dim
        # np.zeros: pages a store never fills are never touched.
        self._slots = CounterexampleRows.empty(num_agents, obs_dim, state_dim, rows=capacity)
        self._slot_found = np.zeros(capacity, np.int64)
        self._slot_serial = np.zeros(capacity, np.int64)  # when the slot's row was first added
        self._slot_key: list[bytes] = [b""] * capacity
        self._order = np.zeros(0, np.intp)  # held slots, earliest added first
        self._next_serial = 0
        self._index: dict[bytes, int] = {}  # row bytes -> slot

    def __len__(self) -> int:
        return int(self._order.size)

    @property
    def rows(self) -> CounterexampleRows:
        """The held rows in the order first added (a copy)."""
        return CounterexampleRows(*(getattr(self._slots, n)[self._order] for n in ROW_FIELDS))

    @property
    def found(self) -> np.ndarray:
        """int64 [M]: the search round that last found each held row (a copy)."""
        return self._slot_found[self._order]

    def _keys(self, rows: CounterexampleRows) -> list[bytes]:
        m, k = len(rows), self.num_agents
        flat = np.concatenate(
            [
                rows.obs.reshape(m, k * self.obs_dim),
                rows.state.reshape(m, self.state_dim),
                rows.joint_actions.reshape(m, k),
            ],
            axis=1,
        )
        flat = np.ascontiguousarray(flat)
        return [flat[i].tobytes() for i in range(m)]

    def _check(self, rows: CounterexampleRows) -> CounterexampleRows:
        m, k = len(rows), self.num_agents
        shapes = {
            "obs": (m, k, self.obs_dim),
            "state": (m, self.state_dim),
            "joint_actions": (m, k),
            "unsafe": (m,),
        }
        rows = dataclasses.replace(rows, target_agents=rows.agents_targeted())
        shapes["target_agents"] = (m, k)
        for name, shape in shapes.items():
            if np.shape(getattr(rows, name)) != shape:
                raise ShieldkitError(
                    f"counterexample store: {name} has shape "
                    f"{list(np.shape(getattr(rows, name)))}, expected {list(shape)}"
                )
        return CounterexampleRows(
            obs=_as_uint8("obs", rows.obs),
            state=_as_uint8("state", rows.state),
            joint_actions=_as_uint8("joint_actions", rows.joint_actions),
            unsafe=np.asarray(rows.unsafe, bool),
            target_agents=rows.agents_targeted(),
        )

    def add(self, rows: CounterexampleRows, found: int) -> int:
        """Add ``rows`` found in search round ``found``; returns how many were new."""
        rows = self._check(rows)  # every field set, target_agents included
        keys = self._keys(rows)
        hit_slots: list[int] = []
        hit_rows: list[int] = []
        new_rows: list[int] = []
        new_keys: dict[bytes, int] = {}
        for i, key in enumerate(keys):
            at = self._index.get(key)
            if at is not None:
                hit_slots.append(at)
                hit_rows.append(i)
            elif key in new_keys:  # a duplicate within ``rows``: the later label wins
                new_rows[new_keys[key]] = i
            else:
                new_keys[key] = len(new_rows)
                new_rows.append(i)
        # A row held and found twice in ``rows``: its last occurrence's label wins (numpy does
        # not promise which of repeated indices an assignment applies).
        slots_hit = np.asarray(hit_slots, np.intp)
        _, first_from_end = np.unique(slots_hit[::-1], return_index=True)
        last = slots_hit.size - 1 - first_from_end
        slots_hit, rows_hit = slots_hit[last], np.asarray(hit_rows, np.intp)[last]
        self._slot_found[slots_hit] = found
        self._slots.unsafe[slots_hit] = rows.unsafe[rows_hit]
        slot_targets = self._slots.target_agents
        assert slot_targets is not None  # set by ``CounterexampleRows.empty``
        slot_targets[slots_hit] = rows.agents_targeted()[rows_hit]

        take = np.asarray(new_rows, np.intp)
        held = self._order
        serial = self._next_serial + np.arange(take.size, dtype=np.int64)
        self._next_serial += int(take.size)
        if held.size + take.size <= self.capacity:
            kept_new = np.arange(take.size)
            free = np.arange(held.size, held.size + take.size)
            survivors = held
        else:
            # Newest ``found`` first, earliest added first among equals.
            found_all = np.concatenate([self._slot_found[held], np.full(take.size, found)])
            serial_all = np.concatenate([self._slot_serial[held], serial])
            ranked = np.lexsort((serial_all, -found_all))
            keep, drop = ranked[: self.capacity], ranked[self.capacity :]
            dropped = held[drop[drop < held.size]]
            for slot in dropped.tolist():
                del self._index[self._slot_key[slot]]
            kept_new = np.sort(keep[keep >= held.size]) - held.size
            # ``held`` is in the order added, so sorted positions keep that order. ``keep`` is
            # rank order, ascending runs within each ``found`` round, which timsort ("stable")
            # merges in a fraction of quicksort's time.
            survivors = held[np.sort(keep[keep < held.size], kind="stable")]
            # The held slots are always 0..len - 1: the tail, then the slots just freed.
            free = np.concatenate([np.arange(held.size, self.capacity), dropped])
        src = take[kept_new]
        for name in ROW_FIELDS:
            getattr(self._slots, name)[free] = getattr(rows, name)[src]
        self._slot_found[free] = found
        self._slot_serial[free] = serial[kept_new]
        for slot, i in zip(free.tolist(), src.tolist()):
            self._slot_key[slot] = keys[i]
            self._index[keys[i]] = slot
        # Survivors in the order added, then the new rows, whose serials exceed every held one's
        # and rise with ``kept_new``: the order added, with no sort.
        self._order = np.concatenate([survivors, free])
        return int(take.size)

    def _set(self, rows: CounterexampleRows, found: np.ndarray) -> None:
        m = len(rows)
        for name in ROW_FIELDS:
            getattr(self._slots, name)[:m] = getattr(rows, name)
        self._slot_found[:m] = found
        self._slot_serial[:m] = np.arange(m)
        self._next_serial = m
        self._order = np.arange(m, dtype=np.intp)
        keys = self._keys(rows)
        self._slot_key[:m] = keys
        self._index = {key: i for i, key in enumerate(keys)}

    def sample(
        self, n: int, rng: np.random.Generator, unsafe_only: bool = False, balanced: bool = False
    ) -> ReplayBatch:
        """``n`` rows drawn uniformly with replacement, as a ReplayBatch (float32 obs/state);
        ``unsafe_only``: from the rows labelled unsafe alone (all rows if there are none);
        ``balanced``: half of them (rounded up) from the unsafe rows and the rest from the safe
        rows, each uniformly, when the store holds both (so that neither label swamps the
        draws when one outnumbers the other a hundredfold).

        ``allow`` is set on the safe rows (progress and over-blocked joint actions): their
        target goes to the allowed decision min_i F_i, see ``shield_losses.shield_loss``.
        """
        if len(self) == 0:
            raise ShieldkitError("counterexample store is empty")
        labels = self._slots.unsafe[self._order]  # by rank: the order first added
        unsafe_rows = np.flatnonzero(labels) if unsafe_only else np.zeros(0, np.intp)
        if unsafe_rows.size:
            pick = unsafe_rows[rng.integers(0, unsafe_rows.size, size=n)]
        elif balanced and not unsafe_only and labels.any() and not labels.all():
            bad, good = np.flatnonzero(labels), np.flatnonzero(~labels)
            half = (n + 1) // 2
            pick = np.concatenate(
                [
                    bad[rng.integers(0, bad.size, size=half)],
                    good[rng.integers(0, good.size, size=n - half)],
                ]
            )
        else:
            pick = rng.integers(0, len(self), size=n)
        slot = self._order[pick]
        unsafe = self._slots.unsafe[slot]
        return ReplayBatch(
            obs=torch.from_numpy(self._slots.obs[slot].astype(np.float32)),
            state=torch.from_numpy(self._slots.state[slot].astype(np.float32)),
            joint_actions=torch.from_numpy(self._slots.joint_actions[slot].astype(np.int64)),
            unsafe=torch.from_numpy(unsafe),
            allow=torch.from_numpy(~unsafe),
            target_agents=torch.from_numpy(self._slots.agents_targeted()[slot]),
        )

    def state_dict(self) -> dict[str, np.ndarray]:
        """The held rows, their ``found`` rounds and the store's sizes (for checkpoints)."""
        rows = self.rows
        out = {name: getattr(rows, name) for name in ROW_FIELDS}
        out["found"] = self.found
        sizes = (self.capacity, self.num_agents, self.obs_dim, self.state_dim)
        out["sizes"] = np.array(sizes, np.int64)
        return out

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore ``state_dict()`` output into a store of the same sizes."""
        # ``target_agents`` is absent from the checkpoints written before it existed: those
        # rows target all agents, as they did then.
        required = [name for name in ROW_FIELDS if name != "target_agents"]
        missing = [name for name in (*required, "found", "sizes") if name not in state]
        if missing:
            raise ShieldkitError(f"counterexample store state lacks {', '.join(missing)}")
        sizes = (self.capacity, self.num_agents, self.obs_dim, self.state_dim)
        if tuple(int(v) for v in np.asarray(state["sizes"]).reshape(-1)) != sizes:
            raise ShieldkitError(
                f"counterexample store state has sizes {np.asarray(state['sizes']).tolist()}, "
                f"expected {list(sizes)}"
            )
        rows = self._check(
            CounterexampleRows(
                obs=np.asarray(state["obs"]),
                state=np.asarray(state["state"]),
                joint_actions=np.asarray(state["joint_actions"]),
                unsafe=np.asarray(state["unsafe"]),
                target_agents=state.get("target_agents"),
            )
        )
        found = np.asarray(state["found"], np.int64)
        if found.shape != (len(rows),) or len(rows) > self.capacity:
            raise ShieldkitError("counterexample store state is inconsistent")
        self._set(rows, found.copy())


def store_sequences(config: ShieldConfig, fraction: float) -> int:
    """Sequences of each shield minibatch drawn from the counterexample store:
    round(``batch_sequences`` x ``fraction``) (``CounterexampleConfig.fraction``)."""
    return round(config.batch_sequences * fraction)


@dataclass(frozen=True)
class StoreSampler:
    """The ``shield_losses.BatchSampler`` of the ``cegis`` method (not in the paper): shield
    minibatches that mix replay and counterexample rows.

    Of each minibatch's ``batch_sequences`` sequences, ``store_sequences(config, fraction)``
    are ``sequence_length`` rows each drawn uniformly from a nonempty ``store``; those rows
    come after the replay buffer's (``sample_minibatch``'s draws). With an empty store and no
    ``replay_targets``, the draws are exactly the paper's.
    """

    store: CounterexampleStore
    """The counterexample store the store rows are drawn from."""

    fraction: float
    """The fraction of every minibatch's sequences drawn from the store."""

    unsafe_only: bool = False
    """Draw the store rows from its unsafe rows alone (the certify rounds)."""

    balanced: bool = False
    """Draw half of the store rows from its unsafe and half from its safe rows."""

    replay_targets: Callable[[ReplayBatch], torch.Tensor] | None = None
    """Gives the replay rows their ``target_agents`` (bool [N, K]) from the batch (gridworld
    with K >= 3: ``cegis.gridworld.gridworld_replay_targets``); None: every agent."""

    def __call__(
        self,
        buffer: ReplayBuffer,
        config: ShieldConfig,
        rng: np.random.Generator,
        weights: np.ndarray | None,
    ) -> ReplayBatch:
        """One minibatch: the replay rows first (``ReplayBuffer.sample`` with
        ``unsafe_fraction`` and ``weights``), then the store rows."""
        store = self.store
        from_store = store_sequences(config, self.fraction) if len(store) else 0
        from_replay = config.batch_sequences - from_store
        parts = []
        if from_replay:
            replay = buffer.sample(
                from_replay, config.sequence_length, rng, config.unsafe_fraction, weights
            )
            if self.replay_targets is not None:
                replay = dataclasses.replace(replay, target_agents=self.replay_targets(replay))
            parts.append(replay)
        if from_store:
            rows = from_store * config.sequence_length
            parts.append(store.sample(rows, rng, self.unsafe_only, self.balanced))
        return parts[0] if len(parts) == 1 else ReplayBatch.concat(parts)
