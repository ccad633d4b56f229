"""What a check of every state costs (``verify.cost``): exact counts in Python integers, the
memory the check keeps, and the one-line refusal above ``--max-states`` or the memory there
is, with the advice that fits."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.contract import DEFAULT_MAX_STATES
from shieldkit.envs.gridworld import Layout, load_layout
from shieldkit.errors import ShieldkitError
from shieldkit.table import TableShield
from shieldkit.verify.cost import (
    LIVENESS_BYTES_PER_KEY,
    STREAM_STATES_PER_SECOND,
    Z3_STATES_PER_SECOND,
    available_memory,
    check_feasible,
    estimate_check,
)
from shieldkit.verify.statespace import StateSpace
from shieldkit.verify.streaming import verify_streaming
from tests.helpers import TEN_GOALS

ISR = load_layout("isr")
TEN = Layout.parse(TEN_GOALS, "ten")
PLENTY = 2**80
"""More memory than any check needs, so that only the state count decides."""


def allow_everything(layout: Layout, k: int) -> TableShield:
    return TableShield(layout, k, np.zeros((0, k, 2)), np.zeros((0, k, 5)), np.ones((k, 5), bool))


@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_the_estimated_states_are_the_state_spaces_count(k: int) -> None:
    est = estimate_check(ISR, k)
    space = StateSpace.of(ISR, k)
    assert est.states == space.count and est.keys == space.num_floor**k


def test_the_estimate_of_ten_agents_is_exact_in_python_integers() -> None:
    layout = Layout.parse(TEN_GOALS, "ten")
    est = estimate_check(layout, 10)
    assert est.states == math.perm(72, 10) and est.keys == 72**10
    assert est.memory_bytes > 2**64  # beyond any fixed-width integer


def test_the_estimated_memory_covers_what_the_liveness_search_reports() -> None:
    small = Layout.parse("....\n.#..\n0.1.\n..2.\n", "small")
    result = verify_streaming(allow_everything(small, 3))
    assert result.liveness is not None and result.liveness.memory_bytes is not None
    assert estimate_check(small, 3).memory_bytes >= result.liveness.memory_bytes
    assert (
        estimate_check(small, 3, liveness=False).memory_bytes
        < estimate_check(small, 3).memory_bytes
    )


def test_the_default_limit_lets_todays_largest_checks_run_and_refuses_more_memory_than_there_is() -> (
    None
):
    # A SUNY-sized map: 74 floor cells, 27.6 million states with K = 4.
    suny = Layout.parse("\n".join(["." * 10] * 7 + ["0123######"]) + "\n", "suny-sized")
    est = check_feasible(suny, 4, available=8 * 2**30)
    assert est.states == 27_615_024 < DEFAULT_MAX_STATES and est.memory_bytes < 2**30
    with pytest.raises(ShieldkitError, match=re.escape("more than the 256.0 MiB available")):
        check_feasible(suny, 4, available=2**28)


def test_the_in_memory_methods_cost_more_memory_and_go_at_z3s_rate() -> None:
    streamed, in_memory = estimate_check(ISR, 3), estimate_check(ISR, 3, in_memory=True)
    assert in_memory.memory_bytes > streamed.memory_bytes
    assert (streamed.rate, in_memory.rate) == (STREAM_STATES_PER_SECOND, Z3_STATES_PER_SECOND)
    assert in_memory.seconds == pytest.approx(in_memory.states / Z3_STATES_PER_SECOND)
    without = estimate_check(ISR, 3, liveness=False)
    assert streamed.memory_bytes - without.memory_bytes == streamed.keys * LIVENESS_BYTES_PER_KEY


@given(k=st.integers(1, 10), limit=st.integers(1, 10**20))
def test_a_check_is_refused_exactly_when_it_has_more_states_than_the_limit(
    k: int, limit: int
) -> None:
    states = math.perm(len(TEN.floor_cells), k)
    if states > limit:
        with pytest.raises(ShieldkitError, match=re.escape(f"above --max-states {limit:,}")):
            check_feasible(TEN, k, max_states=limit, available=PLENTY)
    else:
        assert check_feasible(TEN, k, max_states=limit, available=PLENTY).states == states
    assert check_feasible(TEN, k, max_states=None, available=PLENTY).states == states


def test_a_refusal_is_one_line_with_the_count_the_time_and_how_to_run_it_anyway() -> None:
    with pytest.raises(ShieldkitError) as info:
        check_feasible(TEN, 10, available=PLENTY)
    message = str(info.value)
    assert "\n" not in message and "K = 10 on layout ten (--method exhaustive)" in message
    assert "1.9e+18 states" in message and "years" in message
    assert f"--max-states {math.perm(72, 10):,} to run it anyway" in message


def test_an_in_memory_check_that_would_stream_is_told_to_stream() -> None:
    streamed = estimate_check(ISR, 3)
    with pytest.raises(ShieldkitError, match="use --method exhaustive, which streams"):
        check_feasible(ISR, 3, in_memory=True, method="z3", available=streamed.memory_bytes + 1)


@pytest.mark.parametrize("limit", [0, -5])
def test_a_limit_that_is_not_positive_is_refused(limit: int) -> None:
    with pytest.raises(ShieldkitError, match="--max-states must be a positive number"):
        check_feasible(ISR, 2, max_states=limit)


def test_more_agents_than_the_layout_has_goals_is_one_line() -> None:
    with pytest.raises(ShieldkitError, match="supports 1 to") as info:
        estimate_check(ISR, ISR.max_agents + 1)
    assert "\n" not in str(info.value)


def test_the_memory_available_is_a_positive_byte_count() -> None:
    assert available_memory() > 2**20
