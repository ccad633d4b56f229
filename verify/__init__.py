"""Verification of learned and hand-written shields: exhaustive, z3, sampled audits, reports.

The public functions are importable from here; each lives in its own module and is imported on
first use, so ``import shieldkit.verify`` costs neither z3 nor matplotlib.

- ``verify_exhaustive(shield)``: every state of a finite gridworld, constraints (1), (2) and
  liveness (3), streamed in chunks (``verify_streaming(shield, StreamOptions(...))``: chunk
  size, first-N lists with exact counts, JSON lines of every violation, resume, Ray).
- ``verify_z3(shield)`` / ``verify_both(shield)``: the same against an independent z3 encoding.
- ``verify_sampled(shield)``: Overcooked and other state spaces too large to enumerate.
- ``verify_positions(shield)``: Overcooked, every reachable chef placement, and sound bound
  propagation over every object configuration.
- ``verify_shield(shield, method)`` / ``load_for_verify(path)``: what ``shieldkit verify`` runs.
- ``run_all_proofs()``: the z3 proofs of ``shieldkit prove``.
- ``write_report(result, directory)``: Markdown, HTML, JSON and PNG.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "verify_exhaustive": "exhaustive",
    "evaluate_shield": "evaluation",
    "verify_z3": "smt",
    "verify_both": "smt",
    "verify_sampled": "sampled",
    "verify_streaming": "streaming",
    "StreamOptions": "streaming",
    "verify_positions": "positions",
    "clopper_pearson_upper": "sampled",
    "verify_shield": "command",
    "load_for_verify": "command",
    "run_all_proofs": "prove",
    "write_report": "report",
    "VerificationResult": "results",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        module = importlib.import_module(f"shieldkit.verify.{_EXPORTS[name]}")
        return getattr(module, name)
    raise AttributeError(f"module 'shieldkit.verify' has no attribute {name!r}")
