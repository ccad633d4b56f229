"""Errors that the CLI turns into one line on stderr and exit code 2, and ``guarded``, which
does that for any command body (the CLI's and an experiment trial's)."""

from __future__ import annotations

import sys
from collections.abc import Callable

EXIT_BAD_INPUT = 2
"""Exit code of bad input or usage (and of a run stopped by a non-finite value)."""

EXIT_INTERRUPTED = 130
"""Exit code of a command stopped by Ctrl-C outside a training run's own handler."""


class ShieldkitError(ValueError):
    """Bad input or usage: a clear, user-facing message (CLI exit code 2, no traceback)."""


class ShieldFileError(ShieldkitError):
    """A shield file that is missing, truncated, corrupted, or not a shield."""


class NonFiniteError(RuntimeError):
    """A loss, logit or safety value went NaN or inf during training (names which one)."""


def guarded(body: Callable[[], int]) -> int:
    """``body()``'s exit code; bad input (a ValueError, so a ShieldkitError), an OSError
    (naming the path) or a NonFiniteError print one line on stderr and give ``EXIT_BAD_INPUT``,
    Ctrl-C gives ``EXIT_INTERRUPTED``. Never a traceback."""
    try:
        return body()
    except (ValueError, OSError) as exc:
        # Every OSError (a full disk, an --out that is a file, ...) is exit 2 naming the path;
        # exit 1 stays "a property does not hold".
        if isinstance(exc, OSError):
            what = exc.strerror or str(exc) or type(exc).__name__
            msg = f"{what}: {exc.filename}" if exc.filename else what
        else:
            msg = str(exc)
        sys.stderr.write(f"shieldkit: error: {msg.splitlines()[0] if msg else msg}\n")
        return EXIT_BAD_INPUT
    except NonFiniteError as exc:
        # Training stopped on a NaN/inf; the last good checkpoint is kept.
        sys.stderr.write(f"shieldkit: error: {exc}\n")
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        sys.stderr.write("shieldkit: interrupted\n")
        return EXIT_INTERRUPTED
