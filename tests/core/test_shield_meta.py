"""``shieldkit.shield_meta``: a shield's self-description survives its JSON for any valid value,
each bad field is refused in one line naming it, and ``fit_problems`` says why a shield does not
fit an environment."""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.errors import ShieldFileError, ShieldkitError
from shieldkit.shield_meta import ShieldMeta, fit_problems

META = ShieldMeta(
    env_id="gridworld", layout="isr", layout_text="0.\n.1\n", agents=2, num_actions=5,
    obs_dim=12, state_dim=12, env_config={"freeze_on_goal": True},
    architecture={"hidden": [16, 16], "posact": "softplus"},
)  # fmt: skip

JSON_VALUE = st.one_of(
    st.integers(-(2**31), 2**31), st.booleans(), st.text(max_size=5), st.floats(allow_nan=False)
)


@given(
    env_id=st.sampled_from(["gridworld", "overcooked", "fleet"]),
    layout=st.one_of(st.none(), st.text(max_size=12)),
    layout_text=st.one_of(st.none(), st.text(max_size=40)),
    sizes=st.tuples(*[st.integers(1, 10_000)] * 3),
    state_dim=st.integers(0, 10_000),
    threshold=st.floats(0.01, 0.99),
    env_config=st.dictionaries(st.text(max_size=6), JSON_VALUE, max_size=4),
    hidden=st.lists(st.integers(1, 4096), min_size=1, max_size=4),
)
def test_any_valid_description_survives_its_json(
    env_id: str,
    layout: str | None,
    layout_text: str | None,
    sizes: tuple[int, int, int],
    state_dim: int,
    threshold: float,
    env_config: dict[str, Any],
    hidden: list[int],
) -> None:
    agents, actions, obs_dim = sizes
    meta = ShieldMeta(
        env_id, layout, layout_text, agents, actions, obs_dim, state_dim, threshold, env_config,
        {"hidden": hidden, "posact": "softplus"},
    )  # fmt: skip
    assert ShieldMeta.from_json(meta.to_json()) == meta


def test_an_infinite_config_value_survives_its_json() -> None:
    meta = dataclasses.replace(META, env_config={"bonus_value": float("inf")})
    assert ShieldMeta.from_json(meta.to_json()).env_config == {"bonus_value": float("inf")}


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("format", "shieldkit.shield/0", "unsupported shield format"),
        ("env_id", 3, "field env_id has a wrong type"),
        ("layout", 1, "field layout has a wrong type"),
        ("agents", True, "field agents has a wrong type"),
        ("agents", 2.0, "field agents has a wrong type"),
        ("obs_dim", 2**70, "field obs_dim is too large"),
        ("num_actions", 0, "field num_actions must be positive"),
        ("agents", -1, "field agents must be positive"),
        ("state_dim", -1, "state_dim or threshold out of range"),
        ("threshold", 1.0, "state_dim or threshold out of range"),
        ("threshold", 0, "state_dim or threshold out of range"),
        ("threshold", "0.5", "field threshold has a wrong type"),
        ("env_config", [], "field env_config has a wrong type"),
        ("architecture", {"hidden": [8, 0], "posact": "softplus"}, "architecture.hidden"),
        ("architecture", {"hidden": "8", "posact": "softplus"}, "architecture.hidden"),
        ("architecture", {"hidden": [8], "posact": "relu"}, "unsupported posact 'relu'"),
    ],
)
def test_each_bad_field_is_refused_in_one_line_naming_the_source_and_the_field(
    field: str, value: Any, message: str
) -> None:
    raw = json.loads(META.to_json())
    raw[field] = value
    with pytest.raises(ShieldFileError, match=message) as info:
        ShieldMeta.from_dict(raw, "s.safetensors")
    assert str(info.value).startswith("s.safetensors: ") and "\n" not in str(info.value)


def test_missing_fields_are_named_and_a_non_object_is_refused() -> None:
    raw = json.loads(META.to_json())
    del raw["obs_dim"], raw["agents"]
    with pytest.raises(ShieldFileError, match="metadata lacks agents, obs_dim"):
        ShieldMeta.from_dict(raw)
    with pytest.raises(ShieldFileError, match="not a JSON object"):
        ShieldMeta.from_json("[1, 2]", "s.safetensors")
    with pytest.raises(ShieldFileError, match=r"s\.safetensors"):
        ShieldMeta.from_json("{", "s.safetensors")


def test_a_value_that_is_not_json_cannot_be_written() -> None:
    with pytest.raises(ShieldkitError, match="not JSON-serialisable"):
        dataclasses.replace(META, env_config={"x": object()}).to_json()


def test_fit_problems_name_what_the_shield_is_for_and_skip_what_is_not_asked() -> None:
    assert fit_problems(META, env_id="gridworld", agents=2, obs_dim=12, num_actions=5) == []
    assert fit_problems(META) == []
    assert fit_problems(META, env_id="overcooked", agents=3, obs_dim=7, num_actions=6) == [
        "environment 'gridworld', not 'overcooked'",
        "2 agents, not 3",
        "observation size 12, not 7",
        "5 actions, not 6",
    ]
    assert fit_problems(META, agents=2, obs_dim=13) == ["observation size 12, not 13"]
