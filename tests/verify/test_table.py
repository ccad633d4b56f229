"""Table shields: the file format of docs/design.md, lookups through observations, bad input."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from shieldkit.envs.gridworld import encode_obs, enumerate_states, load_layout
from shieldkit.errors import ShieldFileError, ShieldkitError
from shieldkit.shield_io import load_shield
from shieldkit.shield_meta import Shield
from shieldkit.table import TableShield, load_table_shield, table_shield_from_dict
from shieldkit.testing import check_shield

ISR = load_layout("isr")


def table(**overrides: Any) -> dict[str, Any]:
    base: dict[str, Any] = {
        "format": "shieldkit.table/1",
        "env": "gridworld",
        "layout": "isr",
        "agents": 2,
        "default": "all",
        "states": [{"positions": [[1, 1], [1, 3]], "allowed": [[0], [0, 3]]}],
    }
    base.update(overrides)
    return base


def test_listed_states_use_their_sets_and_others_the_default() -> None:
    shield = table_shield_from_dict(table())
    states = np.array([[[1, 1], [1, 3]], [[1, 3], [1, 1]]])
    allowed = shield.allowed(encode_obs(ISR, states))
    assert allowed[0].tolist() == [
        [True, False, False, False, False],
        [True, False, False, True, False],
    ]
    assert allowed[1].all()
    assert shield.safety(encode_obs(ISR, states)).dtype == np.float32
    assert isinstance(shield, Shield)


@pytest.mark.parametrize(
    ("default", "expected"),
    [("all", [[True] * 5] * 2), ("none", [[False] * 5] * 2), ([[0, 4], [2]], None)],
)
def test_default_may_be_all_none_or_explicit_lists(default: Any, expected: Any) -> None:
    shield = table_shield_from_dict(table(default=default, states=[]))
    got = shield.allowed(encode_obs(ISR, enumerate_states(ISR, 2)[:3]))
    if expected is None:
        expected = [[True, False, False, False, True], [False, False, True, False, False]]
    assert (got == np.array(expected)).all()


def test_a_saved_table_round_trips_through_load_shield(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    original = TableShield.from_function(ISR, 2, lambda p: rng.random((2, 5)) < 0.5)
    path = tmp_path / "t.json"
    obs = encode_obs(ISR, enumerate_states(ISR, 2))
    # Saved to path and loaded back: the same metadata and the same allowed sets on every state.
    check_shield(original, obs, path=path)
    loaded = load_shield(path)
    assert isinstance(loaded, TableShield)
    assert loaded.meta.format == "shieldkit.table/1" and loaded.meta.obs_dim == obs.shape[-1]


@pytest.mark.parametrize(
    ("state", "reason"),
    [
        ([[0, 0], [1, 3]], "wall"),
        ([[1, 1], [12, 3]], "off the"),
        ([[1, 1], [1, 1]], "two agents on one cell"),
        ([[1, 1]], "positions must be 2"),
    ],
)
def test_an_invalid_listed_state_is_bad_input_naming_its_index(state: Any, reason: str) -> None:
    entries = [{"positions": [[1, 1], [1, 3]], "allowed": [[0], [0]]}]
    entries.append({"positions": state, "allowed": [[0], [0]]})
    with pytest.raises(ShieldFileError, match=rf"state 1: .*{reason}"):
        table_shield_from_dict(table(states=entries))


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"layout": "no_such_layout"}, "unknown gridworld layout"),
        ({"env": "overcooked"}, "table shields are for env 'gridworld'"),
        ({"agents": 9}, "agents must be an integer from 1 to 4"),
        ({"default": "some"}, "default"),
        ({"env_config": ["freeze_on_goal"]}, "env_config: must be an object"),
        ({"env_config": None}, "env_config: must be an object"),
        ({"env_config": {"freeze": True}}, "env_config: unknown gridworld setting 'freeze'"),
        ({"env_config": {"freeze_on_goal": 0}}, "env_config.freeze_on_goal: must be bool"),
        ({"env_config": {"horizon": 1.5}}, "env_config.horizon: must be int"),
        ({"format": "shieldkit.table/0"}, "format"),
        ({"states": [{"positions": [[1, 1], [1, 3]], "allowed": [[7], [0]]}]}, "action 7"),
        (
            {"states": [{"positions": [[1, 1], [1, 3]], "allowed": [[0], [0]]}] * 2},
            "state 1: .* already listed as state 0",
        ),
    ],
)
def test_malformed_tables_are_rejected_with_one_clear_line(
    overrides: dict[str, Any], message: str
) -> None:
    with pytest.raises(ShieldFileError, match=message) as info:
        table_shield_from_dict(table(**overrides))
    assert "\n" not in str(info.value)


def test_invalid_json_and_missing_files_are_shield_file_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ShieldFileError, match="invalid JSON"):
        load_table_shield(bad)
    with pytest.raises(ShieldFileError, match="not found"):
        load_table_shield(tmp_path / "missing.json")


def test_observations_of_the_wrong_shape_are_rejected() -> None:
    shield = table_shield_from_dict(table())
    with pytest.raises(ShieldkitError, match="expects observations"):
        shield.allowed(np.zeros((2, 2, 7), dtype=np.uint8))


def test_a_layout_file_path_is_accepted(tmp_path: Path) -> None:
    lay = tmp_path / "tiny.txt"
    lay.write_text("0..\n.#.\n..1\n")
    shield = table_shield_from_dict(table(layout=str(lay), states=[]))
    assert shield.layout.height == 3 and shield.meta.layout == str(lay)
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(table(layout=str(lay), states=[])))
    assert load_shield(path).meta.obs_dim == 2 * (3 + 3)


def test_a_table_records_its_env_config_and_a_table_without_one_gets_the_defaults(
    tmp_path: Path,
) -> None:
    assert table_shield_from_dict(table()).meta.env_config == {"freeze_on_goal": True}
    moving = TableShield.from_function(
        ISR, 2, lambda p: [[0], [0]], states=np.zeros((0, 2, 2)),
        env_config={"freeze_on_goal": False, "horizon": 50},
    )  # fmt: skip
    path = moving.save(tmp_path / "moving.json")
    assert json.loads(path.read_text())["env_config"] == {"freeze_on_goal": False, "horizon": 50}
    assert load_shield(path).meta.env_config == {"freeze_on_goal": False, "horizon": 50}


def test_the_verifier_checks_a_table_under_its_recorded_env_config(tmp_path: Path) -> None:
    from shieldkit.verify.exhaustive import verify_exhaustive
    from shieldkit.verify.permissive import most_permissive_table

    raw = most_permissive_table(ISR, 2).to_json()
    frozen = tmp_path / "frozen.json"
    frozen.write_text(json.dumps(raw))
    moving = tmp_path / "moving.json"
    moving.write_text(json.dumps({**raw, "env_config": {"freeze_on_goal": False}}))
    assert verify_exhaustive(load_shield(frozen)).certified
    # The same sets let an agent on its goal be walked into once it may move again.
    result = verify_exhaustive(load_shield(moving))
    assert not result.constraint1_holds and result.violations_total == 8


def test_a_relative_layout_path_is_read_from_the_tables_folder_from_any_cwd(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder = tmp_path / "tables"
    folder.mkdir()
    (folder / "tiny.txt").write_text("0..\n.#.\n..1\n")
    (folder / "tiny.json").write_text(json.dumps(table(layout="tiny.txt", states=[])))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    # A decoy of the same name in the working directory: another map of another size.
    (elsewhere / "tiny.txt").write_text("0...\n....\n...1\n")
    monkeypatch.chdir(elsewhere)
    shield = load_shield(Path("..") / "tables" / "tiny.json")
    assert shield.meta.layout == "tiny.txt" and shield.meta.layout_text == "0..\n.#.\n..1\n"
    assert shield.meta.obs_dim == 2 * (3 + 3)
