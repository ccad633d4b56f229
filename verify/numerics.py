"""Rigorous bounds on the float32 evaluation error of a shield's safety values F_i(s, a_i).

A decision a_i in H_i(s) is F_i(s, a_i) > t. The verifier checks the values of *one* float32
evaluation; another evaluation (another BLAS, batch size, thread count or device) sums the
dot products in another order and may round differently. ``safety_error_bound`` gives, for
every (state, agent, action), a number beta such that *every* IEEE binary32 evaluation of the
shield's networks, with any summation order and with or without fused multiply-adds, lies
within beta of the verified value. A decision is robust when |F_i - t| > beta at its entry: no
such evaluation can put it on the other side of t (``verify.streaming.classify_chunk`` counts
the entries where it is not).

The bound is propagated step by step, one function per step, in float64 on the absolute
weights and the float64 reference activations, for all states of a batch at once:

1. ``linear_layer_error``: y = W^T h + b in floating point. Higham, *Accuracy and Stability of
   Numerical Algorithms* (2nd ed.), eq. (3.4)-(3.5): a dot product of n terms computed in any
   order satisfies |fl(x^T y) - x^T y| <= gamma_n |x|^T |y|, gamma_n = n u / (1 - n u), with
   u = 2^-24 for binary32 (an FMA only removes roundings). The bias is the (n+1)-th term, so
   |fl(W^T h_hat + b) - (W^T h_hat + b)| <= gamma_{n+1} (|W|^T |h_hat| + |b|); the error
   e_{l-1} of the layer's input adds |W|^T e_{l-1}. A term (n + 1) 2^-126 covers underflow
   (and flush-to-zero) of the n + 1 operations, which Higham's model excludes.
2. ``relu_error``: ReLU is 1-Lipschitz and 0 below 0, so |relu(z_hat) - relu(z)| <=
   min(e, relu(z_ref + e)): a unit that is off in every evaluation carries no error on.
3. ``log_posact_error``: l(x) = log(softplus(x)) (x itself below -20, as
   ``shieldkit.shield.log_posact``). Its derivative sigma(x) / softplus(x) lies in (0, 1] and
   decreases in x (its sign is that of log(1 + e^x) - e^x < 0), so over an interval
   [lo, hi] it is at most its value at lo (1 on the linear piece, 1/x on torch's softplus
   piece x > 20). The jumps of the pieces at -20 and 20 (below 2e-9) are added where an
   interval straddles them. The float32 exp, log1p and log are taken to be accurate to
   ``ELEMENTARY_ULPS`` units in the last place (glibc, SLEEF's u10 functions that torch uses
   on CPU and CUDA's expf/logf/log1pf document 1-2).
4. ``normalization_error``: F_i = exp(min(l_i - l_max, 0)). The computed l_max is within
   max_a E_a of the exact one (E_a: the error of step 3 at action a; the argmax of the computed
   logits may be another action, but l is increasing), the subtraction adds u |d|, and exp is
   monotone with derivative exp(d) <= S = exp(min(0, d_ref + Delta)): |F_hat - F| <= S Delta
   plus the rounding of exp, ``ELEMENTARY_ULPS`` ulp of S.

Steps 1-4 bound |F_hat - F| for one evaluation F_hat against the exact F; the verified values
are one such evaluation, so any other is within twice that of them: ``safety_error_bound``
returns the doubled bound. The reference activations are computed in float64, whose own error
(at most 2^-28 of the float32 bound, by the same recursion with u = 2^-53) and the rounding of
the bound's own float64 sums are covered by the factor ``SLACK`` at every step.

The exception table of a repaired shield (``shieldkit.exception_table``) and a table shield decide
without floating point: their entries get 0. The bound assumes IEEE binary32 arithmetic with
round-to-nearest: not TF32 or bfloat16 matmuls (``torch.backends.cuda.matmul.allow_tf32``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

U32 = 2.0**-24
"""Unit roundoff of IEEE binary32 (round to nearest)."""

ULP32 = 2.0**-23
"""One unit in the last place of a binary32 number, relative to the number (at most)."""

ELEMENTARY_ULPS = 4.0
"""Assumed accuracy of the float32 exp, log1p and log, in ulps (libraries document 1-2)."""

TINY32 = 2.0**-126
"""Smallest normal binary32: the absolute error of an operation that underflows or flushes."""

SLACK = 1.0 + 2.0**-20
"""Factor on every step's bound for the float64 reference's own error and the bound's own
float64 roundings (both below 1e-8 relative for layers of fewer than 10^6 inputs)."""

LINEAR_BELOW = -20.0
"""``shieldkit.shield.log_posact`` returns x itself below this logit."""

SOFTPLUS_LINEAR_ABOVE = 20.0
"""torch's softplus returns x itself above this (its default threshold)."""

PIECE_JUMP = 2e-9
"""Bound on the jumps of log(softplus(x)) as computed, at -20 (about 1.03e-9) and at 20
(about 1.03e-10)."""

MODEL = (
    "IEEE binary32, any summation order: Higham (3.4)-(3.5) dot-product bound per layer, "
    f"ReLU 1-Lipschitz, softplus normalisation; exp/log/log1p within {ELEMENTARY_ULPS:g} ulp"
)
"""One line on what ``float_error_bound`` assumes (recorded in results and certificates)."""


def gamma(n: Any) -> Any:
    """gamma_n = n u / (1 - n u) for binary32 (Higham, Lemma 3.1); ``n`` an int or an array."""
    nu = n * U32
    if np.any(np.asarray(nu) >= 1.0):
        raise ValueError("gamma_n is undefined in binary32 for n u >= 1")
    return nu / (1.0 - nu)


def linear_layer_error(
    weight_abs: Any, bias_abs: Any, magnitude: Any, error_in: Any | None, terms: int
) -> Any:
    """Bound on |fl(W^T h_hat + b) - (W^T h + b)| for a grouped linear layer.

    ``weight_abs`` |W| float64 ``[K, n, m]``, ``bias_abs`` |b| ``[K, m]``, ``magnitude``
    ``[K, B, n]`` (an upper bound on |h_hat|, the input of any evaluation), ``error_in``
    ``[K, B, n]`` (a bound on |h_hat - h|; None: the input is exact; overwritten),
    ``terms``: at most how many inputs of a row are not 0 -> ``[K, B, m]``. Higham eq.
    (3.4)-(3.5) with the bias as one more summand: gamma_{terms+1} (|W|^T |h_hat| + |b|) +
    |W|^T e_in, plus (n + 1) 2^-126 for underflow. An input that is exactly 0 (a one-hot's
    zeros) gives the product 0 and an exact addition (also in an FMA), so it adds no rounding
    in any summation order: only the ``terms`` others count.
    """
    import torch

    g = float(gamma(terms + 1))
    scaled = magnitude * g if error_in is None else error_in.add_(magnitude, alpha=g)
    beta = (g * bias_abs + (weight_abs.shape[1] + 1) * TINY32).unsqueeze(1)
    return torch.baddbmm(beta, scaled, weight_abs * SLACK)


def relu_error(pre_ref: Any, pre_error: Any) -> tuple[Any, Any]:
    """Through ReLU: ``(magnitude, error)`` of relu(z_hat), from the float64 reference
    pre-activation ``pre_ref`` and the bound ``pre_error`` on |z_hat - z| (both ``[K, B, m]``;
    ``pre_error`` is reused for the result).

    Every evaluation's relu(z_hat) lies in [0, relu(z_ref + e)] (the magnitude), and ReLU is
    1-Lipschitz and constant below 0, so |relu(z_hat) - relu(z)| <= min(e, that magnitude).
    """
    import torch

    magnitude = torch.add(pre_ref, pre_error).relu_()
    return magnitude, torch.minimum(pre_error, magnitude, out=pre_error)


def network_error(layers: Any, obs: np.ndarray) -> tuple[Any, Any]:
    """The float64 reference logits of a GroupedMLP and the bound on any float32 evaluation's
    distance to the exact logits: ``layers`` (``GroupedMLP.layers``), ``obs`` ``[B, K, in]``
    (exact in binary32: 0/1 one-hots) -> ``(logits [B, K, A], error [B, K, A])`` float64."""
    import torch

    h = torch.from_numpy(np.ascontiguousarray(np.swapaxes(obs, 0, 1), dtype=np.float64))
    magnitude, error = h.abs(), None
    terms = int(np.count_nonzero(obs, axis=-1).max(initial=0))
    last = len(layers) - 1
    for i, layer in enumerate(layers):
        w = layer.weight.detach().to("cpu", torch.float64)
        b = layer.bias.detach().to("cpu", torch.float64)
        pre = torch.baddbmm(b.unsqueeze(1), h, w)
        error = linear_layer_error(w.abs(), b.abs(), magnitude, error, terms)
        terms = int(w.shape[2])
        if i < last:
            magnitude, error = relu_error(pre, error)
            h = pre.relu_()
        else:
            h = pre
    assert error is not None
    return h.transpose(0, 1), error.transpose(0, 1)


def log_posact_error(logits: Any, error: Any) -> tuple[Any, Any]:
    """``(l_ref, E)``: the float64 reference l(x) = log_posact(x) of the logits ``logits`` and
    a bound E on |l_hat(x_hat) - l(x)|, for logits x_hat within ``error`` of the exact x (all
    ``[..., A]``): the exact function's change (its derivative bound at the interval's low
    end, and the pieces' jumps) plus the float32 rounding of softplus and log (step 3 of the
    module docstring; none on the linear piece, where l_hat(x) = x)."""
    import torch
    from torch.nn import functional as F_nn

    from shieldkit.shield import log_posact

    reach = error * SLACK
    lo, hi = logits - reach, logits + reach
    mid = torch.clamp(lo, LINEAR_BELOW, SOFTPLUS_LINEAR_ABOVE)
    slope = torch.sigmoid(mid) / F_nn.softplus(mid)
    slope = torch.where(lo < LINEAR_BELOW, torch.ones_like(lo), slope)
    slope = torch.where(lo > SOFTPLUS_LINEAR_ABOVE, 1.0 / lo.clamp(min=1.0), slope)
    straddles = ((lo < LINEAR_BELOW) & (hi >= LINEAR_BELOW)) | (
        (lo <= SOFTPLUS_LINEAR_ABOVE) & (hi > SOFTPLUS_LINEAR_ABOVE)
    )
    moved = slope * SLACK * error + torch.where(straddles, PIECE_JUMP, 0.0)
    ell = log_posact(logits)
    cu = ELEMENTARY_ULPS * ULP32
    rounding = cu * (2.03 + 1.0001 * (ell.abs() + moved))
    rounding = torch.where(hi < LINEAR_BELOW, torch.zeros_like(rounding), rounding)
    return ell, (moved + rounding) * SLACK


def normalization_error(ell: Any, ell_error: Any) -> Any:
    """Bound on |F_hat - F| for F_i = exp(min(l_i - l_max, 0)) (``normalized_safety``), from
    the reference l ``ell`` and its error bound ``ell_error`` (both ``[..., A]``; step 4)."""
    import torch

    top = ell_error.amax(dim=-1, keepdim=True)
    d = ell - ell.amax(dim=-1, keepdim=True)
    delta = (ell_error + top) * (1.0 + U32) + U32 * d.abs()
    ceiling = torch.exp(torch.clamp(d + delta * SLACK, max=0.0))
    cu = ELEMENTARY_ULPS * ULP32
    return (ceiling * delta + cu * ceiling + TINY32) * SLACK


def learned_error_bound(shield: Any, obs: np.ndarray) -> np.ndarray:
    """The bound (module docstring) for a ``LearnedShield``'s F_i on ``obs`` ``[B, K, in]``:
    float64 ``[B, K, A]``, twice the distance bound of one evaluation to the exact values."""
    import torch

    with torch.inference_mode():
        logits, error = network_error(shield.individual.layers, obs)
        ell, ell_error = log_posact_error(logits, error)
        bound = 2.0 * normalization_error(ell, ell_error)
    out: np.ndarray = bound.numpy()
    return out


def safety_error_bound(shield: Any, obs: np.ndarray) -> np.ndarray | None:
    """float64 ``[B, K, A]``: how far any IEEE binary32 evaluation of ``shield``'s F_i on the
    observations ``obs`` ``[B, K, in]`` can lie from the values ``shield.safety(obs)`` gives
    here (module docstring). 0 where the shield decides exactly: a table shield, the states of
    an exception table. None for a shield type whose arithmetic is not modelled."""
    from shieldkit.exception_table import ExceptionShield
    from shieldkit.shield import LearnedShield
    from shieldkit.table import TableShield

    obs = np.asarray(obs)
    shape = (obs.shape[0], shield.meta.agents, shield.meta.num_actions)
    own = getattr(shield, "float_error_bound", None)
    if callable(own):  # a wrapper that knows what it wraps (certificate.StatedShield)
        bound: np.ndarray | None = own(obs)
        return bound
    if isinstance(shield, TableShield):
        return np.zeros(shape)
    if isinstance(shield, ExceptionShield):
        base = safety_error_bound(shield.base, obs)
        if base is None:
            return None
        rows, _ = shield.match(obs)
        base[rows] = 0.0
        return base
    if isinstance(shield, LearnedShield):
        return learned_error_bound(shield, obs)
    return None


@dataclass(frozen=True)
class Entry:
    """One (state, agent, action) of a check, where an extreme of the numerics is attained."""

    positions: tuple[tuple[int, int], ...]
    """The state."""
    agent: int
    """Agent i."""
    action: int
    """Action a_i."""
    safety: float
    """F_i(s, a_i) as verified."""
    bound: float
    """The float error bound at this entry."""

    def to_json(self) -> dict[str, Any]:
        """JSON form."""
        return {
            "positions": [list(p) for p in self.positions],
            "agent": self.agent,
            "action": self.action,
            "safety": self.safety,
            "bound": self.bound,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Entry:
        """Inverse of ``to_json``."""
        return cls(
            tuple((int(r), int(c)) for r, c in data["positions"]),
            int(data["agent"]),
            int(data["action"]),
            float(data["safety"]),
            float(data["bound"]),
        )


@dataclass(frozen=True)
class Numerics:
    """How far the checked decisions are from flipping under float32 rounding."""

    modelled: bool
    """Whether the shield's arithmetic is modelled (False: a shield type ``safety_error_bound``
    does not know; its bound is taken as 0 and said so)."""
    float_error_bound: float
    """Largest bound over every checked entry (0 where every entry decides exactly)."""
    min_slack: float | None
    """Smallest |F_i - t| - bound_i over every checked entry (None: no entries)."""
    within_error: int
    """Entries with |F_i - t| <= bound_i and bound_i > 0: decisions that some float32
    evaluation may flip."""
    margin_at: Entry | None = None
    """An entry of the smallest |F_i - t| (the margin)."""
    bound_at: Entry | None = None
    """An entry of the largest bound."""
    slack_at: Entry | None = None
    """An entry of the smallest |F_i - t| - bound_i."""

    @property
    def holds(self) -> bool:
        """Every checked decision is farther from t than its float error bound."""
        return self.within_error == 0

    def to_json(self) -> dict[str, Any]:
        """The ``numerics`` object of the verification JSON."""

        def entry(e: Entry | None) -> dict[str, Any] | None:
            return None if e is None else e.to_json()

        return {
            "holds": self.holds,
            "model": MODEL if self.modelled else "not modelled (bound taken as 0)",
            "float_error_bound": self.float_error_bound,
            "min_slack": self.min_slack,
            "within_error": self.within_error,
            "margin_at": entry(self.margin_at),
            "bound_at": entry(self.bound_at),
            "slack_at": entry(self.slack_at),
        }


@dataclass(frozen=True)
class ChunkNumerics:
    """The numerics of one chunk of entries, to be reduced over chunks (``reduce_numerics``)."""

    modelled: bool
    """As ``Numerics.modelled``."""
    max_bound: float
    """Largest bound in the chunk (0 without entries)."""
    within_error: int
    """Entries with |F - t| <= bound and bound > 0."""
    margin: tuple[float, int, int, int, float, float] | None
    """(|F - t|, state row, agent, action, F, bound) of the chunk's smallest |F - t|."""
    bound: tuple[float, int, int, int, float, float] | None
    """The same tuple, with the bound first, of its largest bound."""
    slack: tuple[float, int, int, int, float, float] | None
    """The same tuple, with |F - t| - bound first, of its smallest slack."""

    def to_json(self) -> dict[str, Any]:
        """JSON form (a work directory's chunk file)."""
        return {
            "modelled": self.modelled,
            "max_bound": self.max_bound,
            "within_error": self.within_error,
            "margin": None if self.margin is None else list(self.margin),
            "bound": None if self.bound is None else list(self.bound),
            "slack": None if self.slack is None else list(self.slack),
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ChunkNumerics:
        """Inverse of ``to_json``."""

        def row(v: Any) -> tuple[float, int, int, int, float, float] | None:
            if v is None:
                return None
            return (float(v[0]), int(v[1]), int(v[2]), int(v[3]), float(v[4]), float(v[5]))

        return cls(
            bool(data["modelled"]),
            float(data["max_bound"]),
            int(data["within_error"]),
            row(data["margin"]),
            row(data["bound"]),
            row(data["slack"]),
        )


def chunk_numerics(
    safety: np.ndarray, bound: np.ndarray | None, threshold: float, lo: int = 0
) -> ChunkNumerics:
    """The numerics of ``safety`` float ``[n, K, A]`` with its bound (same shape; None: not
    modelled, taken as 0) at threshold t; state rows are numbered from ``lo``."""
    modelled = bound is not None
    gap = np.abs(safety.astype(np.float64) - threshold)
    b = np.zeros_like(gap) if bound is None else np.asarray(bound, dtype=np.float64)
    if not gap.size:
        return ChunkNumerics(modelled, 0.0, 0, None, None, None)
    slack = gap - b

    def at(values: np.ndarray, pick: Any) -> tuple[float, int, int, int, float, float]:
        n, i, a = np.unravel_index(int(pick(values)), values.shape)
        return (
            float(values[n, i, a]),
            int(n) + lo,
            int(i),
            int(a),
            float(safety[n, i, a]),
            float(b[n, i, a]),
        )

    return ChunkNumerics(
        modelled=modelled,
        max_bound=float(b.max()),
        # An entry with bound 0 decides exactly (a table), also at F = t.
        within_error=int(((slack <= 0) & (b > 0)).sum()),
        margin=at(gap, np.argmin),
        bound=at(b, np.argmax),
        slack=at(slack, np.argmin),
    )


def reduce_numerics(chunks: list[ChunkNumerics], positions: Any) -> Numerics:
    """The ``Numerics`` of a whole check from its chunks' (in any order); ``positions`` maps
    an array of state rows to their positions ``[m, K, 2]``."""

    def entry(row: tuple[float, int, int, int, float, float] | None) -> Entry | None:
        if row is None:
            return None
        pos = np.asarray(positions(np.array([row[1]], dtype=np.int64)))[0]
        return Entry(tuple((int(r), int(c)) for r, c in pos), row[2], row[3], row[4], row[5])

    def best(rows: list[Any], largest: bool = False) -> Any:
        rows = [r for r in rows if r is not None]
        if not rows:
            return None
        return max(rows, key=lambda r: r[0]) if largest else min(rows, key=lambda r: r[0])

    slack = best([c.slack for c in chunks])
    return Numerics(
        modelled=all(c.modelled for c in chunks),
        float_error_bound=max((c.max_bound for c in chunks), default=0.0),
        min_slack=None if slack is None else slack[0],
        within_error=sum(c.within_error for c in chunks),
        margin_at=entry(best([c.margin for c in chunks])),
        bound_at=entry(best([c.bound for c in chunks], largest=True)),
        slack_at=entry(slack),
    )
