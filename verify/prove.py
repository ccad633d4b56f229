"""``shieldkit prove``: z3 proofs of the architecture's guarantees (Section 3.1 of the paper).

Every statement is checked by asking z3 for a counterexample: a statement *holds* when its
negation is unsatisfiable. One statement is the other way round on purpose: the naive
normalisation p / max(p) in IEEE float32 *has* a counterexample (every p_j = +0.0, the
softplus underflow below about -104, gives 0/0 = NaN and no allowed action), and the proof
reports that z3 finds it.

What is proved, and in which arithmetic:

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
  log space: F_k = exp(l_k - max_j l_j) with l_k = log POSACT(x_k) (``log_posact``, finite for
  every finite input). The n-ary claim "some F_k > t and every F_k is in [0, 1]" times out in
  float32 beyond A = 3, so it is split into two-variable lemmas:
  (M) fpMax(a, b) is a or b and >= both (so the left fold max_j l_j is some l_j and >= all,
  by induction on A); (Z) fl(a - a) = +0.0 for finite a; (N) fl(b - a) <= 0 for finite
  b <= a; and the facts (E) about exp, which z3 cannot model and which are *assumed* (and
  tested against torch.exp in tests/verify/test_prove.py): exp(+-0) = 1 exactly and
  0 <= exp(x) <= 1 for x <= 0. A linear query checks that (M), (Z), (N), (E) imply the claim
  for A = 2..10, and the formula is also checked end to end in float32 for A = 2.

NaN semantics: z3's ``fpMax`` is IEEE maxNum (fpMax(NaN, x) = x), ``torch.amax`` propagates
NaN. The proofs assume finite inputs (the implementation saturates +-inf to the largest finite
float32 first), where the two agree.

The test ``tests/verify/test_prove.py`` ties the proof to the implementation: it evaluates
:func:`log_space_differences` (the exact z3 term proved here) on ``log_posact`` of concrete
float32 logits, applies ``torch.exp``, and compares bit for bit with ``normalized_safety``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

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
    """``proved``, ``counterexample found`` (expected), or why it failed."""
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


def log_space_differences(log_p: Sequence[z3.FPRef]) -> list[z3.FPRef]:
    """The implemented normalisation before its exp: d_k = fl(l_k - max_j l_j), in float32.

    ``log_p`` are l_k = log POSACT(x_k) (``shieldkit.shield.log_posact``); the implementation
    returns F_k = exp(d_k) (``shieldkit.shield.normalized_safety``).
    """
    m = _fp_max_fold(log_p)
    return [z3.fpSub(_RNE, lk, m) for lk in log_p]


def evaluate_log_space_differences(log_p: np.ndarray) -> np.ndarray:
    """Evaluate :func:`log_space_differences` with z3 on concrete float32 values.

    ``log_p`` float32 [A] -> float32 [A]. The test that ties this proof to the implementation
    applies ``torch.exp`` to the result and compares it bit for bit with ``normalized_safety``.
    """
    terms = log_space_differences([_fp(float(v)) for v in np.asarray(log_p, np.float32)])
    values = []
    for term in terms:
        simplified = z3.simplify(term)
        if not isinstance(simplified, z3.FPNumRef):
            raise TypeError(f"z3 did not reduce {term} to a constant")
        values.append(_fp_to_float(simplified))
    return np.asarray(values, dtype=np.float32)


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


def lemma_max_selects_argument() -> ProofResult:
    """(M) For finite float32 a, b: fpMax(a, b) is a or b (bit for bit), and >= both."""

    def build(s: z3.Solver) -> None:
        a, b = z3.FP("a", _F32), z3.FP("b", _F32)
        m = z3.fpMax(a, b)
        s.add(_finite(a), _finite(b))
        s.add(z3.Not(z3.And(z3.Or(m == a, m == b), z3.fpGEQ(m, a), z3.fpGEQ(m, b))))

    return _prove("float32 (M): max(a, b) is a or b and >= both, finite a, b", build)


def lemma_self_difference() -> ProofResult:
    """(Z) fl(a - a) = +0.0 for every finite float32 a (round to nearest even)."""

    def build(s: z3.Solver) -> None:
        a = z3.FP("a", _F32)
        d = z3.fpSub(_RNE, a, a)
        s.add(_finite(a), z3.Not(z3.And(z3.fpIsZero(d), z3.Not(z3.fpIsNegative(d)))))

    return _prove("float32 (Z): a - a == +0.0 for finite a", build)


def lemma_difference_nonpositive() -> ProofResult:
    """(N) fl(b - a) <= 0 (so not NaN) for finite float32 b <= a."""

    def build(s: z3.Solver) -> None:
        a, b = z3.FP("a", _F32), z3.FP("b", _F32)
        s.add(_finite(a), _finite(b), z3.fpLEQ(b, a))
        s.add(z3.Not(z3.fpLEQ(z3.fpSub(_RNE, b, a), _fp(0.0))))

    return _prove("float32 (N): b - a <= 0 for finite b <= a", build)


def prove_lemma_composition(actions: int) -> ProofResult:
    """The n-ary claim follows from (M), (Z), (N) and the exp facts (E), for ``actions``.

    Checked over the values of the float32 quantities (an ordered field abstracts the float
    order on finite values, and each fact is a fresh variable so no congruence is assumed):
    l_k finite; the fold m_1 = l_0, m_k in {m_{k-1}, l_k} and >= both (M); d_k = 0 when
    l_k = m (Z); d_k <= 0 when l_k <= m (N); e_k = exp(d_k) with e_k = 1 when d_k = 0 and
    0 <= e_k <= 1 when d_k <= 0 (E). Claim: every t in (0, 1) has some e_k > t, and every
    e_k is in [0, 1].
    """

    def build(s: z3.Solver) -> None:
        lv = [z3.Real(f"l_{k}") for k in range(actions)]
        m = lv[0]
        for k in range(1, actions):
            nxt = z3.Real(f"m_{k}")
            s.add(z3.Or(nxt == m, nxt == lv[k]), nxt >= m, nxt >= lv[k])
            m = nxt
        t = z3.Real("t")
        s.add(t > 0, t < 1)
        e = []
        for k in range(actions):
            d, ek = z3.Real(f"d_{k}"), z3.Real(f"e_{k}")
            s.add(z3.Implies(lv[k] == m, d == 0), z3.Implies(lv[k] <= m, d <= 0))
            s.add(z3.Implies(d == 0, ek == 1), z3.Implies(d <= 0, z3.And(ek >= 0, ek <= 1)))
            e.append(ek)
        s.add(z3.Not(z3.And(z3.Or(*[ek > t for ek in e]), *[z3.And(ek >= 0, ek <= 1) for ek in e])))

    return _prove(f"float32: (M),(Z),(N),(E) => exp(l - max l) keeps (2), A={actions}", build)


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
    return ProofResult(statement, True, "counterexample found", seconds, shown)


def prove_log_space_normalisation(actions: int, threshold: float = THRESHOLD) -> ProofResult:
    """The implemented formula end to end in float32, for small A (A = 3 takes ~30 s).

    l_k any finite float32, F_k = EXP(fl(l_k - max_j l_j)) with EXP uninterpreted but for (E):
    EXP(+-0) = 1 and 0 <= EXP(x) <= 1 for x <= 0. Claim: some F_k > t and every F_k in [0, 1].
    """
    exp = z3.Function("EXP", _F32, _F32)

    def build(s: z3.Solver) -> None:
        lv = [z3.FP(f"l_{k}", _F32) for k in range(actions)]
        d = log_space_differences(lv)
        s.add(*[_finite(lk) for lk in lv])
        for dk in d:
            s.add(z3.Implies(z3.fpIsZero(dk), exp(dk) == _fp(1.0)))
            bounded = z3.And(z3.fpGEQ(exp(dk), _fp(0.0)), z3.fpLEQ(exp(dk), _fp(1.0)))
            s.add(z3.Implies(z3.And(z3.Not(z3.fpIsNaN(dk)), z3.fpLEQ(dk, _fp(0.0))), bounded))
        f = [exp(dk) for dk in d]
        in_range = z3.And(*[z3.And(z3.fpGEQ(fk, _fp(0.0)), z3.fpLEQ(fk, _fp(1.0))) for fk in f])
        s.add(z3.Or(_no_action_allowed(f, threshold), z3.Not(in_range)))

    return _prove(f"float32: exp(l - max l) keeps constraint (2) end to end, A={actions}", build)


def run_all_proofs(
    naive_actions: int = 5, direct_actions: Sequence[int] = (2,)
) -> list[ProofResult]:
    """Every statement of ``shieldkit prove``, in table order.

    ``naive_actions`` sizes the naive counterexample query (A = 5: a few seconds);
    ``direct_actions`` the end-to-end float32 checks of the implemented formula (A = 2: a few
    seconds, A = 3: about 30 s, A = 5 does not finish in minutes, hence the lemma split).
    """
    results = [prove_theorem2(k) for k in range(1, 9)]
    results += [prove_theorem1(k) for k in range(1, 9)]
    results += [prove_normalisation_reals(a) for a in range(2, 11)]
    results += [
        naive_normalisation_counterexample(naive_actions),
        lemma_max_selects_argument(),
        lemma_self_difference(),
        lemma_difference_nonpositive(),
    ]
    results += [prove_lemma_composition(a) for a in range(2, 11)]
    results += [prove_log_space_normalisation(a) for a in direct_actions]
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
        Path(args.json).write_text(json.dumps([asdict(r) for r in results], indent=2) + "\n")
    return 0 if all(r.holds for r in results) else 1
