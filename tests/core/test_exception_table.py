"""Exception tables (``shieldkit.exception_table``): the listed states take the table's sets,
every other state keeps the base shield's; bad tables are refused in one line; the tensors
and metadata a shield file stores split back into the table or are refused."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from shieldkit.envs.gridworld import NUM_ACTIONS, encode_obs, enumerate_states, load_layout
from shieldkit.errors import ShieldFileError, ShieldkitError
from shieldkit.exception_table import (
    ALLOWED_TENSOR,
    EXCEPTIONS_FORMAT,
    METADATA_KEY,
    STATES_TENSOR,
    ExceptionShield,
    split_exception_tensors,
)
from shieldkit.table import stay_only
from tests.helpers import isr_learned_shield

ISR = load_layout("isr")
STATES = enumerate_states(ISR, 2)
OBS = encode_obs(ISR, STATES)
BASE = isr_learned_shield(hidden=(16, 16))


def table(rows: np.ndarray, seed: int = 0) -> ExceptionShield:
    allowed = np.random.default_rng(seed).random((len(rows), 2, NUM_ACTIONS)) < 0.5
    return ExceptionShield(BASE, ISR, STATES[rows], allowed)


@settings(max_examples=25)
@given(seed=st.integers(0, 2**32 - 1), count=st.integers(0, 60))
def test_the_listed_states_take_the_tables_sets_and_every_other_state_keeps_the_bases(
    seed: int, count: int
) -> None:
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(STATES), size=count, replace=False)
    sets = rng.random((count, 2, NUM_ACTIONS)) < 0.5
    shield = ExceptionShield(BASE, ISR, STATES[rows], sets)
    allowed, base = shield.allowed(OBS), BASE.allowed(OBS)
    listed = np.zeros(len(STATES), dtype=bool)
    listed[rows] = True
    assert np.array_equal(allowed[~listed], base[~listed])
    assert np.array_equal(allowed[rows], sets)
    safety = shield.safety(OBS)
    assert np.array_equal(safety[listed], allowed[listed].astype(np.float32))
    assert np.array_equal(safety[~listed], BASE.safety(OBS)[~listed])
    found, index = shield.match(OBS)
    assert np.array_equal(np.sort(found), np.sort(rows))
    assert np.array_equal(shield.states[index], STATES[found])


def test_the_order_the_states_are_listed_in_changes_nothing() -> None:
    rows = np.arange(0, 400, 7)
    allowed = np.random.default_rng(1).random((len(rows), 2, NUM_ACTIONS)) < 0.5
    order = np.random.default_rng(2).permutation(len(rows))
    first = ExceptionShield(BASE, ISR, STATES[rows], allowed)
    again = ExceptionShield(BASE, ISR, STATES[rows][order], allowed[order])
    assert np.array_equal(first.allowed(OBS), again.allowed(OBS))
    assert first.meta == BASE.meta and again.meta == BASE.meta


def test_an_empty_table_is_the_base_shield() -> None:
    empty = table(np.zeros(0, dtype=np.int64))
    assert np.array_equal(empty.allowed(OBS), BASE.allowed(OBS))
    assert empty.match(OBS)[0].shape == (0,)


def test_a_table_over_a_table_shield_overrides_it_and_has_no_parameters() -> None:
    stay = stay_only(ISR, 2)
    every = np.ones((1, 2, NUM_ACTIONS), dtype=bool)
    shield = ExceptionShield(stay, ISR, STATES[:1], every)
    assert shield.allowed(OBS[:1]).all() and not shield.allowed(OBS[1:])[..., 1:].any()
    assert list(shield.parameters()) == []
    assert len(list(ExceptionShield(BASE, ISR, STATES[:1], every).parameters())) > 0


@pytest.mark.parametrize(
    ("states", "allowed", "message"),
    [
        (STATES[:3], np.ones((2, 2, NUM_ACTIONS)), "as many allowed sets as states"),
        (np.array([[[0, 0], [20, 1]]]), np.ones((1, 2, NUM_ACTIONS)), "off the isr grid"),
        (np.array([[[-1, 0], [1, 1]]]), np.ones((1, 2, NUM_ACTIONS)), "off the isr grid"),
        (STATES[[4, 4]], np.ones((2, 2, NUM_ACTIONS)), "lists a state twice"),
    ],
)
def test_a_bad_table_is_refused_in_one_line(
    states: np.ndarray, allowed: np.ndarray, message: str
) -> None:
    with pytest.raises(ShieldkitError, match=message) as info:
        ExceptionShield(BASE, ISR, states, allowed)
    assert "\n" not in str(info.value)


def test_a_table_needs_a_gridworld_shield_and_gridworld_observations() -> None:
    class Kitchen:
        meta = dataclasses.replace(BASE.meta, env_id="overcooked")

    with pytest.raises(ShieldkitError, match="for gridworld shields"):
        ExceptionShield(Kitchen(), ISR, STATES[:1], np.ones((1, 2, NUM_ACTIONS)))
    with pytest.raises(ShieldkitError, match="exception table: "):
        table(np.arange(3)).allowed(np.zeros_like(OBS[:2]))  # no agent on any cell


# -- what a shield file stores ----------------------------------------------------------------


def stored(shield: ExceptionShield) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    tensors = {name: torch.from_numpy(value) for name, value in shield.tensors().items()}
    tensors["net.weight"] = torch.zeros(2)
    return tensors, {METADATA_KEY: shield.metadata()}


def test_the_stored_table_splits_back_into_the_networks_tensors_and_the_table() -> None:
    shield = table(np.arange(0, 100, 9))
    assert shield.tensors()[STATES_TENSOR].dtype == np.int64
    assert shield.tensors()[ALLOWED_TENSOR].dtype == np.uint8
    assert json.loads(shield.metadata()) == {"format": EXCEPTIONS_FORMAT, "states": 12}
    tensors, metadata = stored(shield)
    rest, split = split_exception_tensors(tensors, metadata, "s.safetensors")
    assert set(rest) == {"net.weight"} and split is not None
    assert np.array_equal(split[0], shield.states) and np.array_equal(split[1], shield.overrides)
    plain = {"net.weight": torch.zeros(2)}
    assert split_exception_tensors(plain, {}, "s.safetensors") == (plain, None)


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("format", "unsupported exception table format"),
        ("no tensor", "tensors are missing"),
        ("count", "wrong shapes"),
        ("not 0/1", "not 0/1"),
        ("not json", "exception table metadata"),
    ],
)
def test_a_stored_table_that_disagrees_with_its_metadata_is_refused_naming_the_file(
    damage: str, message: str
) -> None:
    tensors, metadata = stored(table(np.arange(5)))
    if damage == "format":
        metadata[METADATA_KEY] = json.dumps({"format": "shieldkit.exceptions/0", "states": 5})
    elif damage == "no tensor":
        del tensors[ALLOWED_TENSOR]
    elif damage == "count":
        metadata[METADATA_KEY] = json.dumps({"format": EXCEPTIONS_FORMAT, "states": 6})
    elif damage == "not 0/1":
        tensors[ALLOWED_TENSOR] = tensors[ALLOWED_TENSOR] * 2 + 1
    else:
        metadata[METADATA_KEY] = "{"
    with pytest.raises(ShieldFileError, match=message) as info:
        split_exception_tensors(tensors, metadata, "repaired.safetensors")
    assert "repaired.safetensors" in str(info.value) and "\n" not in str(info.value)
