"""z3 proofs of the fleet trainer's guarantees (in ``shieldkit prove``), and the locality lemma against the env."""

from __future__ import annotations

import itertools

import numpy as np

from shieldkit.envs.fleet import unsafe
from shieldkit.verify.prove import (
    prove_locality,
    prove_pair_mixing_igs,
    prove_pairwise_theorem1,
    run_all_proofs,
)


def test_every_fleet_guarantee_is_proved_by_z3_and_listed_by_shieldkit_prove() -> None:
    results = [prove_locality(), prove_pair_mixing_igs()]
    results += [prove_pairwise_theorem1(k) for k in range(2, 9)]
    listed = {r.statement for r in run_all_proofs(naive_actions=2, direct_actions=())}
    assert {r.statement for r in results} <= listed
    assert all(r.holds and r.result == "proved" for r in results), [
        (r.statement, r.result) for r in results if not r.holds
    ]


def test_the_envs_colliding_pairs_are_all_within_distance_two() -> None:
    # The lemma's premise is the env's rule: check it on every pair of cells of an open 5x5
    # floor and every pair of actions.
    walls = np.zeros((5, 5), dtype=bool)
    cells = list(itertools.product(range(5), range(5)))
    far = 0
    for p, q in itertools.combinations(cells, 2):
        pos = np.array([[p, q]] * 25)
        acts = np.array(list(itertools.product(range(5), range(5))))
        hit = unsafe(pos, acts, np.zeros((25, 2), bool), walls).unsafe
        d = abs(p[0] - q[0]) + abs(p[1] - q[1])
        if hit.any():
            assert 1 <= d <= 2
        far += d > 2
    assert far > 0
