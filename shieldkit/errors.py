"""Errors that the CLI turns into one line on stderr and exit code 2."""

from __future__ import annotations


class ShieldkitError(ValueError):
    """Bad input or usage: a clear, user-facing message (CLI exit code 2, no traceback)."""


class ShieldFileError(ShieldkitError):
    """A shield file that is missing, truncated, corrupted, or not a shield."""


class NonFiniteError(RuntimeError):
    """A loss, logit or safety value went NaN or inf during training (names which one)."""
