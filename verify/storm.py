"""``--method storm``: (1), (2) and (3) decided a second time, by the Storm model checker.

The built-in engine (``verify.streaming`` and ``verify.liveness``) decides the properties on
per-agent pair tables and an implicit backward search. This engine shares none of that code:
it builds, from the allowed sets alone and the simulator's own step rules
(``envs.gridworld.next_positions`` and the ground-truth collision test ``unsafe_cells``),
the shielded transition system of the gridworld as an explicit Storm MDP, and asks Storm:

- states: every state of the layout, plus one sink reached by every unsafe joint action
  (labelled ``unsafe``); the goal configuration is labelled ``goal``, a state where agent i's
  set is empty ``empty_i``;
- choices of state s: one per distinct successor of the joint actions in
  H_1(s) x ... x H_K(s) (transitions are deterministic, so joint actions with the same
  successor are the same choice); a state without any allowed joint action, and the sink,
  get a self-loop, which reaches nothing new;
- (1): ``Pmax>0 [X "unsafe"]``, the states with an allowed unsafe joint action;
- (2): ``"empty_0" | ... | "empty_K-1"`` per agent, each set as Storm labels it;
- (3): ``Pmax>0 [F "goal"]`` on this MDP (live under the shield) and on the MDP of every
  joint action (live on the map); the shield deadlocks the states live on the map but not
  under it, docs/design.md's definition that ``verify.liveness`` checks. ``Rmin=? [F "goal"]``
  with reward 1 per step gives each live state's fewest steps to the goal, compared with the
  built-in search's distances.

The graph queries are Storm's qualitative (graph-based, exact) algorithms; the distances are
Storm's value iteration, integers here, rounded. ``verify_storm`` runs both engines on one
evaluation of the shield and compares them per state (``compare_storm``): a certificate needs
both to hold and to agree. stormpy is an optional dependency (``pip install shieldkit[storm]``),
imported only inside this module's functions.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from shieldkit.envs.gridworld import NUM_ACTIONS, Layout, next_positions, unsafe_cells
from shieldkit.errors import ShieldkitError
from shieldkit.verify.evaluation import ShieldEvaluation
from shieldkit.verify.results import Agreement, Disagreement, VerificationResult, positions_key

if TYPE_CHECKING:
    from shieldkit.verify.exhaustive import ExhaustiveFindings

ENGINE = "storm"
"""The engine's name in ``Agreement`` and ``Disagreement``."""

BUILD_CHUNK = 4096
"""States whose A^K joint actions are stepped at a time while the models are built."""

MAX_JOINT_ACTIONS = 50_000_000
"""Most state x joint action pairs the explicit models are built from (ISR K = 3: 9.3
million; K = 4: 1.06 billion, refused: the built-in streaming check covers it)."""


@dataclass(frozen=True)
class StormModel:
    """The transition structure of one Storm MDP over the N states and the sink (index N)."""

    choice_targets: np.ndarray
    """int64 ``[C]``: the successor of each choice, grouped by state in index order."""
    group_starts: np.ndarray
    """int64 ``[N + 1]``: the first choice of each state (the sink's is last)."""
    unsafe_joint_actions: int
    """Joint actions of the model that are unsafe (allowed ones, for the shielded model)."""


@dataclass(frozen=True)
class StormFindings:
    """What Storm says about every state of an evaluated shield."""

    violating: np.ndarray
    """bool ``[N]``: some allowed joint action is unsafe (``Pmax>0 [X "unsafe"]``)."""
    empty: np.ndarray
    """bool ``[N, K]``: the ``empty_i`` label of state n."""
    live: np.ndarray
    """bool ``[N]``: ``Pmax>0 [F "goal"]`` under the shield's sets."""
    map_live: np.ndarray
    """bool ``[N]``: ``Pmax>0 [F "goal"]`` over every joint action."""
    distance: np.ndarray
    """int ``[N]``: ``Rmin=? [F "goal"]`` under the shield, steps (-1 where not live)."""
    unsafe_joint_actions: int
    """Allowed unsafe joint actions over all states (per joint action, also for K >= 3)."""
    model_states: int
    """States of the shielded MDP (N + the sink)."""
    model_choices: int
    """Choices of the shielded MDP."""
    map_choices: int
    """Choices of the MDP of every joint action."""
    build_seconds: float
    """Time to step every joint action and build both models."""
    check_seconds: float
    """Time of Storm's queries."""

    @property
    def deadlocked(self) -> np.ndarray:
        """bool ``[N]``: live on the map but not under the shield."""
        return self.map_live & ~self.live


def import_stormpy() -> Any:
    """The stormpy module, or a ShieldkitError naming the extra that installs it."""
    try:
        import stormpy
    except ImportError:
        raise ShieldkitError(
            "--method storm needs stormpy (pip install 'shieldkit[storm]')"
        ) from None
    return stormpy


def joint_actions(agents: int) -> np.ndarray:
    """Every joint action, int ``[A^K, K]``, agent 0's action the most significant."""
    return np.array(list(itertools.product(range(NUM_ACTIONS), repeat=agents)), dtype=np.int64)


class _Index:
    """Flat cells -> state index, by a dense table over floor-cell tuples (this module's own)."""

    def __init__(self, layout: Layout, states: np.ndarray) -> None:
        floor = layout.floor_cells
        self.width = layout.width
        self.floor_of = np.full(layout.height * layout.width, -1, dtype=np.int64)
        self.floor_of[floor[:, 0] * layout.width + floor[:, 1]] = np.arange(len(floor))
        k = states.shape[1]
        self.weights = len(floor) ** np.arange(k, dtype=np.int64)
        self.table = np.full(len(floor) ** k, -1, dtype=np.int64)
        self.table[self.lookup_key(self.cells(states))] = np.arange(len(states))

    def cells(self, positions: np.ndarray) -> np.ndarray:
        """Flat cells ``row * W + col`` of positions int ``[..., K, 2] -> [..., K]``."""
        out: np.ndarray = positions[..., 0] * self.width + positions[..., 1]
        return out

    def lookup_key(self, cells: np.ndarray) -> np.ndarray:
        """Dense keys of flat cells int ``[..., K] -> [...]``."""
        out: np.ndarray = (self.floor_of[cells] * self.weights).sum(axis=-1)
        return out

    def lookup(self, cells: np.ndarray) -> np.ndarray:
        """State indices of flat cells ``[..., K]`` (-1: no state, e.g. two agents on one
        cell)."""
        out: np.ndarray = self.table[self.lookup_key(cells)]
        return out


def build_models(ev: ShieldEvaluation) -> tuple[StormModel, StormModel]:
    """The shielded model (allowed joint actions) and the map's (every joint action) of an
    evaluation that covers every state: each joint action of each state stepped by the
    simulator's rules, its successor's index found, unsafe ones sent to the sink (N).

    An agent's next cell depends on its own action only (``next_positions``), so each state's
    K x A next cells are computed once and the A^K joint successors gathered from them; the
    ground-truth collision test (``unsafe_cells``) decides each joint action."""
    states = np.asarray(ev.states, dtype=np.int64)
    n, k = states.shape[:2]
    index = _Index(ev.layout, states)
    joints = joint_actions(k)  # [J, K]
    agent = np.arange(k)
    shielded: list[np.ndarray] = []
    every: list[np.ndarray] = []
    unsafe_allowed = unsafe_all = 0
    for lo in range(0, n, BUILD_CHUNK):
        pos = states[lo : lo + BUILD_CHUNK]  # [m, K, 2]
        m = len(pos)
        rep = np.broadcast_to(pos[:, None], (m, NUM_ACTIONS, k, 2))
        own = np.broadcast_to(np.arange(NUM_ACTIONS)[None, :, None], (m, NUM_ACTIONS, k))
        succ = index.cells(next_positions(ev.layout, rep, own, ev.freeze_on_goal)[0])
        nxt = succ[:, joints, agent]  # [m, J, K]: agent i's next cell under joint j
        here = np.broadcast_to(index.cells(pos)[:, None], nxt.shape)
        bad = unsafe_cells(here, nxt).unsafe  # [m, J]
        target = np.where(bad, n, index.lookup(nxt))
        if (target < 0).any():
            raise AssertionError("a safe joint action left the enumerated states")
        allowed = ev.allowed[lo : lo + m][:, agent, joints].all(axis=-1)  # [m, J]
        source = np.arange(lo, lo + m)[:, None]
        # One code per (state, successor): sorted and made unique, they are the choices,
        # grouped by state.
        code = source * (n + 1) + target
        shielded.append(np.unique(code[allowed]))
        every.append(np.unique(code))
        unsafe_allowed += int((bad & allowed).sum())
        unsafe_all += int(bad.sum())
    return _model(np.concatenate(shielded), n, unsafe_allowed), _model(
        np.concatenate(every), n, unsafe_all
    )


def _model(codes: np.ndarray, n: int, unsafe_count: int) -> StormModel:
    """A model's choices from sorted unique codes ``source * (N + 1) + target``; states
    without a choice and the sink get a self-loop."""
    source, target = np.divmod(codes, n + 1)
    has = np.zeros(n + 1, dtype=bool)
    has[source] = True
    loops = np.flatnonzero(~has)
    source = np.concatenate([source, loops])
    target = np.concatenate([target, loops])
    order = np.argsort(source, kind="stable")
    source, target = source[order], target[order]
    starts = np.searchsorted(source, np.arange(n + 1))
    return StormModel(target, starts.astype(np.int64), unsafe_count)


def _labels(stormpy: Any, ev: ShieldEvaluation, n: int) -> Any:
    """Labels ``init`` (every state), ``goal``, ``unsafe`` (the sink), ``empty_i``."""
    bit_vector = stormpy.datastructures.BitVector
    labeling = stormpy.models.StateLabeling(n + 1)
    k = ev.agents
    goal = np.asarray(ev.layout.goals[:k], dtype=np.int64)
    at_goal = np.flatnonzero((ev.states == goal[None]).all(axis=(1, 2)))
    sets = {
        "init": range(n),
        "goal": at_goal.tolist(),
        "unsafe": [n],
        **{f"empty_{i}": np.flatnonzero(~ev.allowed[:, i].any(axis=-1)).tolist() for i in range(k)},
    }
    for name, members in sets.items():
        labeling.add_label(name)
        labeling.set_states(name, bit_vector(n + 1, list(members)))
    return labeling


def _mdp(stormpy: Any, model: StormModel, labeling: Any, steps: bool) -> Any:
    """The Storm MDP of ``model`` (every transition probability 1), with reward model
    ``steps`` (1 per state) when asked for."""
    choices = len(model.choice_targets)
    states = len(model.group_starts)
    builder = stormpy.datastructures.SparseMatrixBuilder[float](
        rows=choices,
        columns=states,
        entries=choices,
        force_dimensions=True,
        has_custom_row_grouping=True,
        row_groups=states,
    )
    builder.add_next_values(
        list(range(choices)),
        model.choice_targets.tolist(),
        [1.0] * choices,
        model.group_starts.tolist(),
    )
    rewards = {}
    if steps:
        rewards["steps"] = stormpy.models.SparseRewardModel[float](
            optional_state_reward_vector=[1.0] * states
        )
    components = stormpy.models.SparseModelComponents[float](
        transition_matrix=builder.build(), state_labeling=labeling, reward_models=rewards
    )
    return stormpy.models.SparseMdp[float](components)


def _holds(stormpy: Any, mdp: Any, formula: str, n: int) -> np.ndarray:
    """bool ``[N]``: the states (not the sink) where a qualitative formula holds."""
    prop = stormpy.parse_properties(formula)[0]
    result = stormpy.model_checking(mdp, prop, only_initial_states=False)
    out = np.zeros(n + 1, dtype=bool)
    out[list(result.get_truth_values_vector())] = True
    return out[:n]


def check_with_storm(ev: ShieldEvaluation) -> StormFindings:
    """(1), (2) and (3) of an evaluation that covers every state, by Storm (module doc)."""
    stormpy = import_stormpy()
    start = time.perf_counter()
    n, k = ev.states.shape[:2]
    if n * NUM_ACTIONS**k > MAX_JOINT_ACTIONS:
        raise ShieldkitError(
            f"--method storm builds an explicit model of {n:,} states x {NUM_ACTIONS**k:,} "
            f"joint actions, more than {MAX_JOINT_ACTIONS:,}; use --method exhaustive"
        )
    shielded, everything = build_models(ev)
    labeling = _labels(stormpy, ev, n)
    mdp = _mdp(stormpy, shielded, labeling, steps=True)
    map_mdp = _mdp(stormpy, everything, labeling, steps=False)
    built = time.perf_counter()
    violating = _holds(stormpy, mdp, 'Pmax>0 [X "unsafe"]', n)
    empty = np.stack([_holds(stormpy, mdp, f'"empty_{i}"', n) for i in range(k)], axis=1)
    live = _holds(stormpy, mdp, 'Pmax>0 [F "goal"]', n)
    map_live = _holds(stormpy, map_mdp, 'Pmax>0 [F "goal"]', n)
    prop = stormpy.parse_properties('Rmin=? [F "goal"]')[0]
    values = np.asarray(
        stormpy.model_checking(mdp, prop, only_initial_states=False).get_value_vector()
    )[:n]
    distance = np.where(np.isfinite(values), np.rint(np.where(np.isfinite(values), values, 0)), -1)
    return StormFindings(
        violating=violating,
        empty=empty,
        live=live,
        map_live=map_live,
        distance=distance.astype(np.int64),
        unsafe_joint_actions=shielded.unsafe_joint_actions,
        model_states=n + 1,
        model_choices=len(shielded.choice_targets),
        map_choices=len(everything.choice_targets),
        build_seconds=built - start,
        check_seconds=time.perf_counter() - built,
    )


def compare_storm(
    states: np.ndarray, findings: ExhaustiveFindings, storm: StormFindings
) -> Agreement:
    """Every state where the built-in engine (``findings``: ``check_evaluation``'s, liveness
    included; its arrays ``[N]``, ``empty`` ``[N, K]``) and Storm differ: on (1) (``constraint1``), (2) (``constraint2``), liveness under the shield
    (``liveness``: live or not), on the map (``map_liveness``) or the distance to the goal of a
    state both find live (``distance``). Each entry's two values say whether each engine
    found the property violated there (for ``constraint2``: some set empty, the entry listed
    also when only which agents' sets are empty differs; for ``distance``: both False)."""
    if findings.liveness is None:
        raise ValueError("compare_storm needs the built-in engine's liveness findings")
    violating, empty = findings.violating, findings.empty
    live, map_live = findings.liveness.live, findings.liveness.map_live
    distance = findings.liveness.distance
    checks: tuple[tuple[str, np.ndarray, np.ndarray, np.ndarray], ...] = (
        ("constraint1", violating, storm.violating, violating != storm.violating),
        (
            "constraint2",
            np.asarray(empty.any(axis=1)),
            np.asarray(storm.empty.any(axis=1)),
            np.asarray((empty != storm.empty).any(axis=1)),
        ),
        ("liveness", ~live, ~storm.live, live != storm.live),
        ("map_liveness", ~map_live, ~storm.map_live, map_live != storm.map_live),
        ("distance", ~live, ~storm.live, live & storm.live & (distance != storm.distance)),
    )
    out = [
        Disagreement(positions_key(states[s]), check, bool(mine[s]), bool(theirs[s]), ENGINE)
        for check, mine, theirs, differ in checks
        for s in np.flatnonzero(differ)
    ]
    return Agreement(
        states_compared=len(states),
        disagreements=tuple(out),
        engine=ENGINE,
        counts=storm_counts(storm),
    )


def storm_counts(storm: StormFindings) -> dict[str, int]:
    """Storm's counts per property, as the agreement's JSON ``counts`` gives them."""
    return {
        "violating_states": int(storm.violating.sum()),
        "unsafe_joint_actions": storm.unsafe_joint_actions,
        "empty_sets": int(storm.empty.sum()),
        "deadlocked": int(storm.deadlocked.sum()),
        "map_deadlocked": int((~storm.map_live).sum()),
        "live_states": int(storm.live.sum()),
    }


def verify_storm(shield: Any, evaluation: ShieldEvaluation) -> VerificationResult:
    """The built-in engine and Storm on one evaluation of every state, with their per-state
    agreement (``result.agreement``; a disagreement makes ``result.holds`` false). The
    reported findings are the built-in engine's; Storm's counts are in ``extra["storm"]``."""
    from shieldkit.verify.exhaustive import build_result, check_evaluation

    start = time.perf_counter()
    findings = check_evaluation(evaluation)
    if findings.liveness is None:
        raise ShieldkitError("--method storm needs every state of the layout evaluated")
    builtin = time.perf_counter() - start
    storm = check_with_storm(evaluation)
    agreement = compare_storm(evaluation.states, findings, storm)
    base = build_result(
        evaluation,
        findings,
        "storm",
        time.perf_counter() - start + evaluation.seconds,
        extra={"storm": storm, "builtin_seconds": builtin},
    )
    return dataclasses.replace(base, agreement=agreement)


def storm_lines(result: VerificationResult) -> list[str]:
    """Summary lines of Storm's counts next to the built-in engine's (``--method storm``)."""
    storm = result.extra.get("storm")
    if not isinstance(storm, StormFindings):
        return []
    return [
        f"storm       {storm.model_states:,} MDP states, {storm.model_choices:,} choices "
        f"(every joint action: {storm.map_choices:,}); built in {storm.build_seconds:.2f} s, "
        f"checked in {storm.check_seconds:.2f} s",
        f"            (1) {int(storm.violating.sum()):,} violating states "
        f"({storm.unsafe_joint_actions:,} allowed unsafe joint actions), "
        f"(2) {int(storm.empty.sum()):,} empty sets, (3) {int(storm.deadlocked.sum()):,} "
        f"deadlocked, {int(storm.live.sum()):,} live, {int((~storm.map_live).sum()):,} "
        "deadlocked by the map",
    ]
