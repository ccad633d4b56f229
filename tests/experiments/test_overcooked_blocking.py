"""``experiments.overcooked_blocking``: the largest safe box is exact, and the counts add up."""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from experiments.overcooked_blocking import largest_safe_boxes, main, run_counts
from shieldkit.config import CI
from shieldkit.train import train


def brute_force_box(bad: np.ndarray) -> int:
    """The largest |H_0| * |H_1| over every pair of nonempty sets with no unsafe pair inside."""
    a = bad.shape[0]
    best = 0
    for code0, code1 in itertools.product(range(1, 1 << a), repeat=2):
        h0 = [i for i in range(a) if code0 >> i & 1]
        h1 = [j for j in range(a) if code1 >> j & 1]
        if not bad[np.ix_(h0, h1)].any():
            best = max(best, len(h0) * len(h1))
    return best


@settings(max_examples=30, deadline=None)
@given(arrays(bool, st.tuples(st.integers(1, 3), st.just(4), st.just(4))))
def test_the_largest_safe_box_equals_a_search_over_every_pair_of_sets(bad: np.ndarray) -> None:
    assert largest_safe_boxes(bad).tolist() == [brute_force_box(b) for b in bad]


def test_a_state_where_every_joint_action_collides_has_no_safe_box() -> None:
    bad = np.ones((1, 6, 6), bool)
    assert largest_safe_boxes(bad).tolist() == [0]
    bad[0, 2, :] = False  # chef 0's action 2 is safe with everything
    assert largest_safe_boxes(bad).tolist() == [6]


def test_the_script_writes_one_row_per_overcooked_run(tmp_path: Path) -> None:
    run = tmp_path / "cramped_room-cegis-s0"
    config = dataclasses.replace(CI, env="overcooked", method="cegis", total_steps=1_000)
    train(config, run)
    out = tmp_path / "blocking.md"
    assert main([str(out), str(run)]) == 0
    lines = out.read_text().splitlines()
    assert len(lines) == 3 and lines[2].startswith("| cramped_room-cegis-s0 | ")
    counts = run_counts(run, steps_per_env=10)
    assert counts["states"] == CI.num_envs * 10
    assert 0.0 <= counts["overblocked"] <= counts["blocked"] <= 12.0
