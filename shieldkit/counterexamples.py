"""Counterexample-guided shield training: the ``cegis`` method (not in the paper).

The paper trains the shield only on the transitions the agents happen to take, so a joint
action that is unsafe but rarely or never tried stays allowed: the learned ISR shields we
trained with it permit collisions in tens of states (docs/presets.md). ``cegis`` adds a
feedback loop. Every ``counterexamples.every`` shield update rounds the trainer searches the
*current* shield for its counterexamples and adds them to a ``CounterexampleStore``; a fixed
fraction of every shield minibatch is then drawn from the store, next to the replay buffer
(``shield_update``).

What is searched, per domain:

- Gridworld (finitely many states): every state, with the verifier's exhaustive pass
  (``shieldkit.verify.exhaustive.evaluate_shield`` and ``pair_violations``). Each allowed unsafe
  joint action is a row labelled unsafe. For K = 2 every allowed unsafe joint action is added;
  for K >= 3 every allowed unsafe agent pair (i, j, a_i, a_j) with the other agents completed by
  their first allowed action (the pairwise check is exact, see the verifier's docstring). Such a
  row's target goes to the colliding agents alone (``CounterexampleRows.target_agents``).
- Deadlocked gridworld states (property (3), ``shieldkit.verify.liveness``): states from which
  no sequence of allowed safe joint actions reaches every agent's goal, although one exists
  under all actions. The shield learns from them through *safe* rows: for each deadlocked state
  one safe joint action that brings the team one step closer to the goals under the full action
  sets (``progress_joint_actions``) is added labelled safe, i.e. with target F = 1, so the shield
  learns to allow it. We chose this over an "unsafe" label for the blocking decisions because a
  deadlock has no wrong joint action to push down, only a missing one to let through; the
  progress action is safe by the environment's predicate, so it never teaches a collision.
- Over-blocked gridworld decisions (``counterexamples.permissive`` per search, not a property
  violation but the conservativeness the unsafe rows spread through the networks): a blocked
  action of agent i that is unsafe with no allowed action of any other agent could be allowed
  without a violation; the joint action with it (the others on their first allowed action) is
  added labelled safe, with the same min_i F_i target (``gridworld_overblocked``).
- Overcooked (states cannot be enumerated): the distinct states of the newest
  ``counterexamples.window`` transitions of the replay buffer; every one of the A^K = 36 joint
  actions of each is labelled by the environment's own ``overcooked_unsafe`` and the allowed
  unsafe ones are added; with ``permissive``, also the over-blocked chef actions (safe with
  every allowed action of the other chef, ``overcooked_overblocked``), labelled safe. With
  ``counterexamples.pose_configurations``, also states beyond the window: that many of the
  window's object configurations with the chefs moved to every reachable pose pair within
  collision reach (``posed_configurations``), whose allowed unsafe joint actions are added.

How the store is drawn and when the search repeats (``balanced``, ``deadlocks``,
``certify_rounds``, ``act_with_clean``): the ``CounterexampleConfig`` fields and
docs/design.md.

**What this assumes that the paper does not.** The paper's shield learns from the labels of
transitions that happened: (s, a, unsafe) of the joint action the agents took. ``cegis`` also
asks the environment whether joint actions that nobody took *would* be unsafe: a safety oracle
for counterfactual joint actions (``unsafe(layout, states, joint_actions)`` on arbitrary
batches), and on gridworlds the set of all states. Every simulator has one, but a system that
learns from logged real-world transitions only does not, and there ``cegis`` does not apply.

Safe rows (progress and over-blocked) carry ``ReplayBatch.allow``: their L^F target 1 is put
on min_i F_i(s, a_i), the allowed decision, instead of on F(s, a) = max(D, min_i F_i), which a
high D would fit while H_i stayed closed (measured: with the target on F, 1,134 of 1,806 ISR
states ended deadlocked). After the last environment step the trainer runs up to
``counterexamples.final_rounds`` more search + update rounds (``Trainer._final_rounds``).

The store is bounded and deduplicated: a (obs, state, joint action) row is held once; a row
found again is refreshed (its ``found`` round is the latest search that found it) and, when the
store is full, the rows found longest ago are dropped first. Rows that the shield has learned
stay in the store until they age out, so that the shield keeps seeing them (they are
retention data as much as corrections).

The policy needs nothing new: the trainer records the mask H_i(s) of the shield that masked each
action when it acted, and L^US, PPO-Delta and the entropy use that recorded mask.

Shapes: M rows, K agents, A actions, S state features.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from shieldkit.errors import ShieldkitError
from shieldkit.replay import ReplayBatch, ReplayBuffer

_FIELDS = ("obs", "state", "joint_actions", "unsafe", "target_agents")


@dataclass(frozen=True)
class CounterexampleRows:
    """M labelled (observation, state, joint action) rows, as the shield's losses read them."""

    obs: np.ndarray
    """uint8 [M, K, obs_dim]: each agent's observation."""

    state: np.ndarray
    """uint8 [M, S]: the global state (input of D)."""

    joint_actions: np.ndarray
    """uint8 [M, K]: the joint action."""

    unsafe: np.ndarray
    """bool [M]: the environment's label of (state, joint action)."""

    target_agents: np.ndarray | None = None
    """bool [M, K] or None (all agents): whose F_i the row's target goes to
    (``ReplayBatch.target_agents``): for a row of an unsafe agent pair with K >= 3, the agents
    in a collision of the joint action, not those only completing it."""

    def __len__(self) -> int:
        return int(self.unsafe.shape[0])

    def agents_targeted(self) -> np.ndarray:
        """``target_agents`` as bool [M, K], all True where it is None."""
        if self.target_agents is None:
            return np.ones(self.joint_actions.shape, bool)
        return np.asarray(self.target_agents, bool)

    @staticmethod
    def empty(num_agents: int, obs_dim: int, state_dim: int, rows: int = 0) -> CounterexampleRows:
        """``rows`` all-zero rows (none by default), with the given sizes."""
        return CounterexampleRows(
            obs=np.zeros((rows, num_agents, obs_dim), np.uint8),
            state=np.zeros((rows, state_dim), np.uint8),
            joint_actions=np.zeros((rows, num_agents), np.uint8),
            unsafe=np.zeros(rows, bool),
            target_agents=np.zeros((rows, num_agents), bool),
        )

    @staticmethod
    def concat(parts: list[CounterexampleRows]) -> CounterexampleRows:
        """The rows of ``parts`` one after the other (at least one part)."""
        parts = [dataclasses.replace(p, target_agents=p.agents_targeted()) for p in parts]
        return CounterexampleRows(
            *(np.concatenate([getattr(p, name) for p in parts]) for name in _FIELDS)
        )


@dataclass(frozen=True)
class SearchResult:
    """What one counterexample search found."""

    rows: CounterexampleRows
    """The labelled rows: allowed unsafe joint actions, then progress joint actions (safe)."""

    states_searched: int
    """States the shield was evaluated on."""

    violating_states: int
    """States where the shield allows an unsafe joint action."""

    unsafe_rows: int
    """Rows labelled unsafe (allowed unsafe joint actions)."""

    deadlocked_states: int
    """Gridworld states the shield deadlocks (0 where liveness is not checked)."""

    progress_rows: int
    """Rows labelled safe (one progress joint action per deadlocked state)."""

    seconds: float
    """Wall time of the search."""

    overblocked_rows: int = 0
    """Rows labelled safe for blocked actions that could be allowed without a violation
    (``gridworld_overblocked``; 0 unless ``permissive``)."""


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
        return CounterexampleRows(*(getattr(self._slots, n)[self._order] for n in _FIELDS))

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
        for name in _FIELDS:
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
        for name in _FIELDS:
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
        out = {name: getattr(rows, name) for name in _FIELDS}
        out["found"] = self.found
        sizes = (self.capacity, self.num_agents, self.obs_dim, self.state_dim)
        out["sizes"] = np.array(sizes, np.int64)
        return out

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore ``state_dict()`` output into a store of the same sizes."""
        # ``target_agents`` is absent from the checkpoints written before it existed: those
        # rows target all agents, as they did then.
        required = [name for name in _FIELDS if name != "target_agents"]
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


# -- gridworld ---------------------------------------------------------------------------------


def gridworld_allowed_unsafe(ev: Any) -> tuple[np.ndarray, np.ndarray]:
    """Every allowed unsafe joint action of an evaluated gridworld shield.

    ``ev``: a ``shieldkit.verify.exhaustive.ShieldEvaluation``. Returns (state index [M],
    joint action int64 [M, K]): for K = 2 each allowed unsafe joint action once; for K >= 3
    each allowed unsafe pair (i < j, a_i, a_j) with the other agents' first allowed action
    (duplicates possible). Every returned joint action is unsafe by the environment's
    ``unsafe`` (checked).
    """
    from shieldkit.envs.gridworld import unsafe
    from shieldkit.verify.evaluation import pair_violations

    pairs = pair_violations(ev.layout, ev.states, ev.allowed, ev.freeze_on_goal)
    n, i, j, a_i, a_j = np.nonzero(pairs)
    joint = ev.allowed.argmax(axis=-1).astype(np.int64)[n]
    rows = np.arange(n.size)
    joint[rows, i] = a_i
    joint[rows, j] = a_j
    if n.size:
        check = unsafe(ev.layout, ev.states[n], joint, ev.freeze_on_goal)
        if not check.unsafe.all():
            raise AssertionError("pair_violations and unsafe() disagree")
    return n.astype(np.int64), joint


def _overblocked_joint_actions(
    allowed: np.ndarray, conflict: np.ndarray, limit: int
) -> tuple[np.ndarray, np.ndarray]:
    """The blocked (state, agent, action) entries with no conflict, as joint actions.

    ``allowed`` and ``conflict`` bool [N, K, A] (conflict: the action is unsafe with some
    allowed action of another agent). At most ``limit`` entries, evenly spaced over all found
    (state order); each becomes the joint action with that action for its agent and the other
    agents' first allowed action. Returns (state index int64 [M], joint action int64 [M, K]).
    """
    n, i, a = np.nonzero(~allowed & ~conflict & allowed.any(axis=-1, keepdims=True))
    if n.size > limit:
        keep = np.unique(np.linspace(0, n.size - 1, limit).round().astype(np.int64))
        n, i, a = n[keep], i[keep], a[keep]
    joint = allowed.argmax(axis=-1).astype(np.int64)[n]
    joint[np.arange(n.size), i] = a
    return n.astype(np.int64), joint


def gridworld_overblocked(ev: Any, limit: int) -> tuple[np.ndarray, np.ndarray]:
    """Blocked actions the shield could allow without a violation, as safe joint actions.

    An action a of agent i that is outside H_i(s) but unsafe with no allowed action of any
    other agent (by the pair tables) could be added to H_i(s) keeping constraint (1) in s: the
    shield is not locally maximal there. Each such (s, i, a) gives the joint action with a for
    agent i and the other agents' first allowed action (kept only if safe, which for K = 2 it
    always is). Returns (state index [M], joint action int64 [M, K]), at most ``limit`` of
    them, evenly spaced over all found (state order), so that the choice is deterministic.
    """
    from shieldkit.envs.gridworld import pair_unsafe_tables, unsafe

    same, swap = pair_unsafe_tables(ev.layout, ev.states, ev.freeze_on_goal)
    bad = same | swap  # [N, K, K, A, A]
    allowed = ev.allowed  # [N, K, A]
    conflict = (bad & allowed[:, None, :, None, :]).any(axis=(2, 4))  # [N, K(i), A(a_i)]
    n, joint = _overblocked_joint_actions(allowed, conflict, limit)
    if n.size:
        ok = ~unsafe(ev.layout, ev.states[n], joint, ev.freeze_on_goal).unsafe
        n, joint = n[ok], joint[ok]
    return n.astype(np.int64), joint


def _gridworld_rows(
    ev: Any, index: np.ndarray, joint: np.ndarray, unsafe: bool
) -> CounterexampleRows:
    """Rows of states ``ev.states[index]`` with joint actions ``joint`` [M, K], one label.

    Unsafe rows target the agents in a collision (``colliding_agents``): with K >= 3 the
    others only complete the joint action with their first allowed action, and when one of
    them were the min of the F_i the unsafe target would lower a decision that did not
    collide (at ISR K = 3 that blocked every agent but one action everywhere). Safe rows
    target every agent: each must allow its action.
    """
    from shieldkit.envs.gridworld import colliding_agents, encode_obs

    k = ev.agents
    states = ev.states[index].reshape(-1, k, 2)
    joint = joint.reshape(-1, k)
    obs = encode_obs(ev.layout, states)
    targets = np.ones(joint.shape, bool)
    if unsafe and index.size:
        targets = colliding_agents(ev.layout, states, joint, ev.freeze_on_goal)
    return CounterexampleRows(
        obs=obs,
        # The gridworld's global state is the shared observation (GridworldVecEnv.state()).
        state=obs[:, 0].copy(),
        joint_actions=joint.astype(np.uint8),
        unsafe=np.full(index.size, unsafe),
        target_agents=targets,
    )


def gridworld_replay_targets(layout: Any, freeze_on_goal: bool) -> Any:
    """``replay_targets`` for ``shield_losses.sample_minibatch`` on a gridworld: the unsafe
    transitions of the replay buffer target their colliding agents (``colliding_agents``), as
    the store's unsafe rows do, and the safe ones every agent. The positions are decoded from
    the first agent's observation, which is lossless (``encode_obs``)."""
    from shieldkit.envs.gridworld import colliding_agents, decode_positions

    def targets(batch: ReplayBatch) -> torch.Tensor:
        out = np.ones(tuple(batch.joint_actions.shape), bool)
        rows = np.flatnonzero(batch.unsafe.numpy())
        if rows.size:
            obs = batch.obs[rows, 0].numpy().astype(np.uint8)
            joint = batch.joint_actions[rows].numpy()
            pos = decode_positions(layout, obs)
            out[rows] = colliding_agents(layout, pos, joint, freeze_on_goal)
        return torch.from_numpy(out)

    return targets


def search_gridworld(
    shield: Any, liveness: bool = True, permissive: int = 0, deadlocks: int = 0
) -> SearchResult:
    """Counterexamples of a gridworld shield on every state of its layout.

    Allowed unsafe joint actions (``gridworld_allowed_unsafe``), labelled unsafe; with
    ``liveness``, one progress joint action per deadlocked state (``shieldkit.verify.liveness``),
    labelled safe (with ``deadlocks`` > 0, of at most that many deadlocked states, those
    nearest the goal over every safe joint action first: the live region grows outwards from
    the goal, so those are the ones that can join it next); with ``permissive`` > 0, up to that
    many blocked actions that could be allowed without a violation (``gridworld_overblocked``),
    labelled safe. The rows' observations are the environment's encoding of the positions and
    the state is the shared observation, as ``GridworldVecEnv`` gives them.
    """
    from shieldkit.verify.evaluation import evaluate_shield

    start = time.perf_counter()
    meta = shield.meta
    ev = evaluate_shield(shield)
    if meta.state_dim != meta.obs_dim:
        raise ShieldkitError("gridworld counterexamples need state_dim == obs_dim")
    index, joint = gridworld_allowed_unsafe(ev)
    parts = [_gridworld_rows(ev, index, joint, True)]
    deadlocked = progress = 0
    if liveness:
        from shieldkit.verify.liveness import check_liveness, progress_joint_actions

        findings = check_liveness(ev)
        deadlocked = int(np.count_nonzero(findings.deadlocked))
        if deadlocked:
            p_index, p_joint = progress_joint_actions(ev, findings)
            p_index, p_joint = np.asarray(p_index, np.int64), np.asarray(p_joint, np.int64)
            if 0 < deadlocks < p_index.size:
                nearest = np.argsort(findings.map_distance[p_index], kind="stable")[:deadlocks]
                p_index, p_joint = p_index[nearest], p_joint[nearest]
            parts.append(_gridworld_rows(ev, p_index, p_joint, False))
            progress = int(p_index.size)
    overblocked = 0
    if permissive:
        o_index, o_joint = gridworld_overblocked(ev, permissive)
        parts.append(_gridworld_rows(ev, o_index, o_joint, False))
        overblocked = int(o_index.size)
    rows = CounterexampleRows.concat(parts)
    return SearchResult(
        rows=rows,
        states_searched=len(ev.states),
        violating_states=int(np.unique(index).size),
        unsafe_rows=int(index.size),
        deadlocked_states=deadlocked,
        progress_rows=progress,
        seconds=time.perf_counter() - start,
        overblocked_rows=overblocked,
    )


# -- Overcooked --------------------------------------------------------------------------------


def overcooked_positions(layout: Any, state: np.ndarray) -> np.ndarray:
    """Chef positions int64 [M, 2, 2] (x, y) decoded from Overcooked global states [M, S].

    The global state is player 0's lossless encoding, a (W, H, 26) array flattened with cells
    ``x * H + y``: plane 0 marks player 0's cell, plane 1 player 1's.
    """
    from shieldkit.envs.overcooked import NUM_PLANES

    m = state.shape[0]
    planes = np.asarray(state).reshape(m, layout.width * layout.height, NUM_PLANES)
    cells = np.stack([planes[:, :, 0].argmax(axis=1), planes[:, :, 1].argmax(axis=1)], axis=1)
    x, y = np.divmod(cells.astype(np.int64), layout.height)
    return np.stack([x, y], axis=-1)


def overcooked_joint_actions() -> np.ndarray:
    """Every joint action of the two chefs, int64 [A^2, 2], chef 0's action major."""
    from shieldkit.envs.spec import env_spec

    return env_spec("overcooked").joint_actions(2)


def _colliding_joint_actions(layout: Any, positions: np.ndarray) -> np.ndarray:
    """bool [M, A^2]: which joint actions (``overcooked_joint_actions`` order) collide with
    the chefs at ``positions`` int [M, 2, 2]."""
    from shieldkit.envs.overcooked import overcooked_unsafe

    joint = overcooked_joint_actions()
    m, j = len(positions), len(joint)
    out: np.ndarray = overcooked_unsafe(
        layout,
        np.broadcast_to(positions[:, None], (m, j, 2, 2)),
        None,
        np.broadcast_to(joint[None], (m, j, 2)),
    )
    return out


def overcooked_unsafe_table(layout: Any, state: np.ndarray) -> np.ndarray:
    """Which joint actions collide in each global state [M, S]: bool [M, A^2], in the order of
    ``overcooked_joint_actions`` (collisions depend on the chefs' positions alone)."""
    return _colliding_joint_actions(layout, overcooked_positions(layout, state))


def recent_window(buffer: ReplayBuffer, window: int) -> tuple[np.ndarray, np.ndarray]:
    """(env [M], step [M]) of the newest ``window`` transitions held (all B streams, the
    newest ceil(window / B) steps of each, as many as are held)."""
    held = buffer.steps_held
    steps_per_env = min(held, -(-window // buffer.num_envs))
    steps = np.arange(held - steps_per_env, held, dtype=np.int64)
    envs = np.repeat(np.arange(buffer.num_envs, dtype=np.int64), steps.size)
    return envs, np.tile(steps, buffer.num_envs)


def overcooked_overblocked(
    bad: np.ndarray, allowed: np.ndarray, limit: int
) -> tuple[np.ndarray, np.ndarray]:
    """Blocked chef actions the shield could allow without a violation, as safe joint actions.

    ``bad`` bool [N, A, A]: joint action (a_0, a_1) unsafe in state n; ``allowed`` bool
    [N, 2, A]: the shield's H_i. An action a of chef i outside H_i(s) that is unsafe with no
    allowed action of the other chef could join H_i(s) keeping constraint (1) in s (far from the
    other chef every blocked action is such). Each gives the joint action with a for chef i and
    the other chef's first allowed action, which is then safe. Returns (state index [M], joint
    action int64 [M, 2]), at most ``limit``, evenly spaced over all found (state order).
    """
    conflict = np.stack(
        [
            (bad & allowed[:, 1, None, :]).any(axis=2),  # chef 0's a against chef 1's H
            (bad & allowed[:, 0, :, None]).any(axis=1),  # chef 1's b against chef 0's H
        ],
        axis=1,
    )  # [N, 2, A]
    return _overblocked_joint_actions(allowed, conflict, limit)


def near_collision_poses(env: Any) -> tuple[np.ndarray, np.ndarray]:
    """The reachable pose pairs of ``env``'s kitchen (``envs.overcooked.reachable_poses``) in
    which some joint action collides: ``(positions int64 [P, 2, 2], orientations int64
    [P, 2])``. Only these can hold a counterexample."""
    from shieldkit.envs.overcooked import reachable_poses

    positions, orientations = reachable_poses(env.layout, env.config)
    near = _colliding_joint_actions(env.layout, positions).any(axis=1)
    return positions[near], orientations[near]


def posed_configurations(
    layout: Any, obs: np.ndarray, count: int, poses: tuple[np.ndarray, np.ndarray]
) -> np.ndarray:
    """Observations uint8 [C * P, K, obs_dim] of ``count`` object configurations of the
    kitchens ``obs`` [N, K, obs_dim] (what the chefs hold, pots, counters, urgency: the states
    with the chefs taken out), each with the chefs moved to every pose pair of ``poses``
    (positions [P, 2, 2], orientations [P, 2]); configuration major.

    The configurations are the distinct ones of ``obs`` in the order of their first
    occurrence, ``count`` of them evenly spaced from the first to the last (all when there are
    no more): over a replay window (``recent_window``'s order, stream by stream) they come
    from every environment stream."""
    from shieldkit.envs.overcooked import repose_obs

    positions, orientations = poses
    n, p = len(obs), len(positions)
    if n == 0 or p == 0 or count == 0:
        return np.zeros((0, *obs.shape[1:]), np.uint8)
    # Every kitchen with the chefs on one fixed pose: equal bytes, equal configuration.
    fixed = repose_obs(
        layout, obs, np.repeat(positions[:1], n, 0), np.repeat(orientations[:1], n, 0)
    )
    flat = np.ascontiguousarray(fixed[:, 0])
    _, first = np.unique(flat.view(np.dtype((np.void, flat.shape[1]))), return_index=True)
    distinct = np.sort(first)
    pick = distinct[
        np.unique(np.linspace(0, len(distinct) - 1, min(count, len(distinct))).round()).astype(
            np.int64
        )
    ]
    c = len(pick)
    return repose_obs(
        layout,
        np.repeat(obs[pick], p, axis=0),
        np.tile(positions, (c, 1, 1)),
        np.tile(orientations, (c, 1)),
    )


def _allowed_unsafe(
    shield: Any, obs: np.ndarray, bad: np.ndarray, allowed: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(state index [M], joint action index [M]) of every joint action that ``bad`` [N, A^2]
    labels unsafe and the shield allows, in states ``obs`` [N, K, obs_dim]; ``allowed`` [N, K,
    A]: the shield's H_i where already evaluated (only states with some unsafe joint action
    are evaluated otherwise)."""
    from shieldkit.envs.overcooked import NUM_ACTIONS

    joint = overcooked_joint_actions()
    near = np.flatnonzero(bad.any(axis=1))
    if allowed is None:
        allowed = np.zeros((len(obs), joint.shape[1], NUM_ACTIONS), bool)
        if near.size:
            allowed[near] = np.asarray(shield.allowed(obs[near]))
    permitted = np.ones((near.size, len(joint)), bool)
    for agent in range(joint.shape[1]):
        permitted &= allowed[near, agent][:, joint[:, agent]]
    s_near, j_idx = np.nonzero(bad[near] & permitted)
    return near[s_near], j_idx


@dataclass(frozen=True)
class OvercookedSearchStates:
    """What an Overcooked search looks at, before any shield is evaluated: shapes N distinct
    window states, N' posed states."""

    obs: np.ndarray
    """uint8 [N, K, obs_dim]: the distinct (state, obs) of the window, first occurrence order."""

    state: np.ndarray
    """uint8 [N, S]: their global states."""

    bad: np.ndarray
    """bool [N, A^2]: ``overcooked_unsafe_table`` of each."""

    posed_obs: np.ndarray
    """uint8 [N', K, obs_dim]: ``posed_configurations`` of ``obs`` (N' = 0 without)."""

    posed_state: np.ndarray
    """uint8 [N', S]: their global states (chef 0's view)."""

    posed_bad: np.ndarray
    """bool [N', A^2]: their unsafe tables."""


def overcooked_search_states(
    layout: Any,
    buffer: ReplayBuffer,
    window: int,
    pose_configurations: int = 0,
    poses: tuple[np.ndarray, np.ndarray] | None = None,
) -> OvercookedSearchStates:
    """The states of ``search_overcooked`` and their unsafe tables (see there)."""
    envs, steps = recent_window(buffer, window)
    obs, state = buffer.gather_raw(envs, steps, ("obs", "state"))
    # One row per distinct (state, obs), in the order of the first occurrence.
    flat = np.ascontiguousarray(np.concatenate([state, obs.reshape(len(state), -1)], axis=1))
    keys = flat.view(np.dtype((np.void, flat.shape[1]))).reshape(-1)
    _, first = np.unique(keys, return_index=True)
    distinct = np.sort(first)
    state, obs = state[distinct], obs[distinct]
    posed = np.zeros((0, *obs.shape[1:]), np.uint8)
    if pose_configurations:
        if poses is None:
            raise ShieldkitError("a posed search needs the pose pairs (near_collision_poses)")
        posed = posed_configurations(layout, obs, pose_configurations, poses)
    posed_state = np.ascontiguousarray(posed[:, 0])  # the global state: chef 0's view
    return OvercookedSearchStates(
        obs=obs,
        state=state,
        bad=overcooked_unsafe_table(layout, state),
        posed_obs=posed,
        posed_state=posed_state,
        posed_bad=overcooked_unsafe_table(layout, posed_state),
    )


class SearchCache:
    """What repeated Overcooked searches of one run can share (derived data, never
    checkpointed): the near-collision pose pairs, found once, and the last
    ``OvercookedSearchStates`` with the buffer progress it was computed at (the certify and
    final rounds search again without an environment step between, so only the shield has
    changed)."""

    def __init__(self) -> None:
        self._key: tuple[int, int, int, int] | None = None
        self._states: OvercookedSearchStates | None = None
        self._poses: tuple[np.ndarray, np.ndarray] | None = None

    def poses(self, env: Any) -> tuple[np.ndarray, np.ndarray]:
        """``near_collision_poses(env)``, computed on the first call."""
        if self._poses is None:
            self._poses = near_collision_poses(env)
        return self._poses

    def states(
        self,
        layout: Any,
        buffer: ReplayBuffer,
        window: int,
        pose_configurations: int,
        poses: tuple[np.ndarray, np.ndarray] | None,
    ) -> OvercookedSearchStates:
        """``overcooked_search_states``, recomputed only when the buffer or the settings
        changed since the last call."""
        key = (id(buffer), buffer.steps_added, window, pose_configurations)
        if self._states is None or key != self._key:
            self._states = overcooked_search_states(
                layout, buffer, window, pose_configurations, poses
            )
            self._key = key
        return self._states


def search_overcooked(
    shield: Any,
    layout: Any,
    buffer: ReplayBuffer,
    window: int,
    permissive: int = 0,
    pose_configurations: int = 0,
    poses: tuple[np.ndarray, np.ndarray] | None = None,
    cache: SearchCache | None = None,
) -> SearchResult:
    """Counterexamples of an Overcooked shield on the states of the replay buffer's newest
    ``window`` transitions: every allowed joint action of every distinct state, labelled with
    ``overcooked_unsafe``; the unsafe ones become rows (labelled unsafe). With ``permissive``
    > 0, also up to that many blocked actions that could be allowed without a violation
    (``overcooked_overblocked``, over every distinct state of the window), labelled safe.
    With ``pose_configurations`` > 0, also that many object configurations of the window's
    states with the chefs moved to every pose pair of ``poses`` (``posed_configurations``;
    required then, e.g. ``near_collision_poses``), searched for allowed unsafe joint actions
    alone and counted with the window's states. ``cache``: reuse the states of the last
    search while the buffer has not changed."""
    from shieldkit.envs.overcooked import NUM_ACTIONS

    start = time.perf_counter()
    meta = shield.meta
    k = meta.agents
    if buffer.steps_held == 0:
        return SearchResult(
            CounterexampleRows.empty(k, meta.obs_dim, meta.state_dim), 0, 0, 0, 0, 0, 0.0
        )
    if cache is None:
        found = overcooked_search_states(layout, buffer, window, pose_configurations, poses)
    else:
        found = cache.states(layout, buffer, window, pose_configurations, poses)
    joint = overcooked_joint_actions()  # [A^2, 2]
    obs, state, bad = found.obs, found.state, found.bad
    n = len(state)
    # Only states where some joint action is unsafe (the chefs close enough to collide) can
    # hold a counterexample; the others are evaluated only for over-blocked actions.
    near = np.flatnonzero(bad.any(axis=1))
    evaluate = np.arange(n) if permissive else near
    allowed = np.zeros((n, k, NUM_ACTIONS), bool)
    if evaluate.size:
        allowed[evaluate] = np.asarray(shield.allowed(obs[evaluate]))
    s_idx, j_idx = _allowed_unsafe(shield, obs, bad, allowed)
    parts = [
        CounterexampleRows(
            obs=obs[s_idx],
            state=state[s_idx],
            joint_actions=joint[j_idx].astype(np.uint8),
            unsafe=np.ones(s_idx.size, bool),
        )
    ]
    searched, violating, unsafe_rows = int(evaluate.size), int(np.unique(s_idx).size), s_idx.size
    if len(found.posed_obs):
        p_obs, p_state, p_bad = found.posed_obs, found.posed_state, found.posed_bad
        p_idx, pj_idx = _allowed_unsafe(shield, p_obs, p_bad)
        parts.append(
            CounterexampleRows(
                obs=p_obs[p_idx],
                state=p_state[p_idx],
                joint_actions=joint[pj_idx].astype(np.uint8),
                unsafe=np.ones(p_idx.size, bool),
            )
        )
        searched += int(p_bad.any(axis=1).sum())
        violating += int(np.unique(p_idx).size)
        unsafe_rows += p_idx.size
    overblocked = 0
    if permissive:
        if k != 2:
            raise ShieldkitError("Overcooked counterexamples need exactly 2 chefs")
        o_idx, o_joint = overcooked_overblocked(
            bad.reshape(-1, NUM_ACTIONS, NUM_ACTIONS), allowed, permissive
        )
        parts.append(
            CounterexampleRows(
                obs=obs[o_idx],
                state=state[o_idx],
                joint_actions=o_joint.astype(np.uint8),
                unsafe=np.zeros(o_idx.size, bool),
            )
        )
        overblocked = int(o_idx.size)
    return SearchResult(
        rows=CounterexampleRows.concat(parts),
        states_searched=searched,
        violating_states=violating,
        unsafe_rows=int(unsafe_rows),
        deadlocked_states=0,
        progress_rows=0,
        seconds=time.perf_counter() - start,
        overblocked_rows=overblocked,
    )


def search(
    shield: Any,
    env: Any,
    buffer: ReplayBuffer,
    window: int,
    liveness: bool = True,
    permissive: int = 0,
    deadlocks: int = 0,
    pose_configurations: int = 0,
    poses: tuple[np.ndarray, np.ndarray] | None = None,
    cache: SearchCache | None = None,
) -> SearchResult:
    """The counterexample search of the trainer's environment ``env`` (see the module doc).

    Overcooked with ``pose_configurations`` > 0: also that many object configurations of the
    window with the chefs moved to every pose pair of ``poses`` (None: ``near_collision_poses``,
    found once per ``cache``). ``cache`` (Overcooked): reuse the pose pairs, and the searched
    states while the buffer is unchanged.
    """
    if env.env_id == "gridworld":
        return search_gridworld(shield, liveness, permissive, deadlocks)
    if env.env_id == "overcooked":
        if pose_configurations and poses is None:
            poses = near_collision_poses(env) if cache is None else cache.poses(env)
        return search_overcooked(
            shield, env.layout, buffer, window, permissive, pose_configurations, poses, cache
        )
    raise ShieldkitError(f"no counterexample search for environment {env.env_id!r}")
