"""The README's demo transcript is the current code's output: written from a demo log, and a
slow test reruns the demo and fails on drift."""

from __future__ import annotations

from pathlib import Path

import pytest

from experiments import demo_transcript as dt
from shieldkit.errors import ShieldkitError

LOG = """[1/5] training ...
      300,000 steps
[5/5] writing the report -> /tmp/x/report

                                                 learned      repaired
verdict, repaired                 CERTIFIED: (1), (2) and (3) hold in every state
took                              {took} s
certificate                       /tmp/x/repaired.certificate.json
"""

README = f"intro\n{dt.BEGIN}\n```\nold\n```\n{dt.END}\nrest\n"


def test_the_closing_table_is_what_follows_the_last_blank_line() -> None:
    table = dt.closing_table(LOG.format(took=229), "/tmp/x")
    assert table.splitlines()[0].strip() == "learned      repaired"
    assert "runs/demo/repaired.certificate.json" in table and "/tmp/x" not in table


def test_a_written_transcript_reads_back_and_only_the_wall_time_may_differ() -> None:
    table = dt.closing_table(LOG.format(took=229), "/tmp/x")
    readme = dt.with_transcript(README, table)
    assert readme.startswith("intro\n") and readme.endswith("\nrest\n")
    assert dt.transcript(readme) == table
    again = dt.closing_table(LOG.format(took=301), "/tmp/x")
    assert dt.normalized(dt.transcript(readme)) == dt.normalized(again)
    changed = again.replace("CERTIFIED", "VIOLATION FOUND")
    assert dt.normalized(dt.transcript(readme)) != dt.normalized(changed)


def test_a_log_without_a_closing_table_or_a_readme_without_markers_is_bad_input() -> None:
    with pytest.raises(ShieldkitError, match="closing table"):
        dt.closing_table("[1/5] training ...\n")
    with pytest.raises(ShieldkitError, match="must hold the line"):
        dt.with_transcript("no markers\n", "table")


def test_check_exits_one_on_drift_and_zero_on_a_match(tmp_path: Path) -> None:
    log = tmp_path / "demo.log"
    log.write_text(LOG.format(took=229))
    readme = tmp_path / "README.md"
    readme.write_text(README)
    args = [str(log), "--out-dir", "/tmp/x", "--readme", str(readme)]
    assert dt.main([*args, "--check"]) == 1
    assert dt.main(args) == 0
    log.write_text(LOG.format(took=400))
    assert dt.main([*args, "--check"]) == 0
    assert dt.main([str(tmp_path / "missing.log"), "--readme", str(readme)]) == 2


@pytest.mark.slow
def test_the_readmes_transcript_is_what_the_demo_prints_now(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from shieldkit.cli import main

    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    table = dt.closing_table(capsys.readouterr().out, str(out))
    committed = dt.transcript(dt.README.read_text())
    assert dt.normalized(committed) == dt.normalized(table), (
        "README.md's demo transcript is stale: rerun `shieldkit demo > LOG` and "
        "`python -m experiments.demo_transcript LOG`"
    )
