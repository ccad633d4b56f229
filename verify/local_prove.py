"""z3 proofs of the guarantees of shielded MAPPO at fleet scale (docs/design.md, "Shielded
MAPPO at fleet scale"), the way ``verify.prove`` covers Theorems 1 and 2 for the joint state.

- **Locality** (``prove_locality``, integers): two agents on distinct cells whose next cells
  (each its own cell or one of its four neighbours: a move, a wall bump or a frozen agent)
  coincide, or who swap, are within Manhattan distance 2. So every collision is seen by a
  pair that ``fleet_mappo.interacting_pairs`` lists, and the pair mixing and its L^F cover
  every unsafe step.
- **Pairwise Theorem 1** (``prove_pairwise_theorem1``, reals, K = 2..8): if for every pair of
  agents its mixed F_ij = min(F_i, F_j) lies at or below the pair's safety indicator (1 safe,
  0 unsafe: IGS of the pair, Definition 6 restricted to two agents), then no joint action in
  H_1 x ... x H_K (every F_i > t) has an unsafe pair.
- **Pair mixing is IGS** (``prove_pair_mixing_igs``, reals): min(F_i, F_j) is never above both
  of F_i and F_j (Theorem 2 with no D).

The learned shield never proves the premise of pairwise Theorem 1 (its labels are
statistical); the compositional check decides it exactly for every pair configuration of the
map, which is why the fleet trainer ends with it.
"""

from __future__ import annotations

from typing import Any

import z3

from shieldkit.verify.prove import ProofResult, _prove, _real_min


def _next_cell(s: z3.Solver, name: str, row: z3.ArithRef, col: z3.ArithRef) -> tuple[Any, Any]:
    """A next cell of (row, col): itself or one of its 4 neighbours."""
    dr, dc = z3.Int(f"dr_{name}"), z3.Int(f"dc_{name}")
    s.add(z3.Or([z3.And(dr == a, dc == b) for a, b in ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))]))
    return row + dr, col + dc


def prove_locality() -> ProofResult:
    """Locality: a same-next-cell or swap collision of two agents on distinct cells implies
    1 <= |p - q|_1 <= 2 (integers; any walls, any freezing)."""

    def build(s: z3.Solver) -> None:
        pr, pc, qr, qc = z3.Ints("pr pc qr qc")
        npr, npc = _next_cell(s, "p", pr, pc)
        nqr, nqc = _next_cell(s, "q", qr, qc)
        s.add(z3.Or(pr != qr, pc != qc))
        same = z3.And(npr == nqr, npc == nqc)
        swap = z3.And(npr == qr, npc == qc, nqr == pr, nqc == pc)
        dist = z3.If(pr >= qr, pr - qr, qr - pr) + z3.If(pc >= qc, pc - qc, qc - pc)
        s.add(z3.Or(same, swap), dist > 2)

    return _prove("Locality: a colliding pair is within Manhattan distance 2 (integers)", build)


def prove_pairwise_theorem1(agents: int) -> ProofResult:
    """Pairwise Theorem 1 for ``agents`` agents: IGS of every pair's indicator and every
    F_i > t imply that no pair is unsafe. Negation: all of that and some U_ij."""

    def build(s: z3.Solver) -> None:
        f = [z3.Real(f"F_{i}") for i in range(agents)]
        t = z3.Real("t")
        s.add(t > 0, t < 1, *[z3.And(fi >= 0, fi <= 1) for fi in f])
        unsafe = []
        for i in range(agents):
            for j in range(i + 1, agents):
                u = z3.Bool(f"U_{i}_{j}")
                unsafe.append(u)
                indicator = z3.If(u, z3.RealVal(0), z3.RealVal(1))
                s.add(_real_min([f[i], f[j]]) <= indicator)
        s.add(*[fi > t for fi in f], z3.Or(*unsafe))

    return _prove(
        f"Pairwise Theorem 1: pair IGS => no unsafe pair in H_1 x ... x H_K, K={agents} (reals)",
        build,
    )


def prove_pair_mixing_igs() -> ProofResult:
    """min(F_i, F_j) satisfies IGS for the pair: never F_i > F_ij and F_j > F_ij."""

    def build(s: z3.Solver) -> None:
        fi, fj = z3.Reals("F_i F_j")
        m = _real_min([fi, fj])
        s.add(fi > m, fj > m)

    return _prove("Pair mixing min(F_i, F_j) satisfies IGS (reals)", build)


def run_local_proofs() -> list[ProofResult]:
    """Every statement of this module, in order."""
    return [
        prove_locality(),
        prove_pair_mixing_igs(),
        *[prove_pairwise_theorem1(k) for k in range(2, 9)],
    ]
