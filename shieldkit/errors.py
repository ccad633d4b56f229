"""Errors that the CLI turns into one line on stderr and an exit code, and ``guarded``, which
does that for any command body (the CLI's and an experiment trial's).

The rule (exit 1 means only "a property does not hold", which a command returns itself):

- Bad input or usage is exit 2 (``EXIT_BAD_INPUT``): a ``ValueError`` (so a
  ``ShieldkitError`` or ``ShieldFileError``), an ``OSError`` (the line names the path) and a
  ``NonFiniteError`` of training. Every reader of a file that a user can hand in goes through
  ``shieldkit.untrusted`` and converts whatever goes wrong while *parsing* it (too large, too
  deeply nested, not UTF-8, a wrong type or key, a number out of range) into a
  ``ShieldFileError`` that names the file, at the reader, where it is known to be input.
- ``MemoryError`` is exit 2 as well: the input is too large for this machine's memory (the
  readers bound what parsing costs, so it comes from a job that does not fit, not a file).
- Any other exception (a ``TypeError``, ``KeyError``, ``RecursionError``, ... that escaped) is
  a bug in shieldkit, not bad input and not a verdict: exit ``EXIT_INTERNAL`` (70, sysexits'
  EX_SOFTWARE) with one line naming the exception; ``SHIELDKIT_TRACEBACK=1`` prints the
  traceback too.
- Ctrl-C is ``EXIT_INTERRUPTED``.
"""

from __future__ import annotations

import os
import sys
import traceback
from collections.abc import Callable

from shieldkit.contract import EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED

TRACEBACK_ENV = "SHIELDKIT_TRACEBACK"
"""Set to 1 to print the traceback of an internal error after its line."""


class ShieldkitError(ValueError):
    """Bad input or usage: a clear, user-facing message (CLI exit code 2, no traceback)."""


class ShieldFileError(ShieldkitError):
    """An input file (a shield, table, certificate, run config, manifest, layout, ...) that is
    missing, too large, truncated, corrupted, or not the kind of file it should be."""


class NonFiniteError(RuntimeError):
    """A loss, logit or safety value went NaN or inf during training (names which one)."""


def _first_line(exc: BaseException) -> str:
    text = str(exc)
    return text.splitlines()[0] if text else ""


def guarded(body: Callable[[], int]) -> int:
    """``body()``'s exit code, or the exit code and one stderr line of the exception it raised
    (the rule in the module docstring). Never a traceback, unless ``SHIELDKIT_TRACEBACK=1``
    and the exception is a bug."""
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
    except MemoryError as exc:
        detail = _first_line(exc)
        sys.stderr.write(
            "shieldkit: error: out of memory"
            + (f" ({detail})" if detail else "")
            + ": the job is too large for this machine\n"
        )
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        sys.stderr.write("shieldkit: interrupted\n")
        return EXIT_INTERRUPTED
    except Exception as exc:
        sys.stderr.write(
            f"shieldkit: internal error (a bug in shieldkit, please report it): "
            f"{type(exc).__name__}: {_first_line(exc)}\n"
        )
        if os.environ.get(TRACEBACK_ENV) == "1":
            traceback.print_exc()
        return EXIT_INTERNAL
