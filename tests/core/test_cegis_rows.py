"""``shieldkit.cegis.rows``: a search's labelled rows, and blocked decisions as joint actions."""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shieldkit.cegis.rows import CounterexampleRows, overblocked_joint_actions


def test_concatenated_rows_keep_their_order_and_target_every_agent_where_a_part_named_none() -> (
    None
):
    a = dataclasses.replace(CounterexampleRows.empty(2, 3, 4, rows=2), target_agents=None)
    named = np.array([[True, False]])
    b = CounterexampleRows(
        obs=np.ones((1, 2, 3), np.uint8),
        state=np.ones((1, 4), np.uint8),
        joint_actions=np.array([[1, 2]], np.uint8),
        unsafe=np.array([True]),
        target_agents=named,
    )
    both = CounterexampleRows.concat([a, b])
    assert len(both) == 3 and both.obs[2].all() and not both.obs[:2].any()
    assert both.agents_targeted().tolist() == [[True, True], [True, True], [True, False]]


@given(
    allowed=arrays(bool, (6, 2, 4)),
    conflict=arrays(bool, (6, 2, 4)),
    limit=st.integers(0, 50),
)
def test_overblocked_joint_actions_are_the_blocked_unconflicted_entries_up_to_the_limit(
    allowed: np.ndarray, conflict: np.ndarray, limit: int
) -> None:
    n, joint = overblocked_joint_actions(allowed, conflict, limit)
    entries = ~allowed & ~conflict & allowed.any(axis=-1, keepdims=True)
    assert len(n) == len(joint) <= min(limit, int(entries.sum()))
    if limit >= entries.sum():
        assert len(n) == entries.sum()
    assert np.all(np.diff(n) >= 0)  # state order
    for state, actions in zip(n.tolist(), joint.tolist()):
        # One agent takes a blocked action free of conflict, the others their first allowed.
        own = [i for i in range(2) if entries[state, i, actions[i]]]
        assert own
        for i in range(2):
            if i not in own:
                assert actions[i] == int(allowed[state, i].argmax())
