"""Streaming exhaustive verification: the same result in chunks, exact counts, resume, Ray."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from shieldkit.cli import main
from shieldkit.envs.gridworld import Layout, load_layout
from shieldkit.errors import ShieldkitError
from shieldkit.table import TableShield, stay_only
from shieldkit.verify.evaluation import evaluate_shield
from shieldkit.verify.exhaustive import build_result, check_evaluation
from shieldkit.verify.statespace import (
    StateSpace,
)
from shieldkit.verify.streaming import ChunkResult, StreamOptions, check_chunk, verify_streaming
from tests.helpers import random_table

ISR = load_layout("isr")
SMALL = Layout.parse("....\n.#..\n0.1.\n..2.\n", "small")


def allow_everything(layout: Layout, k: int) -> TableShield:
    return TableShield(layout, k, np.zeros((0, k, 2)), np.zeros((0, k, 5)), np.ones((k, 5), bool))


def one_pass_json(shield: TableShield) -> dict:
    ev = evaluate_shield(shield)
    data = build_result(ev, check_evaluation(ev), "exhaustive", 0.0).to_json()
    data["seconds"] = 0
    return data


def streamed_json(shield: TableShield, **options: object) -> dict:
    data = verify_streaming(shield, StreamOptions(**options)).to_json()  # type: ignore[arg-type]
    data["seconds"] = 0
    return data


@pytest.mark.parametrize("chunk_size", [1, 97, 1806, 10_000])
def test_a_streamed_check_equals_the_one_pass_check_for_any_chunk_size(chunk_size: int) -> None:
    shield = random_table(ISR, 2, seed=3)
    assert streamed_json(shield, chunk_size=chunk_size) == one_pass_json(shield)


def test_a_streamed_three_agent_check_equals_the_one_pass_check() -> None:
    for shield in (random_table(SMALL, 3, seed=4), stay_only(SMALL, 3)):
        assert streamed_json(shield, chunk_size=101) == one_pass_json(shield)


def test_the_first_n_violations_are_kept_with_exact_counts() -> None:
    shield = allow_everything(ISR, 3)
    full = verify_streaming(shield, StreamOptions(chunk_size=20_000))
    cut = verify_streaming(shield, StreamOptions(chunk_size=7_000, max_listed=25))
    assert cut.violations == full.violations[:25]
    assert (cut.violations_total, cut.violating_states) == (
        len(full.violations),
        full.violating_states,
    )
    assert cut.kind_counts == full.kind_counts and sum(cut.kind_counts.values()) == len(
        full.violations
    )
    data = cut.to_json()["constraint1"]
    assert data["count"] == len(full.violations) and data["listed"] == 25
    assert len(data["violations"]) == 25 and set(data["kinds"]) == {"same_cell", "swap"}
    live = cut.liveness
    assert live is not None and live.deadlocked_total == full.liveness.deadlocked_total  # type: ignore[union-attr]


def test_every_violation_streams_to_json_lines(tmp_path: Path) -> None:
    shield = allow_everything(ISR, 2)
    out = tmp_path / "all.jsonl"
    result = verify_streaming(
        shield, StreamOptions(chunk_size=300, max_listed=3, all_violations=out)
    )
    lines = out.read_text().splitlines()
    full = verify_streaming(shield)
    assert lines == [json.dumps(v.to_json()) for v in full.violations]
    assert len(result.violations) == 3 and result.violations_total == len(lines) == 662


def test_a_killed_check_resumes_from_its_finished_chunks(tmp_path: Path) -> None:
    shield = random_table(ISR, 2, seed=5)
    work = tmp_path / "work"
    options = StreamOptions(chunk_size=400, work_dir=work)

    def dies_after_two(sh, plan, ranges):  # type: ignore[no-untyped-def]
        for n, (lo, hi) in enumerate(ranges):
            if n == 2:
                raise KeyboardInterrupt
            yield check_chunk(sh, plan, lo, hi)

    with pytest.raises(KeyboardInterrupt):
        verify_streaming(shield, options, runner=dies_after_two)
    assert len(list(work.glob("chunk-*.npz"))) == 2
    resumed = verify_streaming(shield, options)
    assert resumed.extra["resumed_chunks"] == 2 and resumed.extra["chunks"] == 5
    data = resumed.to_json()
    data["seconds"] = 0
    assert data == one_pass_json(shield)
    with pytest.raises(ShieldkitError, match="holds chunks of another check"):
        verify_streaming(shield, StreamOptions(chunk_size=500, work_dir=work))


def test_a_chunk_round_trips_through_its_file_bytes() -> None:
    shield = allow_everything(ISR, 2)
    space = StateSpace.of(ISR, 2)
    from shieldkit.verify.streaming import ChunkPlan

    plan = ChunkPlan(ISR, 2, 0.5, True, space.count, 500, 10, True, False)
    chunk = check_chunk(shield, plan, 500, 1000)
    back = ChunkResult.from_bytes(chunk.to_bytes(plan), plan, 500, 1000)
    assert back.counts == chunk.counts and back.jsonl == chunk.jsonl
    assert np.array_equal(back.codes, chunk.codes)
    assert all(np.array_equal(back.violations[k], v) for k, v in chunk.violations.items())


def _allow_all_isr(tmp_path: Path) -> Path:
    """A table shield file for ISR (K = 2) that allows every action in every state."""
    path = tmp_path / "t.json"
    path.write_text(json.dumps({"format": "shieldkit.table/1", "env": "gridworld",
                                "layout": "isr", "agents": 2, "default": "all", "states": []}))  # fmt: skip
    return path


@pytest.mark.parametrize("size", ["0", "-5", "100000000000"])
def test_a_chunk_size_that_is_not_positive_or_does_not_fit_is_exit_two_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], size: str
) -> None:
    path = _allow_all_isr(tmp_path)
    assert main(["verify", str(path), "--chunk-size", size]) == 2
    err = capsys.readouterr().err
    assert err.startswith("shieldkit: error: --chunk-size") and err.count("\n") == 1


def test_the_cli_writes_the_first_violations_and_every_one_to_json_lines(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _allow_all_isr(tmp_path)
    out, every = tmp_path / "v.json", tmp_path / "every.jsonl"
    args = ["verify", str(path), "--json", str(out), "--max-violations", "10"]
    assert main([*args, "--all-violations", str(every), "--chunk-size", "500"]) == 1
    data = json.loads(out.read_text())
    assert len(data["constraint1"]["violations"]) == 10 and data["constraint1"]["count"] == 662
    assert len(every.read_text().splitlines()) == 662
    assert "662 allowed unsafe joint actions in 217 states" in capsys.readouterr().out
