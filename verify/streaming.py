"""Streaming exhaustive verification: every state, in chunks, in bounded memory.

The states of a gridworld are addressed by index (``verify.statespace.StateSpace``), so the
check walks the index range in chunks of ``chunk_size`` states: compute the chunk's states,
evaluate the shield on them, classify (constraints (1) and (2), conservativeness, margin,
per-cell counts for the heat maps), reduce to a ``ChunkResult`` and drop the chunk. Peak
memory is bounded by the chunk size, not by the number of states. What is kept across chunks
is exact totals, the first ``max_listed`` violations / empty sets, and the allowed sets as one
5-bit mask per agent and state (uint8 ``[N, K]``: 110 MB for 27.6 million states with K = 4),
from which liveness (property (3)) is decided by a backward search over the implicit graph
(``verify.liveness.implicit_goal_distances``) whose tables are reported in the result.

The classification uses per-pair bit masks of unsafe action pairs (``PairTables``), equal to
the simulator's ``pair_unsafe_tables`` on every state, and counts the safe joint actions inside
H_1 x ... x H_K agent by agent (``safe_box_counts``); the listed violations are those of
``verify.evaluation.violation_arrays`` (re-checked with the simulator's ``unsafe``), in order
of state, agent pair and actions. ``classify_chunk`` is the one classifier:
``verify.exhaustive.check_evaluation`` runs it on an evaluation held in memory.

Chunks are independent: ``--backend ray`` runs them as Ray tasks (``verify.distributed``) and
the reduction, in chunk order, is the same, so the result is identical. With a work directory
every finished chunk is written atomically (``shieldkit.fileio``), and a killed check resumes
from the chunks it finished. ``--all-violations FILE`` streams every violation to JSON lines.

A chunk read back (from the work directory, or from a Ray worker) is never trusted: its file
records what it was computed for (``ChunkPlan.binding``: the shield's SHA-256, the layout
text, env config, K, threshold, chunk size, listing options and its own range [lo, hi)) and
a SHA-256 over its content, and ``ChunkResult.from_bytes`` checks both, then every array's
dtype and shape against the plan and the counts against the allowed masks (the empty sets and
their listing, the listed violations' actions, the per-agent totals), and a resumed chunk's
masks are compared with the shield's own on a random sample of its states
(``spot_check``). A chunk that fails any of this, or cannot be read at all, is recomputed;
one line on stderr says so and ``result.extra["rejected_chunks"]`` counts them.

Before anything is enumerated, ``verify.cost.check_feasible`` estimates the states, time and
memory and refuses (one line, exit 2) a check above ``--max-states`` or the available memory.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import shutil
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.contract import DEFAULT_CHUNK_SIZE, DEFAULT_MAX_STATES
from shieldkit.envs.gridworld import NUM_ACTIONS, Layout, encode_obs, obs_dim
from shieldkit.errors import ShieldkitError
from shieldkit.fileio import atomic_write_bytes, atomic_write_chunks, atomic_write_text
from shieldkit.shield_meta import Shield
from shieldkit.untrusted import read_json
from shieldkit.verify.cost import available_memory, check_feasible
from shieldkit.verify.evaluation import (
    ShieldEvaluation,
    check_shield_fits,
    shield_layout,
    violation_arrays,
)
from shieldkit.verify.liveness import DenseKeys, implicit_goal_distances, map_live_keys
from shieldkit.verify.numerics import (
    ChunkNumerics,
    chunk_numerics,
    reduce_numerics,
    safety_error_bound,
)
from shieldkit.verify.permissive import BOUND_MAX_AGENTS, largest_box_sizes
from shieldkit.verify.results import (
    EmptySet,
    Liveness,
    VerificationResult,
    Violation,
    positions_key,
)
from shieldkit.verify.statespace import (
    ACTION_BITS,
    ALL_ACTIONS,
    POPCOUNT,
    PairTables,
    StateSpace,
    bits_to_codes,
    popcount_words,
    safe_box_counts,
    tables_for,
    to_words,
    word_masks,
)

KEEP_EVALUATION_UP_TO = 131_072
"""A check of at most this many states also keeps the whole ``ShieldEvaluation`` in
``result.extra["evaluation"]`` (reports and repair read it), as the one-chunk path did."""

FORMAT = "shieldkit.verify-chunks/2"
"""Format of a work directory's ``manifest.json`` and of its chunk files (version 2: each
chunk records what it was computed for and a checksum of its content)."""

SPOT_CHECK_STATES = 64
"""States of each resumed chunk whose allowed sets are recomputed from the shield and
compared with the chunk's (chosen at random, so a chunk cannot be made to pass them)."""

COUNT_KEYS = (
    "violations", "same_cell", "swap", "violating_states", "empty", "safe_total", "blocked",
    "most_permissive",
)  # fmt: skip
"""The keys of ``ChunkResult.counts``."""

VIOLATION_KEYS = ("state", "i", "j", "a_i", "a_j", "joint", "kind")
"""The keys of ``ChunkResult.violations`` (``violation_arrays``)."""

KIND_NAMES = ("same_cell", "swap")
"""Violation kinds by code."""


@dataclass(frozen=True)
class StreamOptions:
    """How a streaming check runs (``shieldkit verify`` flags)."""

    chunk_size: int = DEFAULT_CHUNK_SIZE
    """States per chunk (``--chunk-size``)."""
    max_listed: int | None = None
    """Entries kept in each list of the result (violations, empty sets, deadlocked states);
    the counts stay exact. None keeps everything (``--max-violations``)."""
    all_violations: Path | None = None
    """Where to stream every violation as JSON lines (``--all-violations``), or None."""
    work_dir: Path | None = None
    """Where finished chunks are kept, to resume a killed check (``--work-dir``), or None."""
    progress: bool = False
    """Show progress bars (on stderr) for checks that take more than a few seconds."""
    backend: str = "local"
    """``local`` or ``ray`` (``--backend``)."""
    address: str | None = None
    """Ray cluster address (``--address``); None starts a local Ray."""
    shield_sha256: str | None = None
    """SHA-256 of the shield file, recorded in the work directory's manifest and in every
    chunk file; None: ``shield_digest`` of the shield object (with a work directory)."""
    liveness: bool = True
    """Decide property (3) (needs every state)."""
    max_states: int | None = None
    """Refuse a check of more states than this (``--max-states``; None: the default,
    ``shieldkit.contract.DEFAULT_MAX_STATES``)."""


@dataclass(frozen=True)
class ChunkPlan:
    """What every chunk of one check shares (picklable: it travels to Ray workers)."""

    layout: Layout
    """The layout."""
    agents: int
    """K."""
    threshold: float
    """t."""
    freeze_on_goal: bool
    """Goal freezing of the shield's env config."""
    count: int
    """N, the states checked: every state of the layout (a subset for ``check_evaluation``
    on an evaluation of some states)."""
    chunk_size: int
    """States per chunk."""
    max_listed: int | None
    """Entries kept per list and chunk (None: all)."""
    want_jsonl: bool
    """Whether chunks format every violation as JSON lines."""
    keep_evaluation: bool
    """Whether the (single) chunk keeps its safety values."""
    bound: bool = True
    """Whether chunks compute the most permissive bound (``verify.permissive``), as they do
    for K <= ``BOUND_MAX_AGENTS``; False for a check of some of the states, which reports none
    (``verify.exhaustive.check_evaluation``)."""
    shield_sha256: str | None = None
    """SHA-256 of the shield (its file's, or ``shield_digest``) that every chunk records."""
    env_config: str = "{}"
    """The shield's env config as canonical JSON (sorted keys), which every chunk records."""

    def ranges(self) -> list[tuple[int, int]]:
        """The chunks' index ranges, in order."""
        return [
            (lo, min(self.count, lo + self.chunk_size))
            for lo in range(0, self.count, self.chunk_size)
        ]

    def binding(self, lo: int, hi: int) -> dict[str, Any]:
        """What the chunk of states [lo, hi) of this check is bound to (its file records it,
        and a chunk that records anything else is not one of this check's)."""
        return {
            "format": FORMAT,
            "shield_sha256": self.shield_sha256,
            "layout_text": self.layout.text,
            "env_config": json.loads(self.env_config),
            "agents": self.agents,
            "threshold": self.threshold,
            "freeze_on_goal": self.freeze_on_goal,
            "states": self.count,
            "chunk_size": self.chunk_size,
            "lo": lo,
            "hi": hi,
            "max_listed": self.max_listed,
            "want_jsonl": self.want_jsonl,
            "keep_evaluation": self.keep_evaluation,
            "bound": self.bound,
        }


@dataclass(frozen=True)
class ChunkResult:
    """Exact counts and the first entries of one chunk of states [lo, hi)."""

    lo: int
    """First state index."""
    hi: int
    """One past the last state index."""
    codes: np.ndarray
    """uint8 ``[n, K]``: H_i of each state as a 5-bit action mask."""
    counts: dict[str, int]
    """``violations``, ``same_cell``, ``swap``, ``violating_states``, ``empty``,
    ``safe_total``, ``blocked``, ``most_permissive`` (-1: not computed)."""
    margin: float
    """min |F_i - t| over the chunk (inf when empty)."""
    violations: dict[str, np.ndarray]
    """The chunk's first violations as arrays (``violation_arrays`` keys)."""
    empty: np.ndarray
    """int ``[m, 2]``: the first (state index, agent) with an empty allowed set."""
    allowed_sum: np.ndarray
    """int64 ``[K, F]``: summed |H_i(s)| over the states with agent i on floor cell c."""
    violating_cells: np.ndarray
    """int64 ``[K, F]``: violating states with agent i on floor cell c."""
    jsonl: bytes = b""
    """Every violation of the chunk as JSON lines (when asked for)."""
    safety: np.ndarray | None = None
    """float32 ``[n, K, A]`` (only with ``ChunkPlan.keep_evaluation``)."""
    seconds: dict[str, float] = field(default_factory=dict)
    """Time of the chunk's parts (``evaluate``, ``bound``, ``classify``)."""
    numerics: ChunkNumerics | None = None
    """The chunk's float error bounds against its margins (``verify.numerics``); None only in
    a chunk file written before they were computed (such a chunk is recomputed)."""
    bound: np.ndarray | None = None
    """float64 ``[n, K, A]``: the float error bound of each entry (only with
    ``ChunkPlan.keep_evaluation`` and a shield whose arithmetic is modelled)."""

    def to_bytes(self, plan: ChunkPlan) -> bytes:
        """The chunk as an ``.npz`` file's bytes (what the work directory holds): its arrays,
        its ``plan.binding`` and a SHA-256 over all of them (``from_bytes`` checks both)."""
        meta = {
            "lo": self.lo, "hi": self.hi, "counts": self.counts, "margin": self.margin,
            "seconds": self.seconds, "binding": plan.binding(self.lo, self.hi),
            "numerics": None if self.numerics is None else self.numerics.to_json(),
        }  # fmt: skip
        arrays: dict[str, np.ndarray] = {
            "codes": self.codes,
            "empty": self.empty,
            "allowed_sum": self.allowed_sum,
            "violating_cells": self.violating_cells,
            "jsonl": np.frombuffer(self.jsonl, dtype=np.uint8),
            # JSON writes inf as Infinity, which json.loads reads back.
            "meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
        }
        for key, value in self.violations.items():
            arrays[f"v_{key}"] = value
        if self.safety is not None:
            arrays["safety"] = self.safety
        if self.bound is not None:
            arrays["bound"] = self.bound
        arrays["sha256"] = np.frombuffer(_checksum(arrays).encode(), dtype=np.uint8)
        buf = io.BytesIO()
        np.savez(buf, **arrays)  # type: ignore[arg-type]
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, plan: ChunkPlan, lo: int, hi: int) -> ChunkResult:
        """Inverse of ``to_bytes`` for the chunk [lo, hi) of ``plan``; ``BadChunk`` (naming
        why) for bytes that cannot be read, whose checksum fails, that were computed for
        anything else, or whose arrays do not fit the plan and each other."""
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                arrays = {name: z[name] for name in z.files}
        except Exception as exc:  # whatever a damaged file raises, it is damaged
            raise BadChunk(f"unreadable ({type(exc).__name__})") from None
        try:
            return _checked_chunk(arrays, plan, lo, hi)
        except BadChunk:
            raise
        except Exception as exc:  # a field of the wrong type or shape
            raise BadChunk(f"inconsistent ({type(exc).__name__})") from None


class BadChunk(ShieldkitError):
    """A chunk file that is not a valid chunk of this check (the message says why)."""


def _checksum(arrays: dict[str, np.ndarray]) -> str:
    """Hex SHA-256 over every array but ``sha256``: its name, dtype, shape and bytes."""
    digest = hashlib.sha256()
    for name in sorted(arrays):
        if name == "sha256":
            continue
        value = np.ascontiguousarray(arrays[name])
        digest.update(json.dumps([name, value.dtype.str, list(value.shape)]).encode())
        digest.update(value.tobytes())
    return digest.hexdigest()


def _expect(
    arrays: dict[str, np.ndarray], name: str, dtype: Any, shape: tuple[int | None, ...]
) -> np.ndarray:
    """``arrays[name]``, or BadChunk unless it has ``dtype`` and ``shape`` (None: any length)."""
    value = arrays[name]
    if (
        value.dtype != np.dtype(dtype)
        or len(value.shape) != len(shape)
        or any(want is not None and got != want for got, want in zip(value.shape, shape))
    ):
        raise BadChunk(
            f"{name} is {value.dtype}{list(value.shape)}, expected "
            f"{np.dtype(dtype)}{['*' if d is None else d for d in shape]}"
        )
    return value


def _checked_chunk(arrays: dict[str, np.ndarray], plan: ChunkPlan, lo: int, hi: int) -> ChunkResult:
    """The ChunkResult of a chunk file's arrays, after checking them (``from_bytes``)."""
    if "sha256" not in arrays or "meta" not in arrays:
        raise BadChunk("not a chunk of this format (no checksum)")
    if bytes(_expect(arrays, "sha256", np.uint8, (64,))).decode() != _checksum(arrays):
        raise BadChunk("its checksum does not match its content")
    meta = json.loads(bytes(_expect(arrays, "meta", np.uint8, (None,))).decode())
    want = json.loads(json.dumps(plan.binding(lo, hi)))
    theirs = meta.get("binding")
    if not isinstance(theirs, dict):
        raise BadChunk("it records no binding")
    for key in want:
        if theirs.get(key) != want[key]:
            what = "another shield" if key == "shield_sha256" else f"another {key}"
            raise BadChunk(f"it was computed for {what}")
    if set(theirs) != set(want):
        raise BadChunk("it records an unknown binding")
    n, k, f = hi - lo, plan.agents, len(plan.layout.floor_cells)
    names = {"codes", "empty", "allowed_sum", "violating_cells", "jsonl", "meta", "sha256"}
    names |= {f"v_{key}" for key in VIOLATION_KEYS}
    if plan.keep_evaluation:
        names.add("safety")
        if "bound" in arrays:  # only for a shield whose arithmetic is modelled
            names.add("bound")
    if set(arrays) != names:
        raise BadChunk(f"it holds the arrays {sorted(arrays)}, expected {sorted(names)}")
    codes = _expect(arrays, "codes", np.uint8, (n, k))
    if n and int(codes.max()) > int(ALL_ACTIONS):
        raise BadChunk("an allowed mask has bits beyond the actions")
    counts = meta["counts"]
    if not isinstance(counts, dict) or set(counts) != set(COUNT_KEYS):
        raise BadChunk("its counts have other keys")
    if any(type(v) is not int for v in counts.values()):
        raise BadChunk("a count is not an integer")
    computes_bound = plan.bound and k <= BOUND_MAX_AGENTS
    if min(v for key, v in counts.items() if key != "most_permissive") < 0 or (
        (counts["most_permissive"] >= 0) != computes_bound
    ):
        raise BadChunk("a count is out of range")
    if counts["same_cell"] + counts["swap"] != counts["violations"]:
        raise BadChunk("its violation kinds do not add up to its violations")
    if counts["violating_states"] > n or counts["blocked"] > counts["safe_total"]:
        raise BadChunk("a count exceeds the chunk's states")
    margin = meta["margin"]
    if type(margin) is not float or not 0.0 <= margin < math.inf:
        raise BadChunk("its margin is not a finite number")
    # The empty sets follow from the masks: recompute them.
    empty = _expect(arrays, "empty", np.int64, (None, 2))
    zero = np.argwhere(codes == 0)
    if counts["empty"] != len(zero):
        raise BadChunk("its empty-set count does not match its masks")
    if plan.max_listed is not None:
        zero = zero[: plan.max_listed]
    zero[:, 0] += lo
    if not np.array_equal(empty, zero):
        raise BadChunk("its listed empty sets do not match its masks")
    va = {key: arrays[f"v_{key}"] for key in VIOLATION_KEYS}
    listed = counts["violations"]
    if plan.max_listed is not None:
        listed = min(listed, plan.max_listed)
    for key in VIOLATION_KEYS:
        _expect(arrays, f"v_{key}", np.int64, (listed, k) if key == "joint" else (listed,))
    _check_violations(va, codes, lo, hi, k)
    sums = _expect(arrays, "allowed_sum", np.int64, (k, f))
    cells = _expect(arrays, "violating_cells", np.int64, (k, f))
    if (sums < 0).any() or not np.array_equal(
        sums.sum(axis=1), POPCOUNT[codes].astype(np.int64).sum(axis=0)
    ):
        raise BadChunk("its per-cell allowed counts do not match its masks")
    if (cells < 0).any() or (cells.sum(axis=1) != counts["violating_states"]).any():
        raise BadChunk("its per-cell violating counts do not match its violating states")
    jsonl = bytes(_expect(arrays, "jsonl", np.uint8, (None,)))
    if jsonl.count(b"\n") != (counts["violations"] if plan.want_jsonl else 0):
        raise BadChunk("its JSON lines do not match its violations")
    safety = None
    if plan.keep_evaluation:
        safety = _expect(arrays, "safety", np.float32, (n, k, NUM_ACTIONS))
        if not np.array_equal(bits_to_codes(safety > plan.threshold), codes):
            raise BadChunk("its safety values do not give its masks")
    bound = None
    if "bound" in names:
        bound = _expect(arrays, "bound", np.float64, (n, k, NUM_ACTIONS))
        if not np.isfinite(bound).all() or (bound < 0).any():
            raise BadChunk("its float error bounds are not finite and nonnegative")
    if meta.get("numerics") is None:
        # A chunk written without float error bounds is recomputed rather than trusted.
        raise BadChunk("it holds no float error bounds")
    numerics = ChunkNumerics.from_json(meta["numerics"])
    if numerics.within_error < 0 or not 0.0 <= numerics.max_bound < math.inf:
        raise BadChunk("its float error bounds are out of range")
    seconds = meta.get("seconds", {})
    if not isinstance(seconds, dict):
        raise BadChunk("its timings are not a mapping")
    return ChunkResult(
        lo=lo,
        hi=hi,
        codes=codes,
        counts=dict(counts),
        margin=margin,
        violations=va,
        empty=empty,
        allowed_sum=sums,
        violating_cells=cells,
        jsonl=jsonl,
        safety=safety,
        seconds={str(key): float(v) for key, v in seconds.items()},
        numerics=numerics,
        bound=bound,
    )


def _check_violations(
    va: dict[str, np.ndarray], codes: np.ndarray, lo: int, hi: int, k: int
) -> None:
    """BadChunk unless the listed violations lie in [lo, hi), in order, with agents i < j,
    actions in range that their joint action holds and their states' masks allow."""
    state, i, j, a_i, a_j, kind = (va[key] for key in ("state", "i", "j", "a_i", "a_j", "kind"))
    if not len(state):
        return
    joint = va["joint"]
    rows = np.arange(len(state))
    ok = (
        (state >= lo).all() and (state < hi).all() and (np.diff(state) >= 0).all()
        and (0 <= i).all() and (i < j).all() and (j < k).all()
        and ((kind == 0) | (kind == 1)).all()
        and (joint >= 0).all() and (joint < NUM_ACTIONS).all()
    )  # fmt: skip
    if not ok:
        raise BadChunk("a listed violation is out of range")
    if not (np.array_equal(joint[rows, i], a_i) and np.array_equal(joint[rows, j], a_j)):
        raise BadChunk("a listed violation's joint action does not hold its actions")
    allowed = codes[state - lo]
    bit_i = (allowed[rows, i] >> a_i.astype(np.uint8)) & 1
    bit_j = (allowed[rows, j] >> a_j.astype(np.uint8)) & 1
    if not (bit_i.all() and bit_j.all()):
        raise BadChunk("a listed violation's actions are not allowed by its masks")


def _jsonl(pos: np.ndarray, va: dict[str, np.ndarray]) -> bytes:
    """JSON lines of violations, each ``json.dumps(Violation.to_json())``."""
    lines = []
    for n, ja, kd, ii, jj, ai, aj in zip(
        va["state"], va["joint"], va["kind"], va["i"], va["j"], va["a_i"], va["a_j"]
    ):
        p = ", ".join(f"[{int(r)}, {int(c)}]" for r, c in pos[int(n)])
        joint = ", ".join(str(int(a)) for a in ja)
        lines.append(
            f'{{"positions": [{p}], "joint_action": [{joint}], "kind": "{KIND_NAMES[int(kd)]}", '
            f'"agents": [{int(ii)}, {int(jj)}], "actions": [{int(ai)}, {int(aj)}]}}\n'
        )
    return "".join(lines).encode()


def check_chunk(shield: Shield, plan: ChunkPlan, lo: int, hi: int) -> ChunkResult:
    """Evaluate and classify the states lo, ..., hi - 1 (see the module docstring)."""
    t0 = time.perf_counter()
    space, _ = tables_for(plan.layout, plan.agents, plan.freeze_on_goal)
    cells = space.unrank_range(lo, hi)
    n, k = len(cells), plan.agents
    obs = encode_obs(plan.layout, space.positions(cells))
    safety = np.asarray(shield.safety(obs))
    if safety.shape != (n, k, NUM_ACTIONS):
        raise ShieldkitError(
            f"shield.safety returned shape {list(safety.shape)}, expected {[n, k, NUM_ACTIONS]}"
        )
    t1 = time.perf_counter()
    # Every entry gets its bound, not only the smallest margins: each decision is checked.
    bound = safety_error_bound(shield, obs)
    t2 = time.perf_counter()
    res, _ = classify_chunk(plan, cells, safety, safety > plan.threshold, lo, bound)
    keep = plan.keep_evaluation
    return replace(
        res,
        safety=safety.astype(np.float32) if keep else None,
        bound=bound if keep else None,
        seconds={"evaluate": t1 - t0, "bound": t2 - t1, "classify": time.perf_counter() - t2},
    )


def classify_chunk(
    plan: ChunkPlan,
    cells: np.ndarray,
    safety: np.ndarray,
    allowed: np.ndarray,
    lo: int,
    bound: np.ndarray | None = None,
) -> tuple[ChunkResult, np.ndarray]:
    """Constraints (1) and (2), conservativeness, margin, float error bounds and heat-map
    counts of the states ``cells`` (floor-cell indices int ``[n, K]``, numbered lo, lo + 1,
    ... in the result), with the shield's values ``safety`` float ``[n, K, A]``, sets
    ``allowed`` bool ``[n, K, A]`` and float error bounds ``bound`` float ``[n, K, A]``
    (``verify.numerics.safety_error_bound``; None: not modelled, taken as 0); also bool
    ``[n]``: which states violate constraint (1).

    The one classifier of every exhaustive check: ``check_chunk`` runs it on a chunk of the
    state space, ``verify.exhaustive.check_evaluation`` on an evaluation held in memory.
    """
    space, tables = tables_for(plan.layout, plan.agents, plan.freeze_on_goal)
    k = plan.agents
    pos = space.positions(cells)
    n = len(cells)
    codes = bits_to_codes(allowed)
    margin = float(np.abs(safety.astype(np.float64) - plan.threshold).min()) if n else math.inf
    empty = codes == 0
    nonempty = ~empty.any(axis=1)
    same_n = np.zeros(n, dtype=np.int64)
    swap_n = np.zeros(n, dtype=np.int64)
    conflicts = {}
    # One uint64 word per state and agent pair, byte a_i the mask over a_j (``to_words``).
    own = [
        to_words(np.where((codes[:, i, None] & ACTION_BITS) != 0, np.uint8(0xFF), np.uint8(0)))
        for i in range(k)
    ]
    other = [to_words(np.repeat(codes[:, j, None], NUM_ACTIONS, axis=1)) for j in range(k)]
    for i in range(k):
        for j in range(i + 1, k):
            same = tables.same_words[i, j, cells[:, i], cells[:, j]]
            swap = tables.swap_words[i, j, cells[:, i], cells[:, j]]
            conflicts[(i, j)] = word_masks(same | swap)
            both = other[j] & own[i]
            same_n += popcount_words(same & both)
            swap_n += popcount_words(swap & both)
    same_n *= nonempty
    swap_n *= nonempty
    per_state = same_n + swap_n
    violating = per_state > 0
    every = np.full((n, k), ALL_ACTIONS, dtype=np.uint8)
    safe_total = safe_box_counts(tables, cells, every, conflicts)
    safe_allowed = safe_box_counts(tables, cells, codes, conflicts)
    # The first violations: the violating states in order until max_listed are covered.
    vstates = np.flatnonzero(violating)
    if plan.max_listed is not None and not plan.want_jsonl:
        upto = np.searchsorted(np.cumsum(per_state[vstates]), plan.max_listed) + 1
        vstates = vstates[:upto]
    va = violation_arrays(plan.layout, pos[vstates], allowed[vstates], plan.freeze_on_goal)
    va["state"] = vstates[va["state"]]
    jsonl = _jsonl(pos, va) if plan.want_jsonl else b""
    if plan.max_listed is not None:
        va = {key: value[: plan.max_listed] for key, value in va.items()}
    va["state"] = va["state"] + lo
    empties = np.argwhere(empty)
    if plan.max_listed is not None:
        empties = empties[: plan.max_listed]
    empties[:, 0] += lo
    f = space.num_floor
    allowed_sum = np.stack(
        [np.bincount(cells[:, i], weights=POPCOUNT[codes[:, i]], minlength=f) for i in range(k)]
    ).astype(np.int64)
    violating_cells = np.stack(
        [np.bincount(cells[violating, i], minlength=f) for i in range(k)]
    ).astype(np.int64)
    permissive = -1
    if plan.bound and k <= BOUND_MAX_AGENTS:
        permissive = int((safe_total - largest_box_sizes(conflicts, k, n)).sum())
    counts = {
        "violations": int(per_state.sum()),
        "same_cell": int(same_n.sum()),
        "swap": int(swap_n.sum()),
        "violating_states": int(violating.sum()),
        "empty": int(empty.sum()),
        "safe_total": int(safe_total.sum()),
        "blocked": int((safe_total - safe_allowed).sum()),
        "most_permissive": int(permissive),
    }
    result = ChunkResult(
        lo=lo,
        hi=lo + n,
        codes=codes,
        counts=counts,
        margin=margin,
        violations=va,
        empty=empties.astype(np.int64),
        allowed_sum=allowed_sum,
        violating_cells=violating_cells,
        jsonl=jsonl,
        numerics=chunk_numerics(safety, bound, plan.threshold, lo),
    )
    return result, violating


def check_chunk_bytes(shield: Shield, plan: ChunkPlan, lo: int, hi: int) -> bytes:
    """``check_chunk`` as ``.npz`` bytes (what a Ray task returns: one buffer, no pickles)."""
    return check_chunk(shield, plan, lo, hi).to_bytes(plan)


# -- bad input --------------------------------------------------------------------------------


def chunk_bytes(layout: Layout, agents: int, chunk_size: int) -> int:
    """Estimated peak bytes of one chunk: the observations (uint8 ``[n, K, obs_dim]``, one
    float32 batch of them), the safety values and the per-state tables of the classification."""
    dim = obs_dim(layout, agents)
    per_state = agents * dim + agents * NUM_ACTIONS * 10 + agents * agents * 40 + 400
    return chunk_size * per_state


def check_chunk_size(layout: Layout, agents: int, chunk_size: int) -> None:
    """ShieldkitError for a chunk size of 0 or less, or one whose chunk cannot fit in memory."""
    if chunk_size <= 0:
        raise ShieldkitError(f"--chunk-size must be a positive number of states, got {chunk_size}")
    need, have = chunk_bytes(layout, agents, chunk_size), available_memory()
    if need > have // 2:
        fit = max(1, (have // 2) // max(1, chunk_bytes(layout, agents, 1)))
        raise ShieldkitError(
            f"--chunk-size {chunk_size:,} needs about {need / 2**30:.1f} GiB per chunk, more than "
            f"half of the {have / 2**30:.1f} GiB available; use at most {fit:,}"
        )


# -- the work directory (resume) --------------------------------------------------------------


def _manifest(plan: ChunkPlan) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "shield_sha256": plan.shield_sha256,
        "layout_text": plan.layout.text,
        "env_config": json.loads(plan.env_config),
        "agents": plan.agents,
        "threshold": plan.threshold,
        "freeze_on_goal": plan.freeze_on_goal,
        "states": plan.count,
        "chunk_size": plan.chunk_size,
        "max_listed": plan.max_listed,
        "all_violations": plan.want_jsonl,
    }


def open_work_dir(path: Path, plan: ChunkPlan) -> None:
    """Create ``path`` with its manifest, or check that it holds chunks of this very check
    (each chunk file is checked again when it is read: ``ChunkResult.from_bytes``)."""
    path.mkdir(parents=True, exist_ok=True)
    manifest = path / "manifest.json"
    mine = _manifest(plan)
    if manifest.is_file():
        theirs = read_json(manifest, "work-directory manifest")
        if not isinstance(theirs, dict):
            raise ShieldkitError(f"{manifest}: not a work-directory manifest (not a JSON object)")
        differ = [k for k in mine if theirs.get(k) != mine[k]]
        if differ:
            raise ShieldkitError(
                f"work directory {path} holds chunks of another check ({differ[0]}: "
                f"{theirs.get(differ[0])!r} there, {mine[differ[0]]!r} now); use another "
                "--work-dir or delete it"
            )
    else:
        atomic_write_text(manifest, json.dumps(mine, indent=2) + "\n")


def _chunk_path(work: Path, lo: int) -> Path:
    return work / f"chunk-{lo:012d}.npz"


def load_finished(work: Path | None, plan: ChunkPlan, lo: int, hi: int) -> ChunkResult | None:
    """The chunk [lo, hi) of ``plan`` from the work directory, if it finished there; BadChunk
    (naming why) for a file that is not a valid chunk of this check."""
    if work is None:
        return None
    path = _chunk_path(work, lo)
    if not path.is_file():
        return None
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise BadChunk(f"unreadable ({exc.strerror or type(exc).__name__})") from None
    return ChunkResult.from_bytes(data, plan, lo, hi)


def spot_check(
    shield: Shield, plan: ChunkPlan, chunk: ChunkResult, rng: np.random.Generator
) -> None:
    """BadChunk unless the shield's allowed sets equal the chunk's masks on
    ``SPOT_CHECK_STATES`` of its states drawn by ``rng`` (a resumed chunk made for another
    shield, whatever it records, differs from this one's somewhere)."""
    space, _ = tables_for(plan.layout, plan.agents, plan.freeze_on_goal)
    n = chunk.hi - chunk.lo
    rows = np.sort(rng.choice(n, size=min(n, SPOT_CHECK_STATES), replace=False))
    cells = space.unrank(chunk.lo + rows)
    safety = np.asarray(shield.safety(encode_obs(plan.layout, space.positions(cells))))
    if safety.shape != (len(rows), plan.agents, NUM_ACTIONS):
        raise ShieldkitError(
            f"shield.safety returned shape {list(safety.shape)}, expected "
            f"{[len(rows), plan.agents, NUM_ACTIONS]}"
        )
    differ = np.flatnonzero((bits_to_codes(safety > plan.threshold) != chunk.codes[rows]).any(1))
    if len(differ):
        raise BadChunk(
            f"the shield's allowed sets differ from its masks in state {chunk.lo + rows[differ[0]]}"
        )


def shield_digest(shield: Shield) -> str | None:
    """Hex SHA-256 of what defines an in-memory shield (its metadata and its table, exception
    table or weights), or None for a shield of a kind it does not know."""
    from shieldkit.exception_table import ExceptionShield
    from shieldkit.table import TableShield

    digest = hashlib.sha256(shield.meta.to_json().encode())
    layers: list[Any] = [shield]
    while isinstance(layers[-1], ExceptionShield):
        layers.append(layers[-1].base)
    for layer in layers:
        if isinstance(layer, ExceptionShield):
            digest.update(layer.metadata().encode())
            arrays = layer.tensors()
        elif isinstance(layer, TableShield):
            digest.update(json.dumps(layer.to_json(), sort_keys=True).encode())
            arrays = {}
        elif callable(getattr(layer, "state_dict", None)):
            import torch

            # Raw bytes (as uint8) so every dtype, bfloat16 too, is hashed exactly.
            arrays = {
                f"{name}:{t.dtype}:{list(t.shape)}": t.detach()
                .to("cpu")
                .contiguous()
                .reshape(-1)
                .view(torch.uint8)
                .numpy()
                for name, t in layer.state_dict().items()
            }
        else:
            return None
        for name in sorted(arrays):
            value = np.ascontiguousarray(arrays[name])
            digest.update(json.dumps([name, value.dtype.str, list(value.shape)]).encode())
            digest.update(value.tobytes())
    return digest.hexdigest()


# -- running the chunks -----------------------------------------------------------------------

Runner = Callable[[Shield, ChunkPlan, list[tuple[int, int]]], Iterator[ChunkResult]]
"""Runs chunks (in any order), yielding each result when it is done."""


def run_local(
    shield: Shield, plan: ChunkPlan, ranges: list[tuple[int, int]]
) -> Iterator[ChunkResult]:
    """The chunks one after the other in this process."""
    for lo, hi in ranges:
        yield check_chunk(shield, plan, lo, hi)


def _bar(options: StreamOptions, total: int, desc: str, unit: str) -> Any:
    from tqdm import tqdm

    return tqdm(
        total=total,
        desc=desc,
        unit=unit,
        unit_scale=True,
        delay=2.0,
        disable=not options.progress,
        leave=False,
        dynamic_ncols=True,
    )


def verify_streaming(
    shield: Shield,
    options: StreamOptions | None = None,
    layout: Layout | None = None,
    runner: Runner | None = None,
) -> VerificationResult:
    """Check ``shield`` on every state of its layout in chunks (module docstring).

    The result equals ``verify_exhaustive``'s one-pass result (with ``max_listed=None``) and
    adds exact counts; ``result.extra`` holds the heat-map counts, timings and the liveness
    search's memory, and for at most ``KEEP_EVALUATION_UP_TO`` states the ShieldEvaluation.
    """
    opts = options or StreamOptions()
    start = time.perf_counter()
    lay = layout if layout is not None else shield_layout(shield)
    check_shield_fits(shield, lay)
    k = shield.meta.agents
    check_chunk_size(lay, k, opts.chunk_size)
    if opts.max_listed is not None and opts.max_listed < 0:
        raise ShieldkitError(f"--max-violations must be 0 or more, got {opts.max_listed}")

    limit = DEFAULT_MAX_STATES if opts.max_states is None else opts.max_states
    check_feasible(lay, k, max_states=limit, liveness=opts.liveness)
    freeze = bool(shield.meta.env_config.get("freeze_on_goal", True))
    digest = opts.shield_sha256
    if digest is None and opts.work_dir is not None:
        digest = shield_digest(shield)
        if digest is None:
            raise ShieldkitError(
                f"--work-dir binds its chunks to the shield's file or contents, and this "
                f"{type(shield).__name__} has neither; verify its file, or run without --work-dir"
            )
    space, tables = tables_for(lay, k, freeze)
    keep_ev = space.count <= min(KEEP_EVALUATION_UP_TO, opts.chunk_size)
    plan = ChunkPlan(
        layout=lay,
        agents=k,
        threshold=float(shield.meta.threshold),
        freeze_on_goal=freeze,
        count=space.count,
        chunk_size=opts.chunk_size,
        max_listed=opts.max_listed,
        want_jsonl=opts.all_violations is not None,
        keep_evaluation=keep_ev,
        shield_sha256=digest,
        env_config=json.dumps(dict(shield.meta.env_config), sort_keys=True),
    )
    if opts.work_dir is not None:
        open_work_dir(Path(opts.work_dir), plan)
    work = None if opts.work_dir is None else Path(opts.work_dir)
    ranges = plan.ranges()
    done: dict[int, ChunkResult] = {}
    rejected: list[str] = []
    rng = np.random.default_rng()  # fresh entropy: no file can know which states are checked
    for lo, hi in ranges:
        try:
            found = load_finished(work, plan, lo, hi)
            if found is not None:
                spot_check(shield, plan, found, rng)
                done[lo] = found
        except BadChunk as exc:
            rejected.append(f"{_chunk_path(Path(), lo).name}: {exc}")
    if rejected:
        sys.stderr.write(
            f"shieldkit: {work}: recomputing {len(rejected):,} chunk file(s) that are not "
            f"valid chunks of this check (first {rejected[0]})\n"
        )
    todo = [r for r in ranges if r[0] not in done]
    resumed = len(done)
    with _bar(opts, space.count, "verify", "states") as bar:
        bar.update(sum(c.hi - c.lo for c in done.values()))
        for res in (runner or run_local)(shield, plan, todo):
            if work is not None:
                atomic_write_bytes(_chunk_path(work, res.lo), res.to_bytes(plan))
            done[res.lo] = res
            bar.update(res.hi - res.lo)
    chunks = [done[lo] for lo, _ in ranges]
    checked = time.perf_counter()
    result = _reduce(shield, plan, opts, space, tables, chunks, start)
    extra = dict(result.extra)
    extra.update(
        chunks=len(chunks),
        resumed_chunks=resumed,
        rejected_chunks=len(rejected),
        rejected=tuple(rejected),
        chunk_size=plan.chunk_size,
        backend=opts.backend,
        check_seconds=checked - start,
        evaluation_seconds=sum(c.seconds.get("evaluate", 0.0) for c in chunks),
        classify_seconds=sum(c.seconds.get("classify", 0.0) for c in chunks),
        bound_seconds=sum(c.seconds.get("bound", 0.0) for c in chunks),
    )
    return replace(result, seconds=time.perf_counter() - start, extra=extra)


def violation_list(va: dict[str, np.ndarray], positions: np.ndarray) -> list[Violation]:
    """``Violation``s of a chunk's violation arrays (``violation_arrays`` keys), whose states
    are at ``positions`` int ``[V, K, 2]`` (one row per violation)."""
    return [
        Violation(
            positions_key(p),
            tuple(int(a) for a in ja),
            KIND_NAMES[int(kd)],
            (int(ii), int(jj)),
            (int(ai), int(aj)),
        )
        for p, ja, kd, ii, jj, ai, aj in zip(
            positions, va["joint"], va["kind"], va["i"], va["j"], va["a_i"], va["a_j"]
        )
    ]


def empty_list(empty: np.ndarray, positions: np.ndarray) -> list[EmptySet]:
    """``EmptySet``s of a chunk's (state, agent) rows ``empty`` int ``[m, 2]``, whose states
    are at ``positions`` int ``[m, K, 2]``."""
    return [EmptySet(positions_key(p), int(a)) for p, a in zip(positions, empty[:, 1])]


def _violations(
    plan: ChunkPlan, space: StateSpace, chunks: Iterable[ChunkResult]
) -> list[Violation]:
    out: list[Violation] = []
    for c in chunks:
        if plan.max_listed is not None and len(out) >= plan.max_listed:
            break
        va = c.violations
        if len(va.get("state", ())):
            out += violation_list(va, space.positions(space.unrank(va["state"])))
    return out if plan.max_listed is None else out[: plan.max_listed]


def _empties(plan: ChunkPlan, space: StateSpace, chunks: Iterable[ChunkResult]) -> list[EmptySet]:
    out: list[EmptySet] = []
    for c in chunks:
        if plan.max_listed is not None and len(out) >= plan.max_listed:
            break
        if len(c.empty):
            out += empty_list(c.empty, space.positions(space.unrank(c.empty[:, 0])))
    return out if plan.max_listed is None else out[: plan.max_listed]


def _first_states(space: StateSpace, mask: np.ndarray, limit: int | None) -> tuple[Any, ...]:
    idx = np.flatnonzero(mask)
    if limit is not None:
        idx = idx[:limit]
    pos = space.positions(space.unrank(idx))
    return tuple(positions_key(p) for p in pos)


def streaming_liveness(
    space: StateSpace,
    tables: PairTables,
    chunks: list[ChunkResult],
    max_listed: int | None,
    progress: bool = False,
) -> Liveness:
    """Property (3) from the chunks' allowed masks, over the implicit graph."""
    start = time.perf_counter()
    keys = DenseKeys(space, tables)
    valid = keys.valid_flags()
    packed = np.zeros(keys.size, dtype=np.uint32)
    for c in chunks:
        keys.pack_codes(c.lo, c.codes, packed)
    opts = StreamOptions(progress=progress)
    with _bar(opts, space.count, "liveness (shield)", "states") as bar:
        live_d = implicit_goal_distances(
            space, tables, packed, keys=keys, valid=valid, progress=bar
        )
    live_keys = live_d >= 0
    del live_d, packed
    # The map's search starts from the states the shield's leaves unreached (none: nothing).
    with _bar(opts, space.count, "liveness (map)", "states") as bar:
        map_keys = map_live_keys(space, tables, live_keys, keys=keys, valid=valid, progress=bar)
    live, map_live = keys.by_rank(live_keys), keys.by_rank(map_keys)
    del live_keys, map_keys
    dead = map_live & ~live
    memory = keys.nbytes(with_codes=True) + valid.nbytes + space.count * 2
    goal = positions_key(np.asarray(space.layout.goals[: space.agents]))
    n_dead, n_map = int(dead.sum()), int((~map_live).sum())
    listed_dead = _first_states(space, dead, max_listed)
    listed_map = _first_states(space, ~map_live, max_listed)
    return Liveness(
        holds=n_dead == 0,
        deadlocked=listed_dead,
        map_deadlocked=listed_map,
        live_states=int(live.sum()),
        goal=goal,
        seconds=time.perf_counter() - start,
        deadlocked_count=n_dead if n_dead > len(listed_dead) else None,
        map_deadlocked_count=n_map if n_map > len(listed_map) else None,
        memory_bytes=memory,
    )


def _write_all_violations(path: Path, chunks: list[ChunkResult]) -> None:
    """Concatenate the chunks' JSON lines into ``path`` atomically (streamed, not in memory)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_chunks(path, (c.jsonl for c in chunks))


def bound_total(parts: Iterable[int]) -> int | None:
    """The most permissive bound: the sum of the chunks' ``counts["most_permissive"]``; None
    unless every chunk computed it (``ChunkPlan.bound``; a chunk resumed from the work
    directory of an older version, which computed it for K = 2 only, holds -1)."""
    listed = list(parts)
    return None if not listed or min(listed) < 0 else sum(listed)


def _reduce(
    shield: Shield,
    plan: ChunkPlan,
    opts: StreamOptions,
    space: StateSpace,
    tables: PairTables,
    chunks: list[ChunkResult],
    start: float,
) -> VerificationResult:
    total = {key: sum(c.counts[key] for c in chunks) for key in chunks[0].counts}
    violations = _violations(plan, space, chunks)
    empties = _empties(plan, space, chunks)
    margins = [c.margin for c in chunks if math.isfinite(c.margin)]
    margin = min(margins) if margins else None
    numerics = reduce_numerics(
        [c.numerics for c in chunks if c.numerics is not None],
        lambda rows: space.positions(space.unrank(rows)),
    )
    liveness = (
        streaming_liveness(space, tables, chunks, plan.max_listed, opts.progress)
        if opts.liveness
        else None
    )
    if opts.all_violations is not None:
        _write_all_violations(Path(opts.all_violations), chunks)
    k = plan.agents
    allowed_sum = np.sum([c.allowed_sum for c in chunks], axis=0)
    violating_cells = np.sum([c.violating_cells for c in chunks], axis=0)
    visits = math.perm(space.num_floor - 1, k - 1)
    extra: dict[str, Any] = {
        "heatmap": {
            "floor": space.floor,
            "allowed_mean": allowed_sum / visits,
            "violating_states": violating_cells,
            "layout": plan.layout,
        },
    }
    if plan.keep_evaluation:
        ev = ShieldEvaluation(
            layout=plan.layout,
            agents=k,
            states=space.positions(space.unrank_range(0, space.count)),
            safety=np.concatenate([c.safety for c in chunks if c.safety is not None]),
            allowed=np.concatenate([c.safety for c in chunks if c.safety is not None])
            > plan.threshold,
            threshold=plan.threshold,
            freeze_on_goal=plan.freeze_on_goal,
            seconds=sum(c.seconds.get("evaluate", 0.0) for c in chunks),
            env_config=dict(shield.meta.env_config),
            error_bound=np.concatenate([c.bound for c in chunks if c.bound is not None])
            if all(c.bound is not None for c in chunks)
            else None,
        )
        extra["evaluation"] = ev
    n_viol, n_empty = total["violations"], total["empty"]
    return VerificationResult(
        env="gridworld",
        layout=plan.layout.name,
        agents=k,
        method="exhaustive",
        states_checked=space.count,
        joint_actions_checked=space.count * NUM_ACTIONS**k,
        seconds=time.perf_counter() - start,
        violations=tuple(violations),
        empty=tuple(empties),
        conservativeness_count=total["blocked"],
        conservativeness_fraction=total["blocked"] / total["safe_total"]
        if total["safe_total"]
        else 0.0,
        margin=margin,
        numerics=numerics,
        liveness=liveness,
        most_permissive_count=bound_total(c.counts["most_permissive"] for c in chunks),
        safe_joint_actions=total["safe_total"],
        violation_count=n_viol if n_viol > len(violations) else None,
        violating_state_count=total["violating_states"] if n_viol > len(violations) else None,
        violation_kinds={"same_cell": total["same_cell"], "swap": total["swap"]}
        if n_viol > len(violations)
        else None,
        empty_count=n_empty if n_empty > len(empties) else None,
        extra=extra,
    )


def remove_work_dir(path: Path) -> None:
    """Delete a work directory (its manifest and chunk files only)."""
    if (path / "manifest.json").is_file():
        shutil.rmtree(path)
