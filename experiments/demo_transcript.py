"""The README's demo transcript, written from a real run of ``shieldkit demo`` and checked
against one.

Usage (from the repository root)::

    .venv/bin/shieldkit demo > runs/demo.log
    .venv/bin/python -m experiments.demo_transcript runs/demo.log          # rewrite README.md
    .venv/bin/python -m experiments.demo_transcript runs/demo.log --check  # exit 1 on drift

The transcript is the demo's closing table (everything after its last blank line), with the
run directory shown as ``runs/demo``; it sits in README.md between ``BEGIN`` and ``END``.
``--check`` compares it with the README's copy, ignoring only what differs between identical
runs: the wall time on the ``took`` line and the paths of the output folder.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from shieldkit.errors import ShieldkitError

BEGIN = "<!-- demo-transcript:start -->"
"""The README line after which the transcript's code block starts."""

END = "<!-- demo-transcript:end -->"
"""The README line before which it ends."""

README = Path(__file__).resolve().parent.parent / "README.md"
"""The README this module writes and checks."""


def closing_table(log: str, out_dir: str | None = None) -> str:
    """The demo's closing table from its full stdout ``log``: the lines after the last blank
    line, with ``out_dir`` (the demo's ``--out``, if not the default) shown as ``runs/demo``."""
    lines = log.rstrip("\n").split("\n")
    blanks = [i for i, line in enumerate(lines) if not line.strip()]
    if not blanks or "verdict, repaired" not in log:
        raise ShieldkitError("not the output of a finished shieldkit demo (no closing table)")
    table = "\n".join(lines[blanks[-1] + 1 :])
    if out_dir is not None:
        table = table.replace(out_dir.rstrip("/"), "runs/demo")
    return table


def normalized(table: str) -> str:
    """``table`` without what differs between identical runs: the ``took`` line's seconds."""
    return re.sub(r"^(took\s+)\d+ s$", r"\1N s", table, flags=re.M)


def block(readme: str) -> tuple[int, int]:
    """Line indices of the transcript's markers in ``readme``; ShieldkitError unless each is
    there exactly once, in order."""
    lines = readme.split("\n")
    begins = [i for i, line in enumerate(lines) if line.strip() == BEGIN]
    ends = [i for i, line in enumerate(lines) if line.strip() == END]
    if len(begins) != 1 or len(ends) != 1 or ends[0] < begins[0]:
        raise ShieldkitError(f"README.md must hold the line {BEGIN!r} once, then {END!r} once")
    return begins[0], ends[0]


def with_transcript(readme: str, table: str) -> str:
    """``readme`` with the transcript between the markers replaced by ``table``."""
    start, end = block(readme)
    lines = readme.split("\n")
    return "\n".join([*lines[: start + 1], "```", table, "```", *lines[end:]])


def transcript(readme: str) -> str:
    """The transcript currently in ``readme`` (inside the code block between the markers)."""
    start, end = block(readme)
    inner = readme.split("\n")[start + 1 : end]
    return "\n".join(line for line in inner if not line.startswith("```"))


def main(argv: list[str] | None = None) -> int:
    """Rewrite or check the README's transcript from a demo log; exit 1 when ``--check``
    finds drift, 2 for bad input."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log", type=Path, help="stdout of `shieldkit demo`")
    parser.add_argument("--out-dir", help="the demo's --out, when it was not runs/demo")
    parser.add_argument("--check", action="store_true", help="compare instead of writing")
    parser.add_argument("--readme", type=Path, default=README)
    args = parser.parse_args(argv)
    try:
        table = closing_table(args.log.read_text(), args.out_dir)
        readme = args.readme.read_text()
        if args.check:
            if normalized(transcript(readme)) != normalized(table):
                sys.stderr.write(
                    f"{args.readme}: the demo transcript differs from this run's; rerun "
                    "`python -m experiments.demo_transcript LOG` and commit the README\n"
                )
                return 1
            print("the README's demo transcript matches the run")
            return 0
        args.readme.write_text(with_transcript(readme, table))
        print(f"wrote the demo transcript into {args.readme}")
        return 0
    except (ShieldkitError, OSError) as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2


if __name__ == "__main__":
    sys.exit(main())
