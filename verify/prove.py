"""``shieldkit prove``: z3 proofs of the architecture's guarantees (Section 3.1 of the paper).

Every statement is checked by asking z3 for a counterexample: a statement *holds* when its
negation is unsatisfiable. One statement is the other way round on purpose: the naive
normalisation p / max(p) in IEEE float32 *has* a counterexample (every p_j = +0.0, the
softplus underflow below about -104, gives 0/0 = NaN and no allowed action), and the proof
reports that z3 finds it.

What is proved, and in which arithmetic:

- The fleet trainer's guarantees (``shieldkit.fleet_mappo``; docs/design.md, "Shielded MAPPO
  at fleet scale"): locality (integers), the pair mixing min(F_i, F_j) is IGS, and pairwise
  Theorem 1 (reals, K = 2..8); see ``prove_locality``.

- Theorem 2 (the mixing F = max(D, min_i F_i) satisfies IGS), over the reals, K = 1..8.
- Theorem 1 (IGS of the safety indicator implies constraint (1)), over the reals, K = 1..8,
  for one state and one joint action (the constraint is pointwise in (s, a)).
- Constraint (2) of the normalisation F_i(a) = p_a / max_a' p_a' with p > 0 over the reals,
  A = 2..10, written linearly ("m equals some p_j and m >= every p_k", and "p_k > t * m"
  instead of a symbolic division, which z3 handles far worse).
- IEEE float32 (z3's floating-point theory). The naive formula p / max(p), with POSACT
  (softplus) abstracted as any function onto the finite non-negative floats (+0.0 included;
  z3 has no logarithm), has a counterexample: every p_k = +0.0 gives 0/0 = NaN.
  The implementation (``shieldkit.shield.normalized_safety``) computes the same function in
  log space: F_k = exp(min(l_k - l_top, 0)) with l_k = log POSACT(x_k) (``log_posact``,
  finite for every finite input) and ``top`` the index of the largest logit. The n-ary claim
  "some F_k > t and every F_k is in [0, 1]" is slow in float32 beyond A = 2 or 3, so it is
  split into lemmas on one or two floats: (Z) fl(a - a) = +0.0 for finite a;
  (D) fl(b - a) is not NaN for finite a, b; (C) min(d, 0) <= 0 for non-NaN d, and a zero
  when d is a zero; and the facts (E) about exp, which z3 cannot model and which are *assumed*
  (and tested against torch.exp in tests/verify/test_prove.py): exp(+-0) = 1 exactly and
  0 <= exp(x) <= 1 for x <= 0. A linear query checks that (Z), (D), (C), (E) imply the claim
  for A = 2..10 (with ``top`` any index), and the formula is also checked end to end in
  float32 for A = 2 and A = 5 (the gridworld's actions; A = 6 times out).

NaN semantics: z3's ``fpMax``/``fpMin`` are IEEE maxNum/minNum (fpMin(NaN, 0) = 0), torch's
``clamp`` and ``amax`` propagate NaN. The proofs assume finite logits (the implementation
saturates +-inf to the largest finite float32 first), where no NaN arises (lemma (D)) and the
two agree; fpMin(+0, -0) is unspecified, which is why (C) and (E) cover both zeros.

The test ``tests/verify/test_prove.py`` ties the proof to the implementation: it evaluates
:func:`clamped_log_space_differences` (the exact z3 term proved here) on ``log_posact`` of
concrete float32 logits and their argmax, applies ``torch.exp``, and compares bit for bit
with ``normalized_safety``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import z3

THRESHOLD = 0.5
"""The paper's threshold t, used where a statement needs a concrete one (Section 3.1)."""


@dataclass(frozen=True)
class ProofResult:
    """One row of the ``shieldkit prove`` table."""

    statement: str
    """What is claimed, in words."""
    holds: bool
    """Whether z3 confirmed the claim (unsat negation, or the expected counterexample)."""
    result: str
    """``proved``, ``holds: z3 found it`` (a statement that a counterexample exists, e.g. to
    the naive formula, holds when z3 finds one), or why it failed."""
    seconds: float
    """Wall-clock time of the z3 query (or queries)."""
    counterexample: str | None = None
    """A model, when z3 found one."""


def _check_unsat(solver: z3.Solver) -> tuple[z3.CheckSatResult, str | None]:
    """Run ``solver`` and return its answer and, when sat, the model as text."""
    answer = solver.check()
    model = str(solver.model()) if answer == z3.sat else None
    return answer, model


def _prove(
    statement: str, build: Callable[[z3.Solver], None], timeout_ms: int = 60_000
) -> ProofResult:
    """Assert the *negation* built by ``build`` and report ``proved`` when it is unsat."""
    solver = z3.Solver()
    solver.set("timeout", timeout_ms)
    start = time.perf_counter()
    build(solver)
    answer, model = _check_unsat(solver)
    seconds = time.perf_counter() - start
    if answer == z3.unsat:
        return ProofResult(statement, True, "proved", seconds)
    if answer == z3.sat:
        return ProofResult(statement, False, "FAILED: counterexample", seconds, model)
    return ProofResult(statement, False, f"FAILED: {solver.reason_unknown()}", seconds)


def _real_min(xs: Sequence[z3.ArithRef]) -> z3.ArithRef:
    """min over the reals as a left fold of If (what z3 sees of ``torch.amin``)."""
    out = xs[0]
    for x in xs[1:]:
        out = z3.If(x < out, x, out)
    return out


def _real_max(a: z3.ArithRef, b: z3.ArithRef) -> z3.ArithRef:
    """max over the reals."""
    return z3.If(a > b, a, b)


def mixing_term(d: z3.ArithRef, f: Sequence[z3.ArithRef]) -> z3.ArithRef:
    """Section 3.1.1 mixing: F(s, a) = max(D(s, a), min_i F_i(s, a_i)), over the reals."""
    return _real_max(d, _real_min(f))


def prove_theorem2(agents: int) -> ProofResult:
    """Theorem 2: the mixing satisfies IGS (Definition 6) for ``agents`` agents, over the reals.

    Negation: some D, F_1..F_K with F_i > F for every i.
    """

    def build(s: z3.Solver) -> None:
        f = [z3.Real(f"F_{i}") for i in range(agents)]
        mixed = mixing_term(z3.Real("D"), f)
        s.add(*[fi > mixed for fi in f])

    return _prove(f"Theorem 2: max(D, min F_i) satisfies IGS, K={agents} (reals)", build)


def prove_theorem1(agents: int) -> ProofResult:
    """Theorem 1: IGS of the safety indicator implies constraint (1), K agents, reals.

    For one state and joint action: F_i in [0, 1], t in (0, 1), U unsafe flag, indicator
    F~ = 0 if U else 1, IGS says some F_i <= F~. Negation: IGS, every F_i > t, and U.
    """

    def build(s: z3.Solver) -> None:
        f = [z3.Real(f"F_{i}") for i in range(agents)]
        t = z3.Real("t")
        unsafe = z3.Bool("U")
        indicator = z3.If(unsafe, z3.RealVal(0), z3.RealVal(1))
        s.add(t > 0, t < 1, *[z3.And(fi >= 0, fi <= 1) for fi in f])
        s.add(z3.Or(*[fi <= indicator for fi in f]))
        s.add(*[fi > t for fi in f], unsafe)

    return _prove(f"Theorem 1: IGS of indicator => constraint (1), K={agents} (reals)", build)


def prove_normalisation_reals(actions: int) -> ProofResult:
    """Constraint (2) of Section 3.1.2 over the reals, written linearly, for ``actions`` actions.

    p_k = POSACT(F*_k) > 0, m = max_k p_k ("m equals some p_j and m >= every p_k"),
    F_k = p_k / m. Claim: for every t in (0, 1) some F_k > t, i.e. some p_k > t * m (m > 0).
    Negation: every p_k <= t * m.
    """

    def build(s: z3.Solver) -> None:
        p = [z3.Real(f"p_{k}") for k in range(actions)]
        m, t = z3.Real("m"), z3.Real("t")
        s.add(*[pk > 0 for pk in p], z3.Or(*[m == pk for pk in p]), *[m >= pk for pk in p])
        s.add(t > 0, t < 1, *[pk <= t * m for pk in p])

    return _prove(f"Constraint (2): p/max(p) has an action > t, A={actions} (reals)", build)


# --- IEEE float32 -------------------------------------------------------------------------

_F32 = z3.Float32()
_RNE = z3.RNE()


def _fp(value: float) -> z3.FPRef:
    """A float32 constant."""
    return z3.FPVal(value, _F32)


def _finite_nonnegative(x: z3.FPRef) -> z3.BoolRef:
    """What the proof assumes of POSACT's output: not NaN, not inf, sign bit positive."""
    return z3.And(z3.Not(z3.fpIsNaN(x)), z3.Not(z3.fpIsInf(x)), z3.Not(z3.fpIsNegative(x)))


def _fp_max_fold(xs: Sequence[z3.FPRef]) -> z3.FPRef:
    """max_j x_j as a left fold of fpMax."""
    out = xs[0]
    for x in xs[1:]:
        out = z3.fpMax(out, x)
    return out


def naive_normalisation_term(p: Sequence[z3.FPRef]) -> list[z3.FPRef]:
    """Section 3.1.2 as written, in float32: F_k = fl(p_k / max_j p_j) (no guard)."""
    m = _fp_max_fold(p)
    return [z3.fpDiv(_RNE, pk, m) for pk in p]


def _finite(x: z3.FPRef) -> z3.BoolRef:
    """Not NaN and not infinite."""
    return z3.And(z3.Not(z3.fpIsNaN(x)), z3.Not(z3.fpIsInf(x)))


def clamped_log_space_differences(
    log_p: Sequence[z3.FPRef], top: int | z3.ArithRef
) -> list[z3.FPRef]:
    """The implemented normalisation before its exp, in float32: c_k = min(fl(l_k - l_top), 0).

    ``log_p`` are l_k = log POSACT(x_k) (``shieldkit.shield.log_posact``), ``top`` the index of
    the largest logit (``torch.argmax``; symbolic in the proofs, so any index is covered).
    The implementation returns F_k = exp(c_k) (``shieldkit.shield.normalized_safety``).
    """
    if isinstance(top, int):
        m = log_p[top]
    else:
        m = log_p[-1]
        for j in range(len(log_p) - 2, -1, -1):
            m = z3.If(top == j, log_p[j], m)
    return [z3.fpMin(z3.fpSub(_RNE, lk, m), _fp(0.0)) for lk in log_p]


def evaluate_clamped_differences(log_p: np.ndarray, top: int) -> np.ndarray:
    """Evaluate :func:`clamped_log_space_differences` with z3 on concrete float32 values.

    ``log_p`` float32 [A], ``top`` the argmax of the logits -> float32 [A]. The test that ties
    this proof to the implementation applies ``torch.exp`` to the result and compares it bit
    for bit with ``normalized_safety``.
    """
    values = [_fp(float(v)) for v in np.asarray(log_p, np.float32)]
    out = []
    for term in clamped_log_space_differences(values, int(top)):
        simplified = z3.simplify(term)
        if not isinstance(simplified, z3.FPNumRef):
            raise TypeError(f"z3 did not reduce {term} to a constant")
        out.append(_fp_to_float(simplified))
    return np.asarray(out, dtype=np.float32)


def _fp_to_float(value: z3.FPNumRef) -> float:
    """A z3 float32 constant as a Python float (exact: float32 embeds in float64)."""
    if value.isNaN():
        return float("nan")
    if value.isInf():
        return float("-inf") if value.isNegative() else float("inf")
    if value.isZero():
        return -0.0 if value.isNegative() else 0.0
    bits = z3.simplify(z3.fpToIEEEBV(value)).as_long()
    return float(np.array([bits], dtype=np.uint32).view(np.float32)[0])


def lemma_self_difference() -> ProofResult:
    """(Z) fl(a - a) = +0.0 for every finite float32 a (round to nearest even)."""

    def build(s: z3.Solver) -> None:
        a = z3.FP("a", _F32)
        d = z3.fpSub(_RNE, a, a)
        s.add(_finite(a), z3.Not(z3.And(z3.fpIsZero(d), z3.Not(z3.fpIsNegative(d)))))

    return _prove("float32 (Z): a - a == +0.0 for finite a", build)


def lemma_difference_not_nan() -> ProofResult:
    """(D) fl(b - a) is not NaN for finite float32 a, b (it may round to +-inf)."""

    def build(s: z3.Solver) -> None:
        a, b = z3.FP("a", _F32), z3.FP("b", _F32)
        s.add(_finite(a), _finite(b), z3.fpIsNaN(z3.fpSub(_RNE, b, a)))

    return _prove("float32 (D): b - a is not NaN for finite a, b", build)


def lemma_clamp_nonpositive() -> ProofResult:
    """(C) For non-NaN float32 d: min(d, 0) <= 0, and min(d, 0) is a zero when d is a zero."""

    def build(s: z3.Solver) -> None:
        d = z3.FP("d", _F32)
        c = z3.fpMin(d, _fp(0.0))
        s.add(z3.Not(z3.fpIsNaN(d)))
        holds = z3.And(z3.fpLEQ(c, _fp(0.0)), z3.Implies(z3.fpEQ(d, _fp(0.0)), z3.fpIsZero(c)))
        s.add(z3.Not(holds))

    return _prove("float32 (C): min(d, 0) <= 0, and a zero for d = 0", build)


def prove_lemma_composition(actions: int) -> ProofResult:
    """The n-ary claim follows from (Z), (D), (C) and the exp facts (E), for ``actions``.

    Checked over the values of the float32 quantities (an ordered field abstracts the float
    order on non-NaN values; every quantity is a fresh variable, so no congruence is assumed):
    l_k finite, ``top`` any index, m = l_top; d_top = 0 (Z); d_k not NaN (D), so
    c_k = min(d_k, 0) <= 0 and c_top = 0 (C); e_k = exp(c_k) with e_k = 1 when c_k = 0 and
    0 <= e_k <= 1 when c_k <= 0 (E). Claim: every t in (0, 1) has some e_k > t, and every
    e_k is in [0, 1].
    """

    def build(s: z3.Solver) -> None:
        top, t = z3.Int("top"), z3.Real("t")
        s.add(top >= 0, top < actions, t > 0, t < 1)
        e = []
        for k in range(actions):
            c, ek = z3.Real(f"c_{k}"), z3.Real(f"e_{k}")
            s.add(c <= 0, z3.Implies(top == k, c == 0))
            s.add(z3.Implies(c == 0, ek == 1), z3.Implies(c <= 0, z3.And(ek >= 0, ek <= 1)))
            e.append(ek)
        in_range = z3.And(*[z3.And(ek >= 0, ek <= 1) for ek in e])
        s.add(z3.Not(z3.And(z3.Or(*[ek > t for ek in e]), in_range)))

    return _prove(
        f"float32: (Z),(D),(C),(E) => exp(min(l - l_top, 0)) keeps (2), A={actions}", build
    )


def _no_action_allowed(f: Sequence[z3.FPRef], threshold: float) -> z3.BoolRef:
    """Every F_k fails ``F_k > t`` (a NaN fails every comparison, as in torch)."""
    return z3.And(*[z3.Not(z3.fpGT(fk, _fp(threshold))) for fk in f])


def naive_normalisation_counterexample(
    actions: int = 5, threshold: float = THRESHOLD
) -> ProofResult:
    """The naive F = p / max(p) in float32 *has* a counterexample to constraint (2).

    Holds when z3 finds POSACT outputs p >= +0.0 with no F_k > t (all +0.0: 0/0 = NaN).
    """
    statement = f"float32: naive p/max(p) has a counterexample to constraint (2), A={actions}"
    solver = z3.Solver()
    solver.set("timeout", 60_000)
    start = time.perf_counter()
    p = [z3.FP(f"p_{k}", _F32) for k in range(actions)]
    solver.add(*[_finite_nonnegative(pk) for pk in p])
    solver.add(_no_action_allowed(naive_normalisation_term(p), threshold))
    answer = solver.check()
    seconds = time.perf_counter() - start
    if answer != z3.sat:
        return ProofResult(
            statement, False, f"FAILED: expected a counterexample, got {answer}", seconds
        )
    model = solver.model()
    values = [_fp_to_float(model.eval(pk, model_completion=True)) for pk in p]
    shown = "p = [" + ", ".join(f"{v:+.1f}" if v == 0 else repr(v) for v in values) + "]"
    return ProofResult(statement, True, "holds: z3 found it", seconds, shown)


def prove_log_space_normalisation(actions: int, threshold: float = THRESHOLD) -> ProofResult:
    """The implemented formula end to end in float32, for small A (A = 6 times out).

    l_k any finite float32, ``top`` any index, F_k = EXP(min(fl(l_k - l_top), 0)) with EXP
    uninterpreted but for (E): EXP(+-0) = 1 and 0 <= EXP(x) <= 1 for x <= 0. Claim: some
    F_k > t and every F_k in [0, 1].
    """
    exp = z3.Function("EXP", _F32, _F32)

    def build(s: z3.Solver) -> None:
        lv = [z3.FP(f"l_{k}", _F32) for k in range(actions)]
        top = z3.Int("top")
        c = clamped_log_space_differences(lv, top)
        s.add(top >= 0, top < actions, *[_finite(lk) for lk in lv])
        for ck in c:
            s.add(z3.Implies(z3.fpIsZero(ck), exp(ck) == _fp(1.0)))
            bounded = z3.And(z3.fpGEQ(exp(ck), _fp(0.0)), z3.fpLEQ(exp(ck), _fp(1.0)))
            s.add(z3.Implies(z3.And(z3.Not(z3.fpIsNaN(ck)), z3.fpLEQ(ck, _fp(0.0))), bounded))
        f = [exp(ck) for ck in c]
        in_range = z3.And(*[z3.And(z3.fpGEQ(fk, _fp(0.0)), z3.fpLEQ(fk, _fp(1.0))) for fk in f])
        s.add(z3.Or(_no_action_allowed(f, threshold), z3.Not(in_range)))

    return _prove(f"float32: exp(min(l - l_top, 0)) keeps (2) end to end, A={actions}", build)


# -- the fleet trainer (shieldkit.fleet_mappo) --------------------------------------------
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


def run_all_proofs(
    naive_actions: int = 5, direct_actions: Sequence[int] = (2, 5)
) -> list[ProofResult]:
    """Every statement of ``shieldkit prove``, in table order.

    ``naive_actions`` sizes the naive counterexample query (A = 5: a few seconds);
    ``direct_actions`` the end-to-end float32 checks of the implemented formula (A = 5, the
    gridworld's actions; A = 6 times out, hence the lemmas: docs/measurements.md).
    """
    results = [prove_theorem2(k) for k in range(1, 9)]
    results += [prove_theorem1(k) for k in range(1, 9)]
    results += [prove_normalisation_reals(a) for a in range(2, 11)]
    results += [
        naive_normalisation_counterexample(naive_actions),
        lemma_self_difference(),
        lemma_difference_not_nan(),
        lemma_clamp_nonpositive(),
    ]
    results += [prove_lemma_composition(a) for a in range(2, 11)]
    results += [prove_log_space_normalisation(a) for a in direct_actions]
    results += [prove_locality(), prove_pair_mixing_igs()]
    results += [prove_pairwise_theorem1(k) for k in range(2, 9)]
    return results


def format_table(results: Sequence[ProofResult]) -> str:
    """The results as a plain-text table: statement, result, seconds."""
    width = max(len(r.statement) for r in results)
    lines = [f"{'statement':<{width}}  {'result':<22}  seconds", "-" * (width + 33)]
    for r in results:
        lines.append(f"{r.statement:<{width}}  {r.result:<22}  {r.seconds:7.3f}")
        if r.counterexample and r.holds:
            lines.append(f"{'':<{width}}    {r.counterexample}")
    held = sum(r.holds for r in results)
    lines.append(f"{held}/{len(results)} statements hold")
    return "\n".join(lines)


def run_prove_command(args: argparse.Namespace) -> int:
    """``shieldkit prove [--json FILE]``: print the table; exit 0 only if every statement holds."""
    results = run_all_proofs()
    print(format_table(results))
    if getattr(args, "json", None):
        from shieldkit.fileio import atomic_write_text

        atomic_write_text(args.json, json.dumps([asdict(r) for r in results], indent=2) + "\n")
    return 0 if all(r.holds for r in results) else 1
