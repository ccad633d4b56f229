"""The paper's claims of Section 5, each checked against the aggregate."""

from __future__ import annotations

import math
from typing import Any

ZERO_UNSAFE = 0.01
"""A final mean below this many unsafe actions per episode counts as "zero"."""


def _final(agg: dict[str, Any], dom: str, method: str, key: str) -> tuple[float, float] | None:
    try:
        e = agg[dom][method][key]
    except KeyError:
        return None
    return e["final_mean"], e["final_se"]


def compare_claims(agg: dict[str, Any]) -> list[tuple[str, str, str]]:
    """The paper's claims of Section 5, each ``(claim, verdict, evidence)``.

    Verdicts: ``holds``, ``does not hold``, or ``not yet tested at this scale`` (a domain or
    method that was not run). "Zero unsafe actions" is read as a final mean below 0.01 per
    episode (fewer than one unsafe action in a hundred episodes); "nearly matches" as at least 80% of the unshielded reward (or within two standard
    errors); "fails to learn a useful policy" as below 20% of the unshielded reward.
    """
    claims: list[tuple[str, str, str]] = []
    for dom in ("isr", "cramped_room", "coordination_ring"):
        claims.append(
            _unsafe_claim(
                agg,
                dom,
                "shielded",
                f"{dom}: the learned shield converges to zero unsafe actions per episode",
                zero=True,
            )
        )
    s = _final(agg, "isr", "shielded", "return")
    for other in ("unshielded", "reward-aug"):
        o = _final(agg, "isr", other, "return")
        text = f"isr: shielded beats {other} on episode reward"
        if s is None or o is None:
            claims.append((text, "not yet tested at this scale", "missing trials"))
        else:
            claims.append(
                (
                    text,
                    "holds" if s[0] > o[0] else "does not hold",
                    f"{s[0]:.2f} ± {s[1]:.2f} vs {o[0]:.2f} ± {o[1]:.2f}",
                )
            )
    for dom in ("cramped_room", "coordination_ring"):
        s = _final(agg, dom, "shielded", "return")
        u = _final(agg, dom, "unshielded", "return")
        r = _final(agg, dom, "reward-aug", "return")
        text = f"{dom}: shielded nearly matches unshielded reward"
        if s is None or u is None:
            claims.append((text, "not yet tested at this scale", "missing trials"))
        else:
            ok = s[0] >= 0.8 * u[0] or abs(s[0] - u[0]) <= 2 * math.hypot(s[1], u[1])
            claims.append(
                (
                    text,
                    "holds" if ok else "does not hold",
                    f"{s[0]:.2f} ± {s[1]:.2f} vs {u[0]:.2f} ± {u[1]:.2f}",
                )
            )
        text = f"{dom}: reward augmentation fails to learn a useful policy"
        if r is None or u is None:
            claims.append((text, "not yet tested at this scale", "missing trials"))
        elif u[0] <= 0:
            claims.append(
                (
                    text,
                    "not yet tested at this scale",
                    f"unshielded itself earns {u[0]:.2f}: no useful policy to compare to",
                )
            )
        else:
            claims.append(
                (
                    text,
                    "holds" if r[0] < 0.2 * u[0] else "does not hold",
                    f"{r[0]:.2f} ± {r[1]:.2f} vs unshielded {u[0]:.2f}",
                )
            )
        claims.append(
            _unsafe_claim(
                agg,
                dom,
                "unshielded",
                f"{dom}: unshielded agents still collide late in training",
                zero=False,
            )
        )
    return claims


def _unsafe_claim(
    agg: dict[str, Any], dom: str, method: str, text: str, zero: bool
) -> tuple[str, str, str]:
    """A claim on the final unsafe actions per episode: zero (``zero``) or not zero."""
    f = _final(agg, dom, method, "unsafe")
    if f is None:
        return (text, "not yet tested at this scale", f"no {method} trials")
    is_zero = f[0] < ZERO_UNSAFE
    return (
        text,
        "holds" if is_zero == zero else "does not hold",
        f"final unsafe/episode {f[0]:.3f} ± {f[1]:.3f}",
    )
