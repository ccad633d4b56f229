"""Work directories bound to what they verify, and checks refused before they enumerate."""

from __future__ import annotations

import json
import math
import re
import shutil
import time
import zipfile
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from shieldkit.cli import main
from shieldkit.envs.gridworld import Layout, load_layout, obs_dim
from shieldkit.errors import ShieldkitError
from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig, shield_architecture
from shieldkit.shield_io import save_shield
from shieldkit.shield_meta import ShieldMeta
from shieldkit.table import TableShield, stay_only
from shieldkit.verify.permissive import most_permissive_table
from shieldkit.verify.statespace import StateSpace
from shieldkit.verify.streaming import (
    BadChunk,
    ChunkPlan,
    ChunkResult,
    StreamOptions,
    check_chunk,
    shield_digest,
    verify_streaming,
)
from tests.helpers import TEN_GOALS, isr_learned_shield, one_line_error

ISR = load_layout("isr")


def allow_everything(layout: Layout, k: int) -> TableShield:
    return TableShield(layout, k, np.zeros((0, k, 2)), np.zeros((0, k, 5)), np.ones((k, 5), bool))


def without_seconds(data: dict) -> dict:
    data["seconds"] = 0
    return data


def chunk_files(work: Path) -> list[Path]:
    return sorted(work.glob("chunk-*.npz"))


@pytest.fixture
def shield_files(tmp_path: Path) -> tuple[Path, Path]:
    """(a certified table shield file, a table shield file with 662 allowed unsafe joint
    actions), both ISR with K = 2."""
    good = most_permissive_table(ISR, 2).save(tmp_path / "good.json")
    bad = allow_everything(ISR, 2).save(tmp_path / "bad.json")
    return good, bad


def verify_cli(path: Path, out: Path, *extra: str) -> tuple[int, dict]:
    code = main(["verify", str(path), "--json", str(out), "--chunk-size", "500", *extra])
    return code, without_seconds(json.loads(out.read_text()))


# -- planted and damaged chunks -----------------------------------------------------------------


def test_a_certified_shields_chunks_planted_in_a_violating_shields_work_dir_are_recomputed(
    tmp_path: Path,
) -> None:
    good, bad = most_permissive_table(ISR, 2), allow_everything(ISR, 2)
    good_work, bad_work = tmp_path / "good", tmp_path / "bad"
    assert verify_streaming(good, StreamOptions(chunk_size=500, work_dir=good_work)).certified
    fresh = verify_streaming(bad, StreamOptions(chunk_size=500, work_dir=bad_work))
    for chunk in chunk_files(good_work):
        shutil.copy(chunk, bad_work / chunk.name)
    again = verify_streaming(bad, StreamOptions(chunk_size=500, work_dir=bad_work))
    assert not again.holds and again.violations_total == 662
    assert again.extra["rejected_chunks"] == 4 and again.extra["resumed_chunks"] == 0
    assert "another shield" in again.extra["rejected"][0]
    assert without_seconds(again.to_json()) == without_seconds(fresh.to_json())


def test_the_planted_chunk_attack_on_the_cli_still_finds_the_violation_and_writes_no_certificate(
    tmp_path: Path, shield_files: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    good, bad = shield_files
    good_work, bad_work = tmp_path / "good-work", tmp_path / "bad-work"
    assert verify_cli(good, tmp_path / "g.json", "--work-dir", str(good_work))[0] == 0
    fresh = verify_cli(bad, tmp_path / "fresh.json")
    assert fresh[0] == 1
    assert verify_cli(bad, tmp_path / "first.json", "--work-dir", str(bad_work)) == fresh
    for chunk in chunk_files(good_work):
        shutil.copy(chunk, bad_work / chunk.name)
    capsys.readouterr()
    assert verify_cli(bad, tmp_path / "planted.json", "--work-dir", str(bad_work)) == fresh
    captured = capsys.readouterr()
    assert "CERTIFIED" not in captured.out and "VIOLATION FOUND" in captured.out
    assert captured.err.count("\n") == 1 and "recomputing 4 chunk file(s)" in captured.err
    assert "another shield" in captured.err
    assert not (tmp_path / "bad.certificate.json").exists()


def _truncate(path: Path, work: Path, tmp: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _empty(path: Path, work: Path, tmp: Path) -> None:
    path.write_bytes(b"")


def _flip_a_byte(path: Path, work: Path, tmp: Path) -> None:
    # A byte of the allowed masks' stored data (a byte of a zip header's unused zip64 field
    # would change nothing that is read).
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("codes.npy")
    at = info.header_offset  # the local header's own name and extra lengths
    start = at + 30 + int.from_bytes(data[at + 26 : at + 28], "little")
    start += int.from_bytes(data[at + 28 : at + 30], "little")
    data[start + info.compress_size - 1] ^= 0x01
    path.write_bytes(bytes(data))


def _another_range(path: Path, work: Path, tmp: Path) -> None:
    shutil.copy(work / "chunk-000000000000.npz", path)


def _another_chunk_size(path: Path, work: Path, tmp: Path) -> None:
    # The same shield's chunk [500, 900) of a check with 400-state chunks.
    other = tmp / "other-size"
    args = ["verify", str(tmp / "bad.json"), "--chunk-size", "400", "--work-dir", str(other)]
    assert main(args) == 1
    shutil.copy(other / "chunk-000000000400.npz", path)


@pytest.mark.parametrize(
    "damage",
    [_truncate, _empty, _flip_a_byte, _another_range, _another_chunk_size],
    ids=["truncated", "empty", "flipped-byte", "another-range", "another-chunk-size"],
)
def test_a_damaged_or_foreign_chunk_is_recomputed_and_the_result_equals_a_fresh_run(
    tmp_path: Path,
    shield_files: tuple[Path, Path],
    capsys: pytest.CaptureFixture[str],
    damage: Callable[[Path, Path, Path], None],
) -> None:
    _, bad = shield_files
    work = tmp_path / "work"
    fresh = verify_cli(bad, tmp_path / "fresh.json")
    assert verify_cli(bad, tmp_path / "first.json", "--work-dir", str(work)) == fresh
    damage(work / "chunk-000000000500.npz", work, tmp_path)
    capsys.readouterr()
    assert verify_cli(bad, tmp_path / "again.json", "--work-dir", str(work)) == fresh
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1, captured.err
    assert "recomputing 1 chunk file(s)" in captured.err and "chunk-000000000500" in captured.err
    assert "(3 resumed)" in captured.out


def _plan_and_chunk(
    shield: TableShield, lo: int = 500, hi: int = 1000
) -> tuple[ChunkPlan, ChunkResult]:
    space = StateSpace.of(ISR, 2)
    plan = ChunkPlan(ISR, 2, 0.5, True, space.count, 500, 10, False, False, shield_sha256="ab" * 32)
    return plan, check_chunk(shield, plan, lo, hi)


def _with_an_empty_set(codes: np.ndarray) -> np.ndarray:
    out = codes.copy()
    out[7, 0] = 0
    return out


@pytest.mark.parametrize(
    ("change", "why"),
    [
        (lambda c: replace(c, codes=np.zeros((500, 3), np.uint8)), "codes is uint8"),
        (lambda c: replace(c, codes=c.codes.astype(np.int64)), "codes is int64"),
        (lambda c: replace(c, codes=c.codes[:400]), "codes is uint8[400, 2]"),
        (lambda c: replace(c, codes=_with_an_empty_set(c.codes)), "empty-set count"),
        (lambda c: replace(c, counts={**c.counts, "violations": 0}), "kinds do not add up"),
        (lambda c: replace(c, counts={**c.counts, "swap": -1, "same_cell": c.counts["violations"] + 1}), "out of range"),
        (lambda c: replace(c, margin=math.nan), "margin"),
        (lambda c: replace(c, allowed_sum=c.allowed_sum[:, :-1]), "allowed_sum is int64"),
        (lambda c: replace(c, violations={**c.violations, "a_i": (c.violations["a_i"] + 1) % 5}), "joint action"),
        (lambda c: replace(c, violations={k: v[:3] for k, v in c.violations.items()}), "v_state is int64[3]"),
        (lambda c: replace(c, jsonl=b"{}\n"), "JSON lines"),
    ],
    ids=[
        "codes-of-another-k", "codes-of-another-dtype", "codes-of-another-length",
        "masks-that-empty-sets-contradict", "counts-that-do-not-add-up", "negative-count",
        "nan-margin", "heat-map-of-another-map", "violation-not-in-its-joint-action",
        "fewer-listed-violations", "json-lines-not-asked-for",
    ],
)  # fmt: skip
def test_a_chunk_with_the_right_binding_but_inconsistent_content_is_refused(
    change: Callable[[ChunkResult], ChunkResult], why: str
) -> None:
    plan, chunk = _plan_and_chunk(allow_everything(ISR, 2))
    assert chunk.counts["violations"] > 10  # the listing is cut at max_listed = 10
    good = ChunkResult.from_bytes(chunk.to_bytes(plan), plan, 500, 1000)
    assert good.counts == chunk.counts and np.array_equal(good.codes, chunk.codes)
    with pytest.raises(BadChunk, match=re.escape(why)):
        ChunkResult.from_bytes(change(chunk).to_bytes(plan), plan, 500, 1000)


def test_a_chunk_whose_checksum_or_binding_differs_is_refused() -> None:
    plan, chunk = _plan_and_chunk(allow_everything(ISR, 2))
    other = replace(plan, threshold=0.25)
    with pytest.raises(BadChunk, match="another threshold"):
        ChunkResult.from_bytes(chunk.to_bytes(other), plan, 500, 1000)
    with pytest.raises(BadChunk, match="another lo"):
        ChunkResult.from_bytes(chunk.to_bytes(plan), plan, 0, 500)
    import io

    with np.load(io.BytesIO(chunk.to_bytes(plan))) as z:
        arrays = {name: z[name] for name in z.files}
    arrays["codes"] = np.full_like(arrays["codes"], 15)  # the checksum is left as it was
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    with pytest.raises(BadChunk, match="checksum"):
        ChunkResult.from_bytes(buf.getvalue(), plan, 500, 1000)


def test_a_forged_chunk_with_this_shields_binding_and_another_shields_masks_is_recomputed(
    tmp_path: Path,
) -> None:
    bad = allow_everything(ISR, 2)
    work = tmp_path / "work"
    fresh = verify_streaming(bad, StreamOptions(chunk_size=500, work_dir=work))
    plan = ChunkPlan(
        ISR, 2, 0.5, True, 1806, 500, None, False, False,
        shield_sha256=shield_digest(bad), env_config=json.dumps(bad.meta.env_config),
    )  # fmt: skip
    forged = check_chunk(stay_only(ISR, 2), plan, 0, 500)
    (work / "chunk-000000000000.npz").write_bytes(forged.to_bytes(plan))
    again = verify_streaming(bad, StreamOptions(chunk_size=500, work_dir=work))
    assert (
        again.extra["rejected_chunks"] == 1
        and "differ from its masks" in again.extra["rejected"][0]
    )
    assert without_seconds(again.to_json()) == without_seconds(fresh.to_json())


def test_a_shield_object_is_bound_by_its_contents_and_one_without_any_refuses_a_work_dir(
    tmp_path: Path,
) -> None:
    assert shield_digest(allow_everything(ISR, 2)) == shield_digest(allow_everything(ISR, 2))
    assert shield_digest(allow_everything(ISR, 2)) != shield_digest(stay_only(ISR, 2))
    learned = isr_learned_shield((8,))
    before = shield_digest(learned)
    with torch.no_grad():
        next(learned.parameters()).view(-1)[0] += 1e-3
    assert shield_digest(learned) not in (None, before)

    class Opaque:
        meta = allow_everything(ISR, 2).meta

        def safety(self, obs: np.ndarray) -> np.ndarray:
            return np.ones((len(obs), 2, 5), dtype=np.float32)

    with pytest.raises(ShieldkitError, match="--work-dir binds its chunks"):
        verify_streaming(Opaque(), StreamOptions(work_dir=tmp_path / "w"), layout=ISR)  # type: ignore[arg-type]
    assert not verify_streaming(Opaque(), layout=ISR).holds  # type: ignore[arg-type]


# -- refusing early what cannot finish ----------------------------------------------------------


def _ten_agent_table(tmp_path: Path) -> Path:
    (tmp_path / "ten.layout").write_text(TEN_GOALS)
    path = tmp_path / "ten.json"
    path.write_text(json.dumps({"format": "shieldkit.table/1", "env": "gridworld",
                                "layout": str(tmp_path / "ten.layout"), "agents": 10,
                                "default": "all", "states": []}))  # fmt: skip
    return path


@pytest.mark.parametrize("method", ["exhaustive", "z3", "both"])
def test_ten_agents_on_a_ten_goal_map_are_refused_at_once_naming_the_estimate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], method: str
) -> None:
    path = _ten_agent_table(tmp_path)
    start = time.perf_counter()
    assert main(["verify", str(path), "--method", method]) == 2
    assert time.perf_counter() - start < 1.0
    err = one_line_error(capsys)
    assert "K = 10" in err and "1.9e+18 states" in err and "TiB of memory" in err
    assert "smaller K" in err


def test_report_refuses_a_run_whose_state_space_cannot_be_checked(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    layout = Layout.parse(TEN_GOALS, "ten")
    config = ShieldConfig(network=ShieldNetConfig(hidden=(8,)))
    d = obs_dim(layout, 10)
    meta = ShieldMeta(
        env_id="gridworld", layout="ten", layout_text=layout.text, agents=10, num_actions=5,
        obs_dim=d, state_dim=d, env_config={"freeze_on_goal": True},
        architecture=shield_architecture(config),
    )  # fmt: skip
    run = tmp_path / "run"
    run.mkdir()
    save_shield(LearnedShield(meta, config), run / "shield.safetensors")
    assert main(["report", str(run), "--out", str(tmp_path / "report")]) == 2
    assert "1.9e+18 states" in one_line_error(capsys)


@pytest.mark.parametrize("method", ["exhaustive", "both"])
def test_a_check_above_max_states_is_exit_two_and_names_the_flag(
    shield_files: tuple[Path, Path], capsys: pytest.CaptureFixture[str], method: str
) -> None:
    good, _ = shield_files
    assert main(["verify", str(good), "--method", method, "--max-states", "1805"]) == 2
    err = one_line_error(capsys)
    assert "1,806 states" in err and "above --max-states 1,805" in err
    assert "--max-states 1,806" in err


def test_a_check_at_max_states_runs(shield_files: tuple[Path, Path]) -> None:
    good, _ = shield_files
    assert main(["verify", str(good), "--max-states", "1806"]) == 0


@pytest.mark.parametrize("value", ["0", "-3"])
def test_a_max_states_that_is_not_positive_is_exit_two_with_one_line(
    shield_files: tuple[Path, Path], capsys: pytest.CaptureFixture[str], value: str
) -> None:
    good, _ = shield_files
    assert main(["verify", str(good), "--max-states", value]) == 2
    assert "--max-states must be a positive number" in one_line_error(capsys)
