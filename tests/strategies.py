"""Shared hypothesis strategies (float32 logits with extreme values, shield sizes, seeds).

Random tensors are never drawn inside a strategy: strategies draw seeds, and tests build
torch or numpy data from them, so hypothesis can shrink and replay every example.
"""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

AGENTS = st.integers(min_value=1, max_value=5)
"""K, as issue 3 asks: 1 to 5 agents."""

ACTIONS = st.integers(min_value=2, max_value=9)
"""A, as issue 3 asks: 2 to 9 actions per agent."""

SEEDS = st.integers(min_value=0, max_value=2**32 - 1)
"""Seeds for numpy / torch generators built inside a test."""

_SPECIAL: tuple[float, ...] = (
    0.0, -0.0, 1e4, -1e4, -104.0, -103.9, -104.1, -103.0, -105.0, -110.0, -88.0, -20.0, 20.0,
    -1e-30, 1e-30, float(np.finfo(np.float32).max), float(-np.finfo(np.float32).max),
    float(np.finfo(np.float32).tiny), 1.0, -1.0,
)  # fmt: skip
SPECIAL_LOGITS = tuple(float(np.float32(v)) for v in _SPECIAL)
"""Logits where the normalisation is fragile: softplus underflow near -104, huge magnitudes."""

FINITE_FLOAT32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
"""Any finite float32."""

LOGIT = st.one_of(
    st.sampled_from(SPECIAL_LOGITS),
    st.floats(min_value=-1e4, max_value=1e4, width=32),
    st.floats(min_value=-120.0, max_value=-90.0, width=32),
    FINITE_FLOAT32,
)
"""One float32 logit, biased towards the extreme and underflowing values."""


@st.composite
def logits_arrays(draw: st.DrawFn, max_batch: int = 4) -> np.ndarray:
    """float32 logits [B, K, A] with K in 1..5 and A in 2..9, every value finite."""
    b = draw(st.integers(min_value=1, max_value=max_batch))
    k = draw(AGENTS)
    a = draw(ACTIONS)
    return draw(arrays(np.float32, (b, k, a), elements=LOGIT))


@st.composite
def uniform_rows(draw: st.DrawFn) -> np.ndarray:
    """float32 logits [B, A] whose entries all share one drawn value (ties everywhere)."""
    b = draw(st.integers(min_value=1, max_value=3))
    a = draw(ACTIONS)
    value = draw(LOGIT)
    return np.full((b, a), value, np.float32)


@st.composite
def shield_sizes(draw: st.DrawFn) -> tuple[int, int, int]:
    """(K, A, obs_dim) of a small random shield."""
    return draw(AGENTS), draw(ACTIONS), draw(st.integers(min_value=1, max_value=12))


SAFETY_VALUE = st.one_of(
    st.sampled_from(
        tuple(float(np.float32(v)) for v in (0.0, 0.01, 0.5, 1.0, np.nextafter(np.float32(0.5), 1)))
    ),
    st.floats(min_value=0.0, max_value=1.0, width=32),
)
"""A float32 value of some F_i in [0, 1], including 0, eps_F, the threshold and 1."""

D_VALUE = st.one_of(
    st.sampled_from((0.0, 0.5, 1.0, -1e4, 1e4)),
    st.floats(min_value=-1e4, max_value=1e4, width=32),
)
"""A float32 value of the unconstrained joint term D(s, a)."""
