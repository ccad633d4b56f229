"""The compositional check of a local-view shield: (1) and (2) for every number of agents.

For a local shield g (``shieldkit.local_shield``) and a map M it decides

- (1'): for every pair of floor cells p < q (flat index) within Manhattan distance 1 or 2,
  every frozen flag of the two, every id order of the two (with ``lower_id``) and every
  assignment of the other cells their two windows cover, no unsafe (a_p, a_q) has
  a_p in g(view_p) and a_q in g(view_q);
- (2'): every view that can occur on M has a nonempty g(view);

and by the theorem in docs/design.md ("Local-view shields and the compositional
certificate") these imply (1) and (2) for every K and every state of K agents on M.

How, without enumerating the unions of two windows (1.8e9 of them on a warehouse map): the two
windows share only their overlap O (cells in both, and p and q themselves, with their frozen
flags and the id order between them). For each assignment o of O, the actions p can be allowed
for SOME completion of its private cells are S_p(o) = OR of g over those completions, and the
private cells of p and q are disjoint, so a violation exists iff some o has an unsafe pair in
S_p(o) x S_q(o). S_p depends only on p's wall pattern (its class) and the offset q - p, and a
pair's verdict only on (class of p, offset, class of q): the shield is evaluated ONCE per
distinct view of each class (every view of the map, batched), the S tables are numpy group-bys
(bincount per action bit), and each distinct (class, offset, class) triple is joined once.
The triples are independent and are checked in chunks (``check_chunk``; a runner maps them).

Every reported violation comes with ONE realizing global state (as many agents as its two
windows need, the fewest-agent completions, ids ordered to match the lower_id bits, goals
chosen so that exactly the frozen agents stand on their goals), re-checked with the env's own
``unsafe`` on that state: a violation that does not replay is an internal error, never
reported. Liveness (3) does not decompose; it is checked for small K by the exhaustive
verifier on the bound shield (``LocalShield.bind``) and left out of this result.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.envs.gridworld import (
    NUM_ACTIONS,
    UNSAFE_KINDS,
    Layout,
    next_positions,
    pair_unsafe_tables,
    unsafe,
    unsafe_cells,
)
from shieldkit.envs.local_view import (
    AGENT,
    EMPTY,
    OFFSETS,
    WALL,
    ViewSpec,
    all_views,
    decode,
    picture,
    views,
    wall_pattern,
)
from shieldkit.errors import ShieldkitError
from shieldkit.fileio import atomic_write_text
from shieldkit.local_shield import LocalShield

SCOPE = "any K on this map"
"""The certificate scope of a passed compositional check."""

CONDITIONS = (
    "(1') no pair of floor cells within distance 2, frozen flags, id order and assignment of "
    "the other cells of their two windows allows an unsafe pair of actions",
    "(2') every view that can occur on the map has a nonempty allowed set",
)
"""The theorem's conditions, as certificates record them."""

LIVENESS_NOTE = (
    "liveness (3) does not decompose over agent pairs and is not part of this check: verify "
    "the shield with --agents K (exhaustive, liveness included) for small K, or audit it "
    "statistically for fleets"
)

PICTURE_LEGEND = (
    "P, Q: the colliding pair (p, q when frozen); A: another agent (F when frozen); # wall; . floor"
)

DEFAULT_TRIPLES_PER_CHUNK = 256
"""Triples per chunk of the check (``--chunk-size`` of a local-view shield's verify)."""

POSITIVE = tuple(o for o in OFFSETS if o[0] > 0 or (o[0] == 0 and o[1] > 0))
"""The 6 offsets q - p of a pair with p before q in row-major order."""

_INDEX = {o: j for j, o in enumerate(OFFSETS)}
_BITS = np.arange(NUM_ACTIONS)


def overlap_offsets(d: tuple[int, int]) -> list[tuple[int, int]]:
    """The cells both windows cover, p-relative, in window order (p and q excluded)."""
    return [o for o in OFFSETS if o != d and 1 <= abs(o[0] - d[0]) + abs(o[1] - d[1]) <= 2]


@dataclass
class Plan:
    """Everything the chunks of one check share: the map's classes, their views and g."""

    layout: Layout
    """The map."""
    spec: ViewSpec
    """The shield's view."""
    freeze: bool
    """freeze_on_goal: whether agents can be frozen."""
    patterns: np.ndarray
    """bool ``[C, 12]``: the wall pattern of each class."""
    cell_class: np.ndarray
    """int ``[H*W]``: the class of each floor cell (-1 on walls)."""
    codes: list[np.ndarray]
    """Per class: every view code, int64 ``[V_c]``."""
    masks: list[np.ndarray]
    """Per class: g of each view as a 5-bit mask, uint8 ``[V_c]``."""
    pairs: np.ndarray
    """int ``[P, 3]``: p flat cell, q flat cell, offset index into ``POSITIVE``."""
    pair_triple: np.ndarray
    """int ``[P]``: the triple of each pair."""
    triples: np.ndarray
    """int ``[T, 3]``: class of p, offset index, class of q."""
    triple_pair: np.ndarray
    """int ``[T]``: a representative pair of each triple."""
    _s_cache: dict[tuple[int, int, int], np.ndarray] = field(default_factory=dict)
    _side_cache: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = field(
        default_factory=dict
    )

    @property
    def frozen_values(self) -> tuple[int, ...]:
        """Frozen flags p and q can have."""
        return (0, 1) if self.freeze else (0,)


def build_plan(shield: LocalShield, layout: Layout, freeze: bool | None = None) -> Plan:
    """Classes, views and g of the map, evaluated once per distinct view (all batched)."""
    spec = shield.spec
    fr = shield.freeze_on_goal if freeze is None else freeze
    floor = layout.floor_cells
    pats = wall_pattern(layout.walls, floor)
    uniq, cls = np.unique(pats, axis=0, return_inverse=True)
    cls = np.asarray(cls).reshape(-1)
    width = layout.width
    cell_class = np.full(layout.height * width, -1, dtype=np.int64)
    flat = floor[:, 0] * width + floor[:, 1]
    cell_class[flat] = cls
    codes = [all_views(p, spec, frozen=fr) for p in uniq]
    everything = np.concatenate(codes) if codes else np.zeros(0, dtype=np.int64)
    masks_all = shield.masks_for_views(everything)
    bounds = np.cumsum([0, *[len(c) for c in codes]])
    masks = [masks_all[bounds[i] : bounds[i + 1]] for i in range(len(codes))]
    pairs = []
    for di, (dr, dc) in enumerate(POSITIVE):
        r, c = floor[:, 0] + dr, floor[:, 1] + dc
        inside = (r >= 0) & (r < layout.height) & (c >= 0) & (c < width)
        ok = inside.copy()
        ok[inside] = ~layout.walls[r[inside], c[inside]]
        for p, q in zip(flat[ok], (r * width + c)[ok]):
            pairs.append((p, q, di))
    pair_arr = np.asarray(pairs, dtype=np.int64).reshape(-1, 3)
    keys = np.stack(
        [cell_class[pair_arr[:, 0]], pair_arr[:, 2], cell_class[pair_arr[:, 1]]], axis=1
    )
    triples, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    return Plan(
        layout=layout,
        spec=spec,
        freeze=fr,
        patterns=uniq,
        cell_class=cell_class,
        codes=codes,
        masks=masks,
        pairs=pair_arr,
        pair_triple=np.asarray(inverse).reshape(-1),
        triples=triples.reshape(-1, 3),
        triple_pair=np.asarray(first),
    )


def _side_cells(d: tuple[int, int], side: int) -> tuple[int, list[int]]:
    """Window indices of the partner and of the overlap cells, for p (side 0) or q (side 1)."""
    ovs = overlap_offsets(d)
    if side == 0:
        return _INDEX[d], [_INDEX[o] for o in ovs]
    return _INDEX[(-d[0], -d[1])], [_INDEX[(o[0] - d[0], o[1] - d[1])] for o in ovs]


def side_keys(
    spec: ViewSpec, codes: np.ndarray, d: tuple[int, int], side: int
) -> tuple[np.ndarray, np.ndarray]:
    """The overlap key of each view of one side of a pair: (keys int64 ``[V]``, whether the
    partner cell holds an agent bool ``[V]``). Key: own frozen, partner frozen, partner lower,
    then the overlap cells' values in p-relative window order, mixed radix (2, 2, 2, R...)."""
    own, values = decode(codes, spec)
    partner, cells = _side_cells(d, side)
    pv = values[:, partner]
    valid = pv >= AGENT
    bits = np.where(valid, pv - AGENT, 0)
    f_bit, l_bit = spec.bit("frozen"), spec.bit("lower_id")
    f_partner = (bits & f_bit) != 0 if f_bit else np.zeros(len(bits), dtype=bool)
    lower = (bits & l_bit) != 0 if l_bit else np.zeros(len(bits), dtype=bool)
    key = np.zeros(len(codes), dtype=np.int64)
    scale = 1
    for j in cells:
        key += values[:, j] * scale
        scale *= spec.radix
    key = own.astype(np.int64) + 2 * (f_partner + 2 * (lower + 2 * key))
    return key, valid


def plan_side_keys(plan: Plan, cls: int, di: int, side: int) -> tuple[np.ndarray, np.ndarray]:
    """``side_keys`` of one class's views for offset ``POSITIVE[di]``, computed once per plan
    (the S tables and the counterexamples of cegis both read them)."""
    cache_key = (cls, di, side)
    hit = plan._side_cache.get(cache_key)
    if hit is None:
        hit = plan._side_cache[cache_key] = side_keys(
            plan.spec, plan.codes[cls], POSITIVE[di], side
        )
    return hit


def key_space(spec: ViewSpec, d: tuple[int, int]) -> int:
    """The number of keys of ``side_keys`` for offset d."""
    return int(8 * spec.radix ** len(overlap_offsets(d)))


def s_table(plan: Plan, cls: int, di: int, side: int) -> np.ndarray:
    """S(o) of one side: for each overlap key, the OR of g over the side's views with that key
    (uint8 5-bit masks ``[keys]``; 0 where no view has the key)."""
    cache_key = (cls, di, side)
    hit = plan._s_cache.get(cache_key)
    if hit is not None:
        return hit
    d = POSITIVE[di]
    keys, valid = plan_side_keys(plan, cls, di, side)
    masks = plan.masks[cls][valid]
    keys = keys[valid]
    size = key_space(plan.spec, d)
    out = np.zeros(size, dtype=np.uint8)
    for a in range(NUM_ACTIONS):
        bit = ((masks >> a) & 1).astype(np.float64)
        out |= (np.bincount(keys, weights=bit, minlength=size) > 0).astype(np.uint8) << a
    plan._s_cache[cache_key] = out
    return out


def pair_kinds(layout: Layout, p: int, q: int, fp: int, fq: int) -> np.ndarray:
    """The unsafe kind of each (a_p, a_q) of agents at flat cells p, q with these frozen flags:
    int8 ``[A, A]`` (0 safe), by the env's own wall blocking and collision predicate."""
    w = layout.width
    pos = np.array([[p // w, p % w], [q // w, q % w]], dtype=np.int64)
    ap, aq = np.meshgrid(_BITS, _BITS, indexing="ij")
    joint = np.stack([ap.ravel(), aq.ravel()], axis=1)
    nxt, _ = next_positions(layout, np.broadcast_to(pos, (len(joint), 2, 2)), joint, False)
    cells = np.array([p, q], dtype=np.int64)
    nc = nxt[..., 0] * w + nxt[..., 1]
    # An agent frozen on its goal ignores its action (the env's freeze_on_goal rule).
    nc = np.where(np.array([fp, fq], dtype=bool)[None, :], cells[None, :], nc)
    res = unsafe_cells(np.broadcast_to(cells, nc.shape), nc)
    return res.kind.reshape(NUM_ACTIONS, NUM_ACTIONS)


def _joint_choices(spec: ViewSpec, freeze: bool, p_lt_q: int) -> np.ndarray:
    """The joint values (v from p, v from q) one overlap floor cell can take: int ``[n, 2]``."""
    f_bit, l_bit = spec.bit("frozen"), spec.bit("lower_id")
    frozen = (0, 1) if f_bit and freeze else (0,)
    if not l_bit:
        orders: tuple[tuple[int, int], ...] = ((0, 0),)
    elif p_lt_q:
        # c < p forces c < q when p < q: (lower than p, not lower than q) has no id order.
        orders = ((0, 0), (0, 1), (1, 1))
    else:
        orders = ((0, 0), (1, 0), (1, 1))
    out = [(EMPTY, EMPTY)]
    for f in frozen:
        for lp, lq in orders:
            out.append((AGENT + f * f_bit + lp * l_bit, AGENT + f * f_bit + lq * l_bit))
    return np.asarray(out, dtype=np.int64)


@dataclass(frozen=True)
class TripleHits:
    """The violations of one (class, offset, class) triple."""

    triple: int
    """Index into ``Plan.triples``."""
    fp: np.ndarray
    """int ``[M]``: p's frozen flag."""
    fq: np.ndarray
    """int ``[M]``: q's frozen flag."""
    p_lower: np.ndarray
    """int ``[M]``: 1 when p's id is lower than q's (always 0 without ``lower_id``)."""
    overlap: np.ndarray
    """int ``[M, m, 2]``: the overlap cells' values from p and from q."""
    a_p: np.ndarray
    """int ``[M]``: p's action."""
    a_q: np.ndarray
    """int ``[M]``: q's action."""
    kind: np.ndarray
    """int ``[M]``: ``UNSAFE_SAME_CELL`` or ``UNSAFE_SWAP``."""
    assignments: int
    """Overlap assignments joined."""


def check_triple(plan: Plan, t: int) -> TripleHits:
    """Join S_p and S_q of one triple over every overlap assignment."""
    cp, di, cq = (int(x) for x in plan.triples[t])
    d = POSITIVE[di]
    spec = plan.spec
    p, q = (int(x) for x in plan.pairs[plan.triple_pair[t], :2])
    sp_table = s_table(plan, cp, di, 0)
    sq_table = s_table(plan, cq, di, 1)
    ovs = overlap_offsets(d)
    pattern = plan.patterns[cp]
    floor_idx = [i for i, o in enumerate(ovs) if not pattern[_INDEX[o]]]
    m = len(ovs)
    f_spec = bool(spec.bit("frozen"))
    l_spec = bool(spec.bit("lower_id"))
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("fp", "fq", "pl", "ov", "ap", "aq", "kind")}
    count = 0
    for p_lt_q in (0, 1) if l_spec else (0,):
        choices = _joint_choices(spec, plan.freeze, p_lt_q)
        grids = np.meshgrid(*[np.arange(len(choices))] * len(floor_idx), indexing="ij")
        pick = np.stack([g.ravel() for g in grids], axis=1) if floor_idx else np.zeros((1, 0), int)
        ov = np.full((len(pick), m, 2), WALL, dtype=np.int64)
        for col, i in enumerate(floor_idx):
            ov[:, i] = choices[pick[:, col]]
        radix = spec.radix ** np.arange(m, dtype=np.int64)
        base_p = (ov[:, :, 0] * radix).sum(axis=1)
        base_q = (ov[:, :, 1] * radix).sum(axis=1)
        for fp, fq in itertools.product(plan.frozen_values, plan.frozen_values):
            kinds = pair_kinds(plan.layout, p, q, fp, fq)
            if not kinds.any():
                count += len(pick)
                continue
            vp, vq = (fp, fq) if f_spec else (0, 0)
            lower_p, lower_q = (1 - p_lt_q, p_lt_q) if l_spec else (0, 0)
            key_p = vp + 2 * (vq + 2 * (lower_p + 2 * base_p))
            key_q = vq + 2 * (vp + 2 * (lower_q + 2 * base_q))
            sp = sp_table[key_p]
            sq = sq_table[key_q]
            count += len(pick)
            bad = [int(((kinds[a] != 0) << _BITS).sum()) for a in range(NUM_ACTIONS)]
            # Keep only the assignments with some unsafe allowed pair, then list their pairs.
            any_hit = np.zeros(len(pick), dtype=bool)
            for a_p in range(NUM_ACTIONS):
                if bad[a_p]:
                    any_hit |= (((sp >> a_p) & 1) == 1) & ((sq & bad[a_p]) != 0)
            rows = np.flatnonzero(any_hit)
            if not rows.size:
                continue
            sp_h, sq_h = sp[rows], sq[rows]
            for a_p in range(NUM_ACTIONS):
                for a_q in np.flatnonzero(kinds[a_p] != 0):
                    hit = rows[np.flatnonzero(((sp_h >> a_p) & 1) & ((sq_h >> a_q) & 1))]
                    if not hit.size:
                        continue
                    out["fp"].append(np.full(hit.size, fp))
                    out["fq"].append(np.full(hit.size, fq))
                    out["pl"].append(np.full(hit.size, p_lt_q))
                    out["ov"].append(ov[hit])
                    out["ap"].append(np.full(hit.size, a_p))
                    out["aq"].append(np.full(hit.size, a_q))
                    out["kind"].append(np.full(hit.size, kinds[a_p, a_q]))

    def cat(name: str, shape: tuple[int, ...] = ()) -> np.ndarray:
        parts = out[name]
        return (
            np.concatenate(parts).astype(np.int64)
            if parts
            else np.zeros((0, *shape), dtype=np.int64)
        )

    return TripleHits(
        triple=t,
        fp=cat("fp"),
        fq=cat("fq"),
        p_lower=cat("pl"),
        overlap=cat("ov", (m, 2)),
        a_p=cat("ap"),
        a_q=cat("aq"),
        kind=cat("kind"),
        assignments=count,
    )


def check_chunk(plan: Plan, lo: int, hi: int) -> list[TripleHits]:
    """The triples ``lo`` to ``hi``: one chunk of the check (chunks are independent)."""
    return [check_triple(plan, t) for t in range(lo, hi)]


Runner = Callable[[Plan, Sequence[tuple[int, int]]], list[list[TripleHits]]]


def run_local(plan: Plan, ranges: Sequence[tuple[int, int]]) -> list[list[TripleHits]]:
    """Run every chunk here, in order."""
    return [check_chunk(plan, lo, hi) for lo, hi in ranges]


# -- realization -------------------------------------------------------------------------------
def _fewest_agents(plan: Plan, cls: int, di: int, side: int, key: int, action: int) -> int:
    """A view code of the class with this overlap key that allows ``action``, with the fewest
    agents (the realizing state is then as small as it can be)."""
    codes = plan.codes[cls]
    keys, valid = side_keys(plan.spec, codes, POSITIVE[di], side)
    ok = valid & (keys == key) & (((plan.masks[cls] >> action) & 1) == 1)
    idx = np.flatnonzero(ok)
    if not idx.size:
        raise AssertionError("S table lists an action that no completion allows")
    _, values = decode(codes[idx], plan.spec)
    agents = (values >= AGENT).sum(axis=1)
    return int(codes[idx[np.argmin(agents)]])


def _goals(layout: Layout, positions: np.ndarray, frozen: np.ndarray) -> list[tuple[int, int]]:
    """Goals with exactly the frozen agents on theirs: a frozen agent's own cell, for the
    others a distinct floor cell that is not their own (free cells first)."""
    taken = {tuple(p) for p in positions.tolist()}
    free = [tuple(c) for c in layout.floor_cells.tolist() if tuple(c) not in taken]
    spare = iter(free)
    goals: list[tuple[int, int]] = []
    for k, pos in enumerate(positions.tolist()):
        if frozen[k]:
            goals.append((int(pos[0]), int(pos[1])))
            continue
        cell = next(spare, None)
        if cell is None:  # too few free cells: another agent's cell is a goal too
            cell = tuple(positions[(k + 1) % len(positions)].tolist())
        goals.append((int(cell[0]), int(cell[1])))
    return goals


@dataclass(frozen=True)
class Realized:
    """A global state that realizes a local finding, re-checked with the env's ``unsafe``."""

    positions: np.ndarray
    """int ``[K, 2]``; agent index = id order."""
    frozen: np.ndarray
    """bool ``[K]``."""
    goals: list[tuple[int, int]]
    """Agent k's goal (frozen agents stand on theirs)."""
    layout: Layout
    """The map with these goals (what ``unsafe`` was run on)."""


def _agents_of(
    center: tuple[int, int], code: int, spec: ViewSpec, skip: set[int]
) -> list[tuple[tuple[int, int], int, int]]:
    """The agents a view shows: (cell, frozen, lower than the viewer), window order."""
    _, values = decode(np.array([code]), spec)
    f_bit, l_bit = spec.bit("frozen"), spec.bit("lower_id")
    out = []
    for j, (dr, dc) in enumerate(OFFSETS):
        v = int(values[0, j])
        if v >= AGENT and j not in skip:
            bits = v - AGENT
            out.append(
                (
                    (center[0] + dr, center[1] + dc),
                    int(bool(bits & f_bit)),
                    int(bool(bits & l_bit)),
                )
            )
    return out


def realize_state(
    layout: Layout,
    freeze: bool,
    agents: list[tuple[tuple[int, int], int, float]],
) -> Realized:
    """Order (cell, frozen, rank) agents by rank (ids), choose goals, build the layout."""
    order = sorted(range(len(agents)), key=lambda k: agents[k][2])
    pos = np.array([agents[k][0] for k in order], dtype=np.int64)
    fro = np.array([bool(agents[k][1]) for k in order], dtype=bool)
    goals = _goals(layout, pos, fro)
    lay = dataclasses.replace(layout, goals=tuple(goals))
    if freeze:
        on_goal = np.all(pos == np.asarray(goals), axis=1)
        if not np.array_equal(on_goal, fro):
            raise AssertionError("realizing goals do not freeze exactly the frozen agents")
    return Realized(pos, fro, goals, lay)


def region_picture(layout: Layout, realized: Realized, i: int, j: int) -> list[str]:
    """The map around agents i and j (2 cells of margin): P, Q the pair, A / F the others."""
    pos = realized.positions
    rows = [int(pos[i, 0]), int(pos[j, 0])]
    cols = [int(pos[i, 1]), int(pos[j, 1])]
    r0, r1 = max(min(rows) - 2, 0), min(max(rows) + 2, layout.height - 1)
    c0, c1 = max(min(cols) - 2, 0), min(max(cols) + 2, layout.width - 1)
    grid = [
        ["#" if layout.walls[r, c] else "." for c in range(c0, c1 + 1)] for r in range(r0, r1 + 1)
    ]
    for k, (r, c) in enumerate(pos.tolist()):
        if r0 <= r <= r1 and c0 <= c <= c1:
            ch = "P" if k == i else "Q" if k == j else "A"
            if realized.frozen[k]:
                ch = "F" if ch == "A" else ch.lower()
            grid[r - r0][c - c0] = ch
    return ["".join(row) for row in grid]


@dataclass(frozen=True)
class _Staged:
    """A violation's realizing state and its agents' views, before the shield re-check."""

    real: Realized
    """The realizing state."""
    views: np.ndarray
    """int64 ``[K]``: every agent's view in it (p's and q's are the violation's)."""
    i: int
    """The agent on p."""
    j: int
    """The agent on q."""
    entry: dict[str, Any]
    """The JSON entry without ``state``."""


def realize_violations(
    plan: Plan, shield: LocalShield, items: Sequence[tuple[int, TripleHits, int]]
) -> list[dict[str, Any]]:
    """The JSON entries of violations ``(pair, hits, n)``: one realizing state each,
    re-checked with the shield (evaluated once on all their views) and the env's ``unsafe``."""
    staged = [_stage_violation(plan, pair, hits, n) for pair, hits, n in items]
    if not staged:
        return []
    allowed = shield.allowed_for_views(np.concatenate([st.views for st in staged]))
    out, lo = [], 0
    for st in staged:
        hi = lo + len(st.views)
        out.append(_replay_violation(plan, st, allowed[lo:hi]))
        lo = hi
    return out


def _stage_violation(plan: Plan, pair: int, hits: TripleHits, n: int) -> _Staged:
    """The realizing state of violation ``n`` of ``hits`` at the cell pair ``pair``."""
    spec = plan.spec
    w = plan.layout.width
    p, q, di = (int(x) for x in plan.pairs[pair])
    cp, cq = int(plan.cell_class[p]), int(plan.cell_class[q])
    d = POSITIVE[di]
    fp, fq, pl = int(hits.fp[n]), int(hits.fq[n]), int(hits.p_lower[n])
    a_p, a_q = int(hits.a_p[n]), int(hits.a_q[n])
    ov = hits.overlap[n]
    f_spec, l_spec = bool(spec.bit("frozen")), bool(spec.bit("lower_id"))
    radix = spec.radix ** np.arange(len(ov), dtype=np.int64)
    vp, vq = (fp, fq) if f_spec else (0, 0)
    lower_p, lower_q = (1 - pl, pl) if l_spec else (0, 0)
    key_p = vp + 2 * (vq + 2 * (lower_p + 2 * int((ov[:, 0] * radix).sum())))
    key_q = vq + 2 * (vp + 2 * (lower_q + 2 * int((ov[:, 1] * radix).sum())))
    code_p = _fewest_agents(plan, cp, di, 0, key_p, a_p)
    code_q = _fewest_agents(plan, cq, di, 1, key_q, a_q)
    pc, qc = (p // w, p % w), (q // w, q % w)
    ovs = overlap_offsets(d)
    ov_cells = {(pc[0] + o[0], pc[1] + o[1]) for o in ovs}
    # Ranks give ids: below both = 0, between = 1, above both = 2; p and q sit in between.
    lo_rank, hi_rank = 0.5, 1.5
    agents: list[tuple[tuple[int, int], int, float]] = [
        (pc, fp, lo_rank if pl else hi_rank),
        (qc, fq, hi_rank if pl else lo_rank),
    ]
    skip_p = {_INDEX[d]}
    skip_q = {_INDEX[(-d[0], -d[1])]}
    from_q = {cell: lq for cell, _, lq in _agents_of(qc, code_q, spec, skip_q)}
    for cell, f, lp in _agents_of(pc, code_p, spec, skip_p):
        if cell in ov_cells:
            lq = from_q[cell]
            agents.append((cell, f, float((1 - lp) + (1 - lq))))
        else:
            agents.append((cell, f, 0.0 if lp else 2.0))
    for cell, f, lq in _agents_of(qc, code_q, spec, skip_q):
        if cell not in ov_cells:
            agents.append((cell, f, 0.0 if lq else 2.0))
    real = realize_state(plan.layout, plan.freeze, agents)
    cells = [tuple(c) for c in real.positions.tolist()]
    i, j = cells.index(pc), cells.index(qc)
    got = views(plan.layout.walls, real.positions[None], real.frozen[None], None, spec)[0]
    if got[i] != code_p or got[j] != code_q:
        raise AssertionError("the realizing state does not reproduce the pair's views")
    entry = {
        "cells": [list(pc), list(qc)],
        "actions": [a_p, a_q],
        "kind": UNSAFE_KINDS[int(hits.kind[n])],
        "frozen": [bool(fp), bool(fq)],
        "p_lower_id": bool(pl) if l_spec else None,
        "views": [picture(code_p, spec), picture(code_q, spec)],
    }
    return _Staged(real, got, i, j, entry)


def _replay_violation(plan: Plan, st: _Staged, allowed: np.ndarray) -> dict[str, Any]:
    """Re-check a staged violation with the shield's sets ``allowed`` [K, A] of its views and
    the env's ``unsafe``; its JSON entry."""
    real, i, j = st.real, st.i, st.j
    a_p, a_q = st.entry["actions"]
    if not (allowed[i, a_p] and allowed[j, a_q]):
        raise AssertionError("the realizing state's shield does not allow the pair's actions")
    joint = np.where(allowed.any(axis=1), allowed.argmax(axis=1), 0).astype(np.int64)
    joint[i], joint[j] = a_p, a_q
    res = unsafe(real.layout, real.positions[None], joint[None], plan.freeze)
    same, swap = pair_unsafe_tables(real.layout, real.positions[None], plan.freeze)
    if not (res.unsafe[0] and (same | swap)[0, i, j, a_p, a_q]):
        raise AssertionError("a compositional violation does not replay with unsafe()")
    return {
        **st.entry,
        "state": {
            "positions": real.positions.tolist(),
            "frozen": real.frozen.tolist(),
            "goals": [list(g) for g in real.goals],
            "agents": [i, j],
            "joint_action": joint.tolist(),
        },
        "picture": region_picture(plan.layout, real, i, j),
    }


def realize_empty(plan: Plan, shield: LocalShield, cls: int, code: int) -> dict[str, Any]:
    """A realizing state of a view with an empty allowed set, on a cell of its class."""
    spec = plan.spec
    w = plan.layout.width
    cell = int(np.flatnonzero(plan.cell_class == cls)[0])
    center = (cell // w, cell % w)
    own, _ = decode(np.array([code]), spec)
    agents: list[tuple[tuple[int, int], int, float]] = [(center, int(own[0]), 1.0)]
    for c, f, low in _agents_of(center, code, spec, set()):
        agents.append((c, f, 0.0 if low else 2.0))
    real = realize_state(plan.layout, plan.freeze, agents)
    me = [tuple(c) for c in real.positions.tolist()].index(center)
    got = views(plan.layout.walls, real.positions[None], real.frozen[None], None, spec)[0]
    if got[me] != code or shield.allowed_for_views(got[me : me + 1]).any():
        raise AssertionError("an empty view does not replay on its realizing state")
    return {
        "cell": list(center),
        "view": picture(code, spec),
        "state": {
            "positions": real.positions.tolist(),
            "frozen": real.frozen.tolist(),
            "goals": [list(g) for g in real.goals],
            "agent": me,
        },
    }


# -- the result --------------------------------------------------------------------------------
@dataclass(frozen=True)
class CompositionalResult:
    """The outcome of a compositional check of one local shield on one map."""

    layout: Layout
    """The map."""
    spec: ViewSpec
    """The view."""
    freeze_on_goal: bool
    """Whether agents on their goals are frozen."""
    floor_cells: int
    """Floor cells of the map."""
    classes: int
    """Distinct wall patterns of the windows."""
    views_evaluated: int
    """Views g was evaluated on (every view that can occur on the map)."""
    pairs: int
    """Cell pairs p < q within distance 2."""
    triples: int
    """Distinct (class, offset, class) triples joined."""
    assignments: int
    """Overlap assignments joined (summed over triples)."""
    seconds: float
    """Wall-clock time of the check."""
    patterns: np.ndarray
    """int ``[M, 7]``: every violation as (p flat cell, q flat cell, frozen p, frozen q,
    p's id lower, a_p, a_q), deduplicated over the other cells; with its ``kinds`` ``[M]``."""
    kinds: np.ndarray
    """int ``[M]``: ``UNSAFE_SAME_CELL`` or ``UNSAFE_SWAP`` of each pattern."""
    violations: tuple[dict[str, Any], ...]
    """The first listed violations, each with its realizing state (JSON entries)."""
    empty_total: int
    """Views with an empty allowed set."""
    empty: tuple[dict[str, Any], ...]
    """The first listed empty views, each with a realizing state."""
    chunks: int = 1
    """Chunks of triples the check ran in."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Timings of the phases."""

    @property
    def constraint1_holds(self) -> bool:
        """(1') holds."""
        return len(self.patterns) == 0

    @property
    def constraint2_holds(self) -> bool:
        """(2') holds."""
        return self.empty_total == 0

    @property
    def holds(self) -> bool:
        """(1') and (2') hold: the shield satisfies (1) and (2) for every K on this map."""
        return self.constraint1_holds and self.constraint2_holds

    @property
    def certified(self) -> bool:
        """Same as ``holds``: the certificate of this check is for (1) and (2) only."""
        return self.holds

    @property
    def violating_pairs(self) -> int:
        """Cell pairs with at least one violation."""
        return len({(int(a), int(b)) for a, b in self.patterns[:, :2]})

    def pattern_set(self) -> set[tuple[int, ...]]:
        """The violations as a set of (p, q, fp, fq, p_lower, a_p, a_q) tuples."""
        return {tuple(int(x) for x in row) for row in self.patterns}

    def to_json(self) -> dict[str, Any]:
        """The verification JSON of a compositional check."""
        kinds = {
            name: int((self.kinds == code).sum()) for code, name in enumerate(UNSAFE_KINDS) if code
        }
        return {
            "env": "gridworld",
            "layout": self.layout.name,
            "agents": "any",
            "method": "compositional",
            "scope": SCOPE,
            "view": self.spec.to_json(),
            "freeze_on_goal": self.freeze_on_goal,
            "floor_cells": self.floor_cells,
            "classes": self.classes,
            "views_evaluated": self.views_evaluated,
            "pairs_checked": self.pairs,
            "triples": self.triples,
            "assignments_joined": self.assignments,
            "seconds": self.seconds,
            "constraint1": {
                "holds": self.constraint1_holds,
                "count": len(self.patterns),
                "violating_pairs": self.violating_pairs,
                "kinds": kinds,
                "listed": len(self.violations),
                "violations": list(self.violations),
                "picture_legend": PICTURE_LEGEND,
            },
            "constraint2": {
                "holds": self.constraint2_holds,
                "count": self.empty_total,
                "listed": len(self.empty),
                "empty": list(self.empty),
            },
            "liveness": None,
            "liveness_note": LIVENESS_NOTE,
            "conditions": list(CONDITIONS),
        }

    def write_json(self, path: str | Path) -> Path:
        """Write ``to_json`` atomically."""
        return atomic_write_text(path, json.dumps(self.to_json(), indent=1) + "\n")


def verify_compositional(
    shield: LocalShield,
    layout: Layout,
    *,
    freeze_on_goal: bool | None = None,
    max_listed: int | None = 1000,
    chunk_size: int = DEFAULT_TRIPLES_PER_CHUNK,
    runner: Runner | None = None,
    backend: str = "local",
) -> CompositionalResult:
    """(1') and (2') of ``shield`` on ``layout`` (the conditions of the theorem in
    docs/design.md), with a realizing state for each of the first ``max_listed`` violations
    and empty views (None: all). ``chunk_size``: triples per chunk; ``runner`` maps the
    chunks (default: here, in order; any runner gives the same result, e.g.
    ``verify.distributed.compositional_ray_runner``); ``backend`` names it in ``extra``."""
    if chunk_size <= 0:
        raise ShieldkitError(f"chunk size must be a positive number of triples, got {chunk_size}")
    start = time.perf_counter()
    plan = build_plan(shield, layout, freeze_on_goal)
    t_plan = time.perf_counter() - start
    total = len(plan.triples)
    ranges = [(lo, min(lo + chunk_size, total)) for lo in range(0, total, chunk_size)]
    chunks = (runner or run_local)(plan, ranges)
    hits = [h for chunk in chunks for h in chunk]
    t_join = time.perf_counter() - start - t_plan
    limit = None if max_listed is None or max_listed < 0 else max_listed
    rows: list[np.ndarray] = []
    kinds: list[np.ndarray] = []
    todo: list[tuple[int, TripleHits, int]] = []
    by_triple = {h.triple: h for h in hits if len(h.a_p)}
    for pair in range(len(plan.pairs)):
        h = by_triple.get(int(plan.pair_triple[pair]))
        if h is None:
            continue
        key = np.stack([h.fp, h.fq, h.p_lower, h.a_p, h.a_q], axis=1)
        uniq, first = np.unique(key, axis=0, return_index=True)
        p, q = plan.pairs[pair, :2]
        rows.append(np.concatenate([np.tile([p, q], (len(uniq), 1)), uniq], axis=1))
        kinds.append(h.kind[first])
        for n in first:
            if limit is None or len(todo) < limit:
                todo.append((pair, h, int(n)))
    listed = realize_violations(plan, shield, todo)
    empty: list[dict[str, Any]] = []
    empty_total = 0
    for cls in range(len(plan.codes)):
        bad = np.flatnonzero(plan.masks[cls] == 0)
        empty_total += int(bad.size)
        for idx in bad:
            if limit is None or len(empty) < limit:
                empty.append(realize_empty(plan, shield, cls, int(plan.codes[cls][idx])))
    patterns = np.concatenate(rows) if rows else np.zeros((0, 7), dtype=np.int64)
    return CompositionalResult(
        layout=layout,
        spec=plan.spec,
        freeze_on_goal=plan.freeze,
        floor_cells=int((~layout.walls).sum()),
        classes=len(plan.codes),
        views_evaluated=int(sum(len(c) for c in plan.codes)),
        pairs=len(plan.pairs),
        triples=total,
        assignments=int(sum(h.assignments for h in hits)),
        seconds=time.perf_counter() - start,
        patterns=patterns.astype(np.int64),
        kinds=np.concatenate(kinds).astype(np.int64) if kinds else np.zeros(0, np.int64),
        violations=tuple(listed),
        empty_total=empty_total,
        empty=tuple(empty),
        chunks=len(ranges),
        extra={"plan_seconds": t_plan, "join_seconds": t_join, "backend": backend},
    )


def compositional_lines(result: CompositionalResult) -> list[str]:
    """What ``shieldkit verify LOCAL --layout L`` prints."""
    feats = ", ".join(result.spec.features) or "occupancy only"
    lines = [
        f"shield      local view ({feats}) on {result.layout.name}, method compositional, "
        f"scope: {SCOPE}",
        f"checked     {result.floor_cells:,} floor cells, {result.classes:,} window classes, "
        f"{result.views_evaluated:,} views evaluated, {result.pairs:,} cell pairs in "
        f"{result.triples:,} triples, {result.assignments:,} overlap assignments, "
        f"{result.seconds:.2f} s",
    ]
    if result.extra.get("backend", "local") != "local":
        lines[-1] += f" ({result.chunks:,} chunks, backend {result.extra['backend']})"
    if result.constraint1_holds:
        c1 = "holds for every K"
    else:
        c1 = (
            f"VIOLATED: {len(result.patterns):,} allowed unsafe action pairs at "
            f"{result.violating_pairs:,} cell pairs (each realized and re-checked)"
        )
    lines.append(f"(1') no allowed unsafe pair:       {c1}")
    for v in result.violations[:5]:
        lines.append(
            f"    cells {v['cells']} actions {v['actions']} -> {v['kind']}, "
            f"{len(v['state']['positions'])} agents: {' / '.join(v['picture'])}"
        )
    c2 = "holds" if result.constraint2_holds else f"VIOLATED: {result.empty_total:,} empty views"
    lines.append(f"(2') every view's allowed set nonempty: {c2}")
    for e in result.empty[:5]:
        lines.append(f"    cell {e['cell']}: {' / '.join(e['view'])}")
    lines.append(f"(3)  liveness: not checked ({LIVENESS_NOTE})")
    verdict = (
        "CERTIFIED (1) and (2) for any number of agents on this map"
        if result.holds
        else "NOT CERTIFIED"
    )
    lines.append(f"verdict     {verdict}")
    return lines


# -- the command -------------------------------------------------------------------------------
def layout_for(shield: LocalShield, ref: str | None) -> Layout:
    """The map of ``--layout`` (a gridworld layout or a fleet map, by name or file), else the
    one the shield records."""
    from shieldkit.envs.gridworld import load_layout

    if ref is None:
        if shield.layout is None:
            raise ShieldkitError(
                "this local-view shield records no map: give one with --layout (a layout name "
                "or file)"
            )
        return shield.layout
    if str(ref).endswith(".map"):
        try:
            return map_layout(ref)
        except ValueError as exc:
            raise ShieldkitError(str(exc)) from None
    try:
        return load_layout(ref)
    except ValueError as exc:
        try:
            return map_layout(ref)
        except ValueError:
            raise ShieldkitError(
                f"{exc}; nor is it a fleet map (a shipped map, warehouse-L-R-N-h-a, "
                "random-H-W-D[-sSEED] or a MovingAI .map file)"
            ) from None


def map_layout(ref: str) -> Layout:
    """A fleet map (``envs.maps.load_map``) as a layout for the check: its walls, and one goal
    digit on the first free cell, since a layout needs one and the check reads no goals."""
    from shieldkit.envs.maps import load_map

    grid = load_map(ref)
    free = np.argwhere(~grid.walls)
    if not len(free):
        raise ValueError(f"map {ref!r} has no free cell")
    rows = [["#" if wall else "." for wall in row] for row in grid.walls.tolist()]
    rows[int(free[0, 0])][int(free[0, 1])] = "0"
    return Layout.parse("\n".join("".join(r) for r in rows), grid.name)


def recorded_layout(cert: dict[str, Any]) -> Layout:
    text = cert.get("layout_text")
    if not isinstance(text, str):
        raise ShieldkitError("certificate lacks the map's layout_text")
    try:
        return Layout.parse(text, str(cert.get("layout") or "<certificate>"))
    except ValueError as exc:
        raise ShieldkitError(f"certificate layout: {exc}") from None


def bind_for_certificate(shield: LocalShield, cert: dict[str, Any]) -> Any:
    """A local shield bound to the K and the map of a "K agents on this map" certificate."""
    agents = cert.get("agents")
    if not isinstance(agents, int) or isinstance(agents, bool):
        raise ShieldkitError("certificate of a local-view shield lacks its number of agents")
    return shield.bind(recorded_layout(cert), agents)
