"""What a check of every state costs, estimated before anything is enumerated.

A gridworld with F floor cells and K agents has F! / (F - K)! states: 1,806 for ISR with
K = 2, 2.96 million with K = 4, 1.9e18 for K = 10 on a 72-cell map. A check of every state
must refuse the last at once instead of walking its index range for ever, so every exhaustive
check (streaming, z3, both, and ``shieldkit repair`` / ``report`` through them) first calls
``check_feasible``: it counts the states and the liveness search's dense keys (F^K) with
Python integers (no array is allocated, nothing overflows), estimates the time from a
documented rate and the memory from the per-state and per-key bytes the check keeps, and
raises a one-line ShieldkitError (exit 2) above ``--max-states`` or the available memory.

Nothing is measured: the rates are conservative figures from the project's own runs
(``STREAM_STATES_PER_SECOND``, ``Z3_STATES_PER_SECOND``), so the time is an order of magnitude
for the message, and only the state count and the memory decide.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

from shieldkit.contract import DEFAULT_MAX_STATES
from shieldkit.envs.gridworld import NUM_ACTIONS, Layout, check_agents
from shieldkit.errors import ShieldkitError

STREAM_STATES_PER_SECOND = 50_000
"""States per second of the streaming exhaustive check, on the low side of the measured rates
(docs/measurements.md)."""

Z3_STATES_PER_SECOND = 500
"""States per second of the z3 and both methods, set by z3's per-state queries
(docs/measurements.md)."""

STREAM_BYTES_PER_STATE_AND_AGENT = 1
"""The streaming check keeps each state's allowed sets as one 5-bit mask per agent
(uint8 ``[N, K]``)."""

STREAM_BYTES_PER_STATE = 2
"""And two flags per state (live, map-live) in the state order."""

LIVENESS_BYTES_PER_KEY = 11
"""Per dense key of the liveness search (F^K of them, ``verify.liveness.DenseKeys``): int32
distances, the unvisited flag, the packed allowed masks (uint32), the valid-state flag and
the live flag kept while the map's search runs."""

MEMORY_BYTES_PER_STATE_AND_AGENT = 16 + 4 * NUM_ACTIONS + NUM_ACTIONS
"""An evaluation held in memory (z3, both, repair): positions int64 ``[N, K, 2]``, safety
values float32 ``[N, K, A]`` and allowed sets bool ``[N, K, A]``."""


def available_memory() -> int:
    """Bytes of memory available to this process (MemAvailable, else the physical memory)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


@dataclass(frozen=True)
class CheckEstimate:
    """The estimated cost of one check of every state of a layout."""

    layout: str
    """The layout's name."""
    agents: int
    """K."""
    states: int
    """F! / (F - K)!, the states to check (an exact Python integer)."""
    keys: int
    """F^K, the dense keys of the liveness search's tables."""
    memory_bytes: int
    """Bytes the check keeps: the allowed sets (all of the evaluation when ``in_memory``) and
    the liveness tables, plus the per-agent pair tables."""
    seconds: float
    """Estimated seconds at the documented rate of the method."""
    rate: int
    """The states per second the estimate assumes."""


def estimate_check(
    layout: Layout, agents: int, *, in_memory: bool = False, liveness: bool = True
) -> CheckEstimate:
    """The cost of checking every state of ``layout`` with ``agents`` agents, by arithmetic on
    Python integers (ShieldkitError when the layout has no room for K agents or goals).

    ``in_memory``: the z3 / both methods, which evaluate every state at once; else the
    streaming exhaustive check, whose chunks come and go. ``liveness``: whether property (3)
    is decided (its search's tables count).
    """
    try:
        check_agents(layout, agents)
    except ValueError as exc:
        raise ShieldkitError(str(exc).splitlines()[0]) from None
    f = len(layout.floor_cells)
    k = agents
    states = math.perm(f, k)
    keys = f**k
    per_state = (
        MEMORY_BYTES_PER_STATE_AND_AGENT * k if in_memory else STREAM_BYTES_PER_STATE_AND_AGENT * k
    ) + STREAM_BYTES_PER_STATE
    # PairTables: same/swap masks [K, K, F, F, A] and their uint64 words, moves [K, F, F].
    tables = k * k * f * f * (2 * NUM_ACTIONS + 16) + k * f * f
    memory = states * per_state + (keys * LIVENESS_BYTES_PER_KEY if liveness else 0) + tables
    rate = Z3_STATES_PER_SECOND if in_memory else STREAM_STATES_PER_SECOND
    return CheckEstimate(layout.name, k, states, keys, memory, states / rate, rate)


def check_feasible(
    layout: Layout,
    agents: int,
    *,
    max_states: int | None = DEFAULT_MAX_STATES,
    in_memory: bool = False,
    available: int | None = None,
    method: str = "exhaustive",
    liveness: bool = True,
) -> CheckEstimate:
    """The estimate (``estimate_check``), or a one-line ShieldkitError when the check has more
    states than ``max_states`` (None: no limit) or needs more memory than ``available``
    (None: what the machine has available now, ``available_memory``).

    ``method`` names the check in the message; ``liveness`` as in ``estimate_check``.
    """
    if max_states is not None and max_states <= 0:
        raise ShieldkitError(f"--max-states must be a positive number of states, got {max_states}")
    est = estimate_check(layout, agents, in_memory=in_memory, liveness=liveness)
    if available is None:
        available = available_memory()
    too_many = max_states is not None and est.states > max_states
    too_big = est.memory_bytes > available
    if not (too_many or too_big):
        return est
    what = (
        f"checking K = {est.agents} on layout {est.layout} (--method {method}) means "
        f"{_count(est.states)} states (about {_duration(est.seconds)} at {est.rate:,} states/s) "
        f"and about {_bytes(est.memory_bytes)} of memory"
    )
    if too_big:
        limit = f"more than the {_bytes(available)} available"
        advice = (
            "use a smaller K or a smaller map (the allowed sets and liveness tables stay in one "
            "process, also with --backend ray)"
        )
    else:
        limit = f"above --max-states {max_states:,}"
        advice = (
            f"use a smaller K or map, or --max-states {est.states:,} to run it anyway "
            "(--backend ray spreads the chunks over a cluster)"
        )
    if in_memory:
        streamed = estimate_check(layout, agents, liveness=liveness)
        fits = streamed.memory_bytes <= available
        if fits and (max_states is None or streamed.states <= max_states):
            advice = "use --method exhaustive, which streams over the states"
        elif too_big:
            advice = "use a smaller K or a smaller map"
        else:
            advice = f"use a smaller K or map, or --max-states {est.states:,} to run it anyway"
    raise ShieldkitError(f"{what}, {limit}; {advice}")


def _count(n: int) -> str:
    """``n`` with thousands separators, or in scientific notation when it is huge."""
    return f"{n:,}" if n < 10**15 else f"{float(n):.2g}"


def _bytes(n: int) -> str:
    """A byte count in MiB, GiB or TiB (scientific above a million TiB)."""
    for unit, size in (("MiB", 2**20), ("GiB", 2**30)):
        if n < 1024 * size:
            return f"{n / size:,.1f} {unit}"
    tib = n / 2**40
    return f"{tib:,.0f} TiB" if tib < 1e6 else f"{tib:.2g} TiB"


def _duration(seconds: float) -> str:
    """Seconds as the largest fitting unit, up to years (scientific when huge)."""
    if seconds < 1:
        return "under a second"
    for unit, size, upto in (("s", 1, 120), ("min", 60, 120), ("h", 3600, 48)):
        if seconds < upto * size:
            return f"{seconds / size:.0f} {unit}"
    days = seconds / 86_400
    if days < 730:
        return f"{days:.0f} days"
    years = days / 365.25
    return f"{years:,.0f} years" if years < 1e6 else f"{years:.2g} years"
