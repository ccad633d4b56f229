"""Shield files: self-describing round trips, no unpickling, and one clear error for bad input."""

from __future__ import annotations

import dataclasses
import json
import pickle
import struct
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from shieldkit.errors import ShieldFileError, ShieldkitError
from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig, shield_architecture
from shieldkit.shield_io import check_compatible, load_shield, save_shield
from shieldkit.shield_meta import SHIELD_FORMAT, Shield, ShieldMeta
from shieldkit.testing import check_shield

CONFIG = ShieldConfig(network=ShieldNetConfig(hidden=(12, 8)))


def make_shield(obs_dim: int = 6, seed: int = 0) -> LearnedShield:
    torch.manual_seed(seed)
    meta = ShieldMeta(
        env_id="gridworld", layout="isr", layout_text="#.\n.0\n", agents=2, num_actions=5,
        obs_dim=obs_dim, state_dim=obs_dim, env_config={"horizon": 500, "step_reward": -1.0},
        architecture=shield_architecture(CONFIG),
    )  # fmt: skip
    return LearnedShield(meta, CONFIG)


@pytest.fixture
def shield_file(tmp_path: Path) -> Path:
    return save_shield(make_shield(), tmp_path / "shield.safetensors")


def observations(obs_dim: int = 6) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 2, (11, 2, obs_dim)).astype(np.uint8)


def test_saved_shield_loads_with_no_other_input_and_gives_the_same_answers(
    shield_file: Path,
) -> None:
    original = make_shield()
    loaded = load_shield(shield_file)
    assert isinstance(loaded, Shield) and isinstance(loaded, LearnedShield)
    assert loaded.meta == original.meta
    np.testing.assert_array_equal(loaded.safety(observations()), original.safety(observations()))
    np.testing.assert_array_equal(loaded.allowed(observations()), original.allowed(observations()))


def test_shield_file_is_plain_safetensors_with_json_metadata(shield_file: Path) -> None:
    with safe_open(str(shield_file), framework="pt") as fh:
        metadata = fh.metadata()
        names = set(fh.keys())
    meta = json.loads(metadata["shieldkit"])
    assert meta["format"] == SHIELD_FORMAT == "shieldkit.shield/1"
    assert meta["architecture"] == {"hidden": [12, 8], "posact": "softplus"}
    assert meta["layout_text"] == "#.\n.0\n" and meta["env_config"]["horizon"] == 500
    assert names == set(make_shield().state_dict())


def test_loading_never_unpickles(shield_file: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("unpickling attempted")

    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    assert isinstance(load_shield(shield_file), LearnedShield)


def test_run_directory_loads_its_shield(shield_file: Path) -> None:
    assert isinstance(load_shield(shield_file.parent), LearnedShield)


def test_save_is_atomic_and_overwrites_without_leaving_temporary_files(tmp_path: Path) -> None:
    path = tmp_path / "s.safetensors"
    save_shield(make_shield(seed=0), path)
    save_shield(make_shield(seed=1), path)
    assert [p.name for p in tmp_path.iterdir()] == ["s.safetensors"]
    np.testing.assert_array_equal(
        load_shield(path).safety(observations()), make_shield(seed=1).safety(observations())
    )


def test_save_into_a_missing_directory_is_a_shield_file_error(tmp_path: Path) -> None:
    with pytest.raises(ShieldFileError, match="cannot write"):
        save_shield(make_shield(), tmp_path / "nope" / "s.safetensors")


def assert_one_line_error(path: Path, match: str) -> None:
    with pytest.raises(ShieldFileError, match=match) as info:
        load_shield(path)
    assert isinstance(info.value, ShieldkitError)
    assert "\n" not in str(info.value)
    # No chained torch/safetensors traceback behind the one line.
    assert info.value.__cause__ is None
    assert info.value.__context__ is None or info.value.__suppress_context__


def test_missing_files_are_clear_errors(tmp_path: Path) -> None:
    assert_one_line_error(tmp_path / "absent.safetensors", "not found")
    assert_one_line_error(tmp_path, "no shield.safetensors")


@pytest.mark.parametrize("fraction", [0.0, 0.001, 0.05, 0.3, 0.5, 0.9, 0.999])
def test_truncated_files_are_clear_errors(shield_file: Path, fraction: float) -> None:
    data = shield_file.read_bytes()
    shield_file.write_bytes(data[: int(len(data) * fraction)])
    assert_one_line_error(shield_file, "shield file")


@pytest.mark.parametrize("seed", range(6))
def test_corrupted_bytes_are_clear_errors_or_a_valid_shield(shield_file: Path, seed: int) -> None:
    """Flipping bytes either breaks the file (clear error) or only changes weight values."""
    data = bytearray(shield_file.read_bytes())
    rng = np.random.default_rng(seed)
    header_len = struct.unpack("<Q", bytes(data[:8]))[0]
    for i in rng.integers(0, 8 + header_len, size=3):
        data[int(i)] ^= 0xFF
    shield_file.write_bytes(bytes(data))
    try:
        loaded = load_shield(shield_file)
    except ShieldFileError as exc:
        assert "\n" not in str(exc)
    else:
        assert loaded.safety(observations()).shape == (11, 2, 5)


def test_random_bytes_and_empty_files_are_clear_errors(tmp_path: Path) -> None:
    path = tmp_path / "x.safetensors"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 5000).astype(np.uint8).tobytes())
    assert_one_line_error(path, "not a shield file")
    path.write_bytes(b"")
    assert_one_line_error(path, "not a shield file")


def test_safetensors_without_shield_metadata_is_not_a_shield(tmp_path: Path) -> None:
    path = tmp_path / "model.safetensors"
    save_file({"w": torch.zeros(3)}, str(path))
    assert_one_line_error(path, "without shieldkit metadata")


def test_other_format_versions_are_refused(tmp_path: Path) -> None:
    shield = make_shield()
    path = tmp_path / "v2.safetensors"
    meta = json.loads(shield.meta.to_json())
    meta["format"] = "shieldkit.shield/2"
    save_file(dict(shield.state_dict()), str(path), metadata={"shieldkit": json.dumps(meta)})
    assert_one_line_error(path, "unsupported shield format 'shieldkit.shield/2'")


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("obs_dim", 7, "weights do not match the metadata"),
        ("num_actions", 4, "weights do not match the metadata"),
        ("agents", "two", "wrong type"),
        ("threshold", 1.5, "out of range"),
        ("architecture", {"hidden": [12, 8], "posact": "relu"}, "posact"),
        ("architecture", {"hidden": [], "posact": "softplus"}, "hidden"),
    ],
)
def test_metadata_that_does_not_fit_the_weights_is_refused(
    tmp_path: Path, field: str, value: object, match: str
) -> None:
    shield = make_shield()
    meta = json.loads(shield.meta.to_json())
    meta[field] = value
    path = tmp_path / "bad.safetensors"
    save_file(dict(shield.state_dict()), str(path), metadata={"shieldkit": json.dumps(meta)})
    assert_one_line_error(path, match)


def test_non_finite_weights_are_refused(tmp_path: Path) -> None:
    shield = make_shield()
    with torch.no_grad():
        first = shield.joint[0]
        assert isinstance(first, torch.nn.Linear)
        first.weight[0, 0] = float("inf")
    assert_one_line_error(save_shield(shield, tmp_path / "inf.safetensors"), "non-finite")


def test_json_that_is_not_a_table_shield_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "x.json"
    path.write_text(json.dumps({"format": "something/1"}))
    assert_one_line_error(path, "not a shield file")
    path.write_text("{not json")
    assert_one_line_error(path, "invalid JSON")


def test_table_shield_json_is_handed_to_the_table_loader(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "table.json"
    path.write_text(json.dumps({"format": "shieldkit.table/1", "env": "gridworld"}))
    seen: list[Path] = []
    fake = types.ModuleType("shieldkit.table")

    def load_table_shield(p: Path) -> str:
        seen.append(Path(p))
        return "table shield"

    fake.load_table_shield = load_table_shield  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "shieldkit.table", fake)
    assert load_shield(path) == "table shield"
    assert seen == [path]


def test_check_compatible_names_every_mismatch() -> None:
    shield = make_shield()
    check_compatible(shield, "gridworld", 6, 2, num_actions=5)
    with pytest.raises(ShieldFileError, match="observation size 6, not 8") as info:
        check_compatible(shield, "gridworld", 8, 2)
    with pytest.raises(ShieldFileError, match=r"'gridworld', not 'overcooked'.*3") as info:
        check_compatible(shield, "overcooked", 6, 3)
    assert "\n" not in str(info.value)


def test_metadata_round_trips_through_json_and_the_file() -> None:
    shield = make_shield()
    check_shield(shield, observations())
    meta = shield.meta
    with pytest.raises(ShieldkitError, match="JSON"):
        dataclasses.replace(meta, env_config={"x": object()}).to_json()


def test_a_shield_whose_header_size_starts_with_a_brace_byte_is_not_taken_for_json(
    tmp_path: Path,
) -> None:
    shield = make_shield()
    path = save_shield(shield, tmp_path / "s.safetensors")
    data = path.read_bytes()
    size = struct.unpack("<Q", data[:8])[0]
    # Pad the header JSON with spaces until its size's low byte is ord("{").
    pad = (ord("{") - size) % 256
    header = data[8 : 8 + size] + b" " * pad
    path.write_bytes(struct.pack("<Q", size + pad) + header + data[8 + size :])
    assert path.read_bytes()[:1] == b"{"
    np.testing.assert_array_equal(
        load_shield(path).safety(observations()), shield.safety(observations())
    )
