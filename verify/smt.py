"""z3 verification of a gridworld shield's allowed sets (the only verifier module importing z3).

The gridworld's safety specification is encoded declaratively here, from the rules of
docs/design.md ("Gridworld-collision rules"), *not* by calling the simulator: only the layout's
data (walls, goals, size) is shared. Agent i at (r, c) taking action a aims at
(r + dr(a), c + dc(a)) with 0 stay, 1 up (-1, 0), 2 down (+1, 0), 3 left (0, -1),
4 right (0, +1); it stays where it is when that cell is off the grid or a wall, or when it
stands on its own goal (goal freezing). A joint action is unsafe when two agents' next cells
are equal (``same_cell``) or two agents exchange cells (``swap``).

The network is never encoded (ReLU networks of the paper's width time out in z3): the shield is
evaluated exactly on every state, and z3 decides the combinatorial part against the resulting
allowed sets, in one of two ways:

- ``per_state``: one solver with the specification asserted once over symbolic positions and
  actions; for every state, ``push``, fix the positions, restrict each a_i to H_i(s), ask
  "is some allowed joint action unsafe?", ``pop`` (its rate: ``verify.cost``).
- ``whole``: one query over the whole state space: positions are symbolic (distinct floor
  cells), the allowed sets are a z3 function ``Mask_i(r_0, c_0, ..., r_K-1, c_K-1)`` given
  by its table of 5-bit masks, and z3 is asked for any state and joint action that is
  allowed and unsafe. Each model found is a violating state; it is blocked and the query
  repeated until unsat, so the answer is the complete set of violating states. The same is
  done for constraint (2) (some agent's mask is 0).

Both must agree with the exhaustive check on every state (``compare_findings``); a
disagreement means the simulator or this specification is wrong.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import z3

from shieldkit.envs.gridworld import Layout
from shieldkit.shield_meta import Shield
from shieldkit.verify.evaluation import ShieldEvaluation, covers_all_states, evaluate_shield
from shieldkit.verify.exhaustive import ExhaustiveFindings, build_result, check_evaluation
from shieldkit.verify.results import (
    Agreement,
    Disagreement,
    EmptySet,
    Positions,
    VerificationResult,
    Violation,
    positions_key,
)

NUM_ACTIONS = 5
"""Actions per agent in the specification: stay, up, down, left, right."""
_DROW = (0, -1, 1, 0, 0)
_DCOL = (0, 0, 0, -1, 1)

QUERIES = ("per_state", "whole")
"""The two ways of asking z3 (see the module docstring)."""

WHOLE_SPACE_MAX_ENTRIES = 20_000
"""``auto`` uses the whole-space query up to this many table entries (states x agents), else
per-state queries: the table's ground facts make the whole-space query slow beyond it."""


Cell = tuple[z3.ArithRef, z3.ArithRef]

PairViolation = tuple[int, int, int, int, str]
"""An allowed unsafe pair: agents i < j, their actions a_i, a_j, and the kind."""


class GridworldSpec:
    """The gridworld-collision specification as z3 terms (integer rows and columns)."""

    def __init__(self, layout: Layout, agents: int, freeze_on_goal: bool = True) -> None:
        self.height = layout.height
        self.width = layout.width
        self.agents = agents
        self.goals = layout.goals[:agents]
        self.freeze_on_goal = freeze_on_goal
        self.floor = z3.Function("Floor", z3.IntSort(), z3.IntSort(), z3.BoolSort())
        self.floor_facts = [
            self.floor(r, c) == bool(not layout.walls[r, c])
            for r in range(self.height)
            for c in range(self.width)
        ]
        """The layout's cells: ``Floor(r, c)`` for every cell of the grid."""

    def _delta(self, action: z3.ArithRef, table: Sequence[int]) -> z3.ArithRef:
        out: z3.ArithRef = z3.IntVal(table[-1])
        for a in range(NUM_ACTIONS - 2, -1, -1):
            out = z3.If(action == a, z3.IntVal(table[a]), out)
        return out

    def free(self, r: z3.ArithRef, c: z3.ArithRef) -> z3.BoolRef:
        """(r, c) is on the grid and not a wall."""
        return z3.And(r >= 0, r < self.height, c >= 0, c < self.width, self.floor(r, c))

    def next_cell(self, agent: int, cell: Cell, action: z3.ArithRef) -> Cell:
        """Agent ``agent``'s next cell: the target unless off grid / wall / frozen on its goal."""
        r, c = cell
        tr, tc = r + self._delta(action, _DROW), c + self._delta(action, _DCOL)
        stays = z3.Not(self.free(tr, tc))
        if self.freeze_on_goal:
            gr, gc = self.goals[agent]
            stays = z3.Or(stays, z3.And(r == gr, c == gc))
        return z3.If(stays, r, tr), z3.If(stays, c, tc)

    def pair_terms(
        self, cells: Sequence[Cell], actions: Sequence[z3.ArithRef]
    ) -> list[tuple[int, int, z3.BoolRef, z3.BoolRef]]:
        """``(i, j, same_cell, swap)`` for every agent pair i < j."""
        nxt = [self.next_cell(i, cells[i], actions[i]) for i in range(self.agents)]
        out = []
        for i in range(self.agents):
            for j in range(i + 1, self.agents):
                same = z3.And(nxt[i][0] == nxt[j][0], nxt[i][1] == nxt[j][1])
                swap = z3.And(
                    nxt[i][0] == cells[j][0],
                    nxt[i][1] == cells[j][1],
                    nxt[j][0] == cells[i][0],
                    nxt[j][1] == cells[i][1],
                )
                out.append((i, j, same, swap))
        return out

    def unsafe(self, cells: Sequence[Cell], actions: Sequence[z3.ArithRef]) -> z3.BoolRef:
        """U(s, a): some pair lands on one cell or swaps."""
        return z3.Or(*[z3.Or(same, swap) for _, _, same, swap in self.pair_terms(cells, actions)])

    def valid_state(self, cells: Sequence[Cell]) -> z3.BoolRef:
        """Every agent on a floor cell, no two on the same cell."""
        terms = [self.free(r, c) for r, c in cells]
        for i in range(self.agents):
            for j in range(i + 1, self.agents):
                terms.append(z3.Or(cells[i][0] != cells[j][0], cells[i][1] != cells[j][1]))
        return z3.And(*terms)

    def variables(self) -> tuple[list[Cell], list[z3.ArithRef]]:
        """Fresh symbolic positions and actions (each action in 0..4)."""
        cells = [(z3.Int(f"r_{i}"), z3.Int(f"c_{i}")) for i in range(self.agents)]
        actions = [z3.Int(f"a_{i}") for i in range(self.agents)]
        return cells, actions


@dataclass(frozen=True)
class Z3Findings:
    """What z3 found, per state of the evaluation."""

    query: str
    """``per_state`` or ``whole``."""
    violating: np.ndarray
    """bool ``[N]``: z3 found an allowed unsafe joint action in state n."""
    empty: np.ndarray
    """bool ``[N, K]``: z3 found H_k(s_n) empty."""
    pairs: dict[int, list[PairViolation]]
    """State index -> every allowed unsafe (i, j, a_i, a_j, kind) z3 enumerated there."""
    seconds: float
    """Time of the z3 part."""


def _pair_kind(model: z3.ModelRef, same: z3.BoolRef, swap: z3.BoolRef) -> str:
    """The kind of an offending pair in ``model`` (same cell before swap)."""
    if z3.is_true(model.eval(same, model_completion=True)):
        return "same_cell"
    if z3.is_true(model.eval(swap, model_completion=True)):
        return "swap"
    raise AssertionError("z3 model of an unsafe pair has neither a same cell nor a swap")


def _enumerate_pairs(
    solver: z3.Solver,
    actions: Sequence[z3.ArithRef],
    pair: tuple[int, int, z3.BoolRef, z3.BoolRef],
    on_model: Callable[[z3.ModelRef], z3.BoolRef],
    what: str,
) -> list[tuple[z3.ModelRef, PairViolation]]:
    """Every model of ``solver`` + "pair (i, j) is unsafe", one per distinct (a_i, a_j) and
    whatever else ``on_model`` blocks (its clause is added besides the actions')."""
    i, j, same, swap = pair
    out = []
    solver.push()
    solver.add(z3.Or(same, swap))
    while (answer := solver.check()) == z3.sat:
        model = solver.model()
        a_i = model.eval(actions[i], model_completion=True).as_long()
        a_j = model.eval(actions[j], model_completion=True).as_long()
        out.append((model, (i, j, a_i, a_j, _pair_kind(model, same, swap))))
        solver.add(z3.Or(on_model(model), actions[i] != a_i, actions[j] != a_j))
    solver.pop()
    if answer == z3.unknown:
        raise RuntimeError(f"z3 gave up on {what}: {solver.reason_unknown()}")
    return out


def _in_set(action: z3.ArithRef, allowed: np.ndarray) -> z3.BoolRef:
    """a in H (H as a bool ``[A]`` mask); False for an empty H."""
    return z3.Or(*[action == int(a) for a in np.flatnonzero(allowed)])


def z3_per_state(ev: ShieldEvaluation, timeout_ms: int = 60_000) -> Z3Findings:
    """Per-state queries with one solver and push/pop (see module docstring)."""
    start = time.perf_counter()
    spec = GridworldSpec(ev.layout, ev.agents, ev.freeze_on_goal)
    cells, actions = spec.variables()
    pairs = spec.pair_terms(cells, actions)
    solver = z3.Solver()
    solver.set("timeout", timeout_ms)
    solver.add(*spec.floor_facts)
    solver.add(z3.Or(*[z3.Or(same, swap) for _, _, same, swap in pairs]))
    n, k = ev.states.shape[:2]
    violating = np.zeros(n, dtype=bool)
    empty = np.zeros((n, k), dtype=bool)
    found: dict[int, list[PairViolation]] = {}
    # The per-state assertions are built once and looked up: "a_i in H" for each of the 32
    # possible sets, and "r_i == row", "c_i == col" for every row and column.
    in_set = [
        [_in_set(actions[i], _mask_bits(m)) for m in range(1 << NUM_ACTIONS)] for i in range(k)
    ]
    at_row = [[cells[i][0] == r for r in range(spec.height)] for i in range(k)]
    at_col = [[cells[i][1] == c for c in range(spec.width)] for i in range(k)]
    codes = ev.allowed.astype(np.int64) @ (1 << np.arange(NUM_ACTIONS))  # [N, K] set codes
    # Constraint (2): one query per state "some a_i in every H_i"; only when it is unsat,
    # one query per agent to name the empty sets.
    nonempty = z3.Solver()
    for s in range(n):
        sets = [in_set[i][int(codes[s, i])] for i in range(k)]
        nonempty.push()
        nonempty.add(*sets)
        if nonempty.check() == z3.unsat:
            for i in range(k):
                nonempty.pop()
                nonempty.push()
                nonempty.add(sets[i])
                empty[s, i] = nonempty.check() == z3.unsat
        nonempty.pop()
        solver.push()
        for i in range(k):
            solver.add(at_row[i][int(ev.states[s, i, 0])], at_col[i][int(ev.states[s, i, 1])])
        solver.add(*sets)
        answer = solver.check()
        if answer == z3.unknown:
            raise RuntimeError(f"z3 gave up on state {s}: {solver.reason_unknown()}")
        if answer == z3.sat:
            # Then every allowed unsafe pair of this state, one pair of agents at a time (the
            # "some pair is unsafe" disjunction is implied by each pair's own term).
            violating[s] = True
            found[s] = [
                v
                for pair in pairs
                for _, v in _enumerate_pairs(
                    solver, actions, pair, lambda m: z3.BoolVal(False), f"state {s}"
                )
            ]
        solver.pop()
    return Z3Findings("per_state", violating, empty, found, time.perf_counter() - start)


def _mask_bits(code: int) -> np.ndarray:
    """The 5-bit set code -> bool ``[A]`` (bit a set when action a is allowed)."""
    return (code >> np.arange(NUM_ACTIONS)) & 1 == 1


def _mask_value(allowed: np.ndarray) -> int:
    """bool ``[A]`` -> the 5-bit mask with bit a set when a is allowed."""
    return int(sum(1 << int(a) for a in np.flatnonzero(allowed)))


def z3_whole_space(ev: ShieldEvaluation, timeout_ms: int = 120_000) -> Z3Findings:
    """One query over the whole state space, repeated with blocking clauses (module docstring).

    ``ev`` must cover every state of the layout (the positions are symbolic over all of them).
    """
    if not covers_all_states(ev):
        raise ValueError("the whole-space z3 query needs the shield evaluated on every state")
    start = time.perf_counter()
    spec = GridworldSpec(ev.layout, ev.agents, ev.freeze_on_goal)
    cells, actions = spec.variables()
    n, k = ev.states.shape[:2]
    flat = [x for cell in cells for x in cell]
    mask_sort = z3.BitVecSort(NUM_ACTIONS)
    masks = [z3.Function(f"Mask_{i}", *([z3.IntSort()] * (2 * k)), mask_sort) for i in range(k)]
    table = []
    for s in range(n):
        args = [int(x) for x in ev.states[s].reshape(-1)]
        for i in range(k):
            table.append(
                masks[i](*args) == z3.BitVecVal(_mask_value(ev.allowed[s, i]), NUM_ACTIONS)
            )
    index = {positions_key(p): s for s, p in enumerate(ev.states)}
    base = [*spec.floor_facts, *table, spec.valid_state(cells)]

    def allowed_bit(i: int) -> z3.BoolRef:
        mask = masks[i](*flat)
        return z3.Or(
            *[z3.And(actions[i] == a, z3.Extract(a, a, mask) == 1) for a in range(NUM_ACTIONS)]
        )

    def state_of(model: z3.ModelRef) -> int:
        pos = [(model.eval(r).as_long(), model.eval(c).as_long()) for r, c in cells]
        key = tuple(pos)
        if key not in index:
            raise AssertionError(f"z3 produced {key}, which is not an enumerated state")
        return index[key]

    def block(model: z3.ModelRef) -> z3.BoolRef:
        return z3.Or(*[x != model.eval(x) for x in flat])

    violating = np.zeros(n, dtype=bool)
    found: dict[int, list[PairViolation]] = {}
    solver = z3.Solver()
    solver.set("timeout", timeout_ms)
    solver.add(*base, *[allowed_bit(i) for i in range(k)])
    # Every (state, pair, a_i, a_j) that is allowed and unsafe: one enumeration per agent pair,
    # each model blocked on its state and the pair's two actions.
    for pair in spec.pair_terms(cells, actions):
        for model, v in _enumerate_pairs(solver, actions, pair, block, "the whole-space query"):
            s = state_of(model)
            violating[s] = True
            found.setdefault(s, []).append(v)
    found = {s: sorted(found[s]) for s in sorted(found)}

    empty = np.zeros((n, k), dtype=bool)
    for i in range(k):
        solver = z3.Solver()
        solver.set("timeout", timeout_ms)
        solver.add(*base, masks[i](*flat) == z3.BitVecVal(0, NUM_ACTIONS))
        while (answer := solver.check()) == z3.sat:
            model = solver.model()
            empty[state_of(model), i] = True
            solver.add(block(model))
        if answer == z3.unknown:
            raise RuntimeError(f"z3 gave up on the constraint (2) query: {solver.reason_unknown()}")
    return Z3Findings("whole", violating, empty, found, time.perf_counter() - start)


def choose_query(ev: ShieldEvaluation, query: str = "auto") -> str:
    """``whole`` for small state spaces (ISR K = 2), ``per_state`` beyond, unless given."""
    if query == "auto":
        small = ev.states.shape[0] * ev.agents <= WHOLE_SPACE_MAX_ENTRIES
        return "whole" if small and covers_all_states(ev) else "per_state"
    if query not in QUERIES:
        raise ValueError(f"unknown z3 query {query!r}: use auto, per_state or whole")
    return query


def run_z3(ev: ShieldEvaluation, query: str = "auto") -> Z3Findings:
    """z3 findings on an evaluated shield with the chosen query."""
    return z3_whole_space(ev) if choose_query(ev, query) == "whole" else z3_per_state(ev)


def _exhaustive_pairs(violations: Sequence[Violation]) -> dict[Positions, list[PairViolation]]:
    """The exhaustive check's violations in z3's per-state form."""
    out: dict[Positions, list[PairViolation]] = {}
    for v in violations:
        assert v.agents is not None and v.actions is not None
        out.setdefault(v.positions, []).append((*v.agents, *v.actions, v.kind))
    return {key: sorted(items) for key, items in out.items()}


def compare_findings(
    states: np.ndarray,
    exhaustive: ExhaustiveFindings,
    found: Z3Findings,
) -> Agreement:
    """Per-state comparison of the exhaustive check and z3: the violating states and every
    allowed unsafe pair in them (constraint (1)), then the empty sets (constraint (2))."""
    out: list[Disagreement] = []
    mine = _exhaustive_pairs(exhaustive.violations)
    for s in range(len(states)):
        key = positions_key(states[s])
        ex_pairs, z3_pairs = mine.get(key, []), sorted(found.pairs.get(s, []))
        if exhaustive.violating[s] != found.violating[s] or ex_pairs != z3_pairs:
            out.append(
                Disagreement(
                    key, "constraint1", bool(exhaustive.violating[s]), bool(found.violating[s])
                )
            )
    differ = np.any(exhaustive.empty != found.empty, axis=1)
    for e in np.flatnonzero(differ):
        out.append(
            Disagreement(
                positions_key(states[e]),
                "constraint2",
                bool(exhaustive.empty[e].any()),
                bool(found.empty[e].any()),
            )
        )
    return Agreement(states_compared=len(states), disagreements=tuple(out))


def z3_violations(ev: ShieldEvaluation, found: Z3Findings) -> tuple[Violation, ...]:
    """z3's allowed unsafe pairs as Violations (the joint action completed like the
    exhaustive check's: every other agent's first allowed action)."""
    out = []
    for s in sorted(found.pairs):
        first = ev.allowed[s].argmax(axis=-1)
        for i, j, a_i, a_j, kind in sorted(found.pairs[s]):
            joint = [int(a) for a in first]
            joint[i], joint[j] = a_i, a_j
            out.append(
                Violation(positions_key(ev.states[s]), tuple(joint), kind, (i, j), (a_i, a_j))
            )
    return tuple(out)


def verify_z3(
    shield: Shield,
    layout: Layout | None = None,
    *,
    evaluation: ShieldEvaluation | None = None,
    query: str = "auto",
) -> VerificationResult:
    """Check constraints (1) and (2) of ``shield`` with z3 on every state of its layout.

    ``query``: ``auto`` (whole-space for small layouts, else per-state), ``whole`` or
    ``per_state``. The violations and empty sets are z3's; liveness (3), conservativeness and
    the margin come from the evaluation (the backward search is the reference for (3)).
    ``result.extra["z3"]`` holds the per-state ``Z3Findings``.
    """
    start = time.perf_counter()
    ev = evaluation if evaluation is not None else evaluate_shield(shield, layout)
    findings = check_evaluation(ev)
    found = run_z3(ev, query)
    empty = tuple(
        EmptySet(positions_key(ev.states[s]), int(a)) for s, a in np.argwhere(found.empty)
    )
    return build_result(
        ev,
        findings,
        "z3",
        time.perf_counter() - start,
        violations=z3_violations(ev, found),
        empty=empty,
        extra={"z3": found, "z3_query": found.query, "z3_seconds": found.seconds},
    )


def verify_both(
    shield: Shield,
    layout: Layout | None = None,
    *,
    evaluation: ShieldEvaluation | None = None,
    query: str = "auto",
) -> VerificationResult:
    """Exhaustive check and z3 on the same evaluation, with their per-state agreement.

    The reported violations are the exhaustive check's; ``agreement`` lists every state where
    z3 answers differently: another violating verdict, another set of allowed unsafe pairs, or
    other empty sets (a disagreement also makes ``result.holds`` false).
    """
    start = time.perf_counter()
    ev = evaluation if evaluation is not None else evaluate_shield(shield, layout)
    findings = check_evaluation(ev)
    found = run_z3(ev, query)
    agreement = compare_findings(ev.states, findings, found)
    base = build_result(
        ev,
        findings,
        "both",
        time.perf_counter() - start,
        extra={"z3": found, "z3_query": found.query, "z3_seconds": found.seconds},
    )
    return dataclasses.replace(base, agreement=agreement)
