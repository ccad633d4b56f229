"""The training config: presets as typed values, ``--set`` overrides (new and old key names),
the ``config.json`` round trip, the one compatibility path of old run directories, and bad
values through the CLI."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.cli import build_parser, main
from shieldkit.config import (
    CI,
    METHODS,
    PAPER,
    PRESETS,
    QUICK,
    Preset,
    TrainConfig,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    preset_config,
)
from shieldkit.contract import DEFAULT_PRESET
from shieldkit.errors import ShieldkitError
from shieldkit.run_dir import MOVED_CONFIG_KEYS, upgrade_config
from shieldkit.shield import ShieldConfig, ShieldNetConfig
from tests.helpers import flat_config, one_line_error

OLD_CONFIG = (
    Path(__file__).resolve().parents[1] / "fixtures" / "runs" / "ci-isr-shielded-config.json"
)
"""config.json of a ci ISR run written before ``ShieldConfig.network`` existed (flat
``shield.hidden``, ``shield.threshold``, ...)."""

DOMAINS = ("gridworld", "overcooked")


def differing_keys(a: TrainConfig, b: TrainConfig) -> set[str]:
    left, right = flat_config(config_to_dict(a)), flat_config(config_to_dict(b))
    return {key for key in left if left[key] != right[key]}


# -- presets --------------------------------------------------------------------------------


def test_the_paper_preset_holds_the_papers_hyperparameters_and_is_the_default_config() -> None:
    m, s = PAPER.mappo, PAPER.shield
    assert (m.clip, m.gae_lambda, m.gamma, m.entropy_coef) == (0.1, 0.95, 1.0, 0.1)
    assert (m.value_coef, m.us_coef, m.lr, m.delta) == (0.01, 0.01, 1e-4, 20.0)
    assert (m.episodes_per_update, m.updates, m.batch_sequences, m.seq_len) == (16, 32, 32, 10)
    assert m.hidden == s.network.hidden == (1024, 1024, 256)
    assert (s.network.threshold, s.network.stopgrad_denominator) == (0.5, True)
    assert (s.update_every, s.updates_per_round, s.batch_sequences, s.sequence_length) == (
        1000,
        10,
        16,
        10,
    )
    assert (s.lr, PAPER.total_steps, PAPER.reward_aug_penalty) == (1e-4, 2_000_000, -100.0)
    assert TrainConfig() == PAPER and PRESETS["paper"].config is PAPER


def test_the_paper_regime_preset_is_the_paper_with_three_named_changes() -> None:
    regime = preset_config("paper-regime", "gridworld")
    assert differing_keys(dataclasses.replace(regime, preset="paper"), PAPER) == {
        "mappo.center_coef",
        "shield.unsafe_fraction",
        "shield.network.stopgrad_denominator",
    }


def test_every_preset_is_a_typed_value_whose_configs_carry_its_name() -> None:
    assert set(PRESETS) == {"paper", "paper-regime", "quick", "ci"}
    for name, preset in PRESETS.items():
        assert isinstance(preset, Preset) and preset.name == name
        for env in DOMAINS:
            for method in (None, *METHODS):
                config = preset_config(name, env, method)
                assert isinstance(config, TrainConfig) and config.preset == name
                assert config.env == env and config.method == (method or "shielded")


def test_quick_differs_by_domain_and_method_in_exactly_the_documented_fields() -> None:
    base = dataclasses.replace(QUICK, env="overcooked")
    assert differing_keys(preset_config("quick", "overcooked"), base) == {"shield.unsafe_fraction"}
    assert preset_config("quick", "overcooked").shield.unsafe_fraction == 1.0
    cegis = preset_config("quick", "overcooked", "cegis")
    assert differing_keys(cegis, preset_config("quick", "overcooked", "shielded")) == {
        "method",
        "counterexamples.pose_configurations",
        "shield.network.min_gradient",
    }
    assert cegis.counterexamples.pose_configurations == 8
    assert cegis.shield.network.min_gradient == "split"
    grid = preset_config("quick", "gridworld", "cegis")
    assert differing_keys(grid, preset_config("quick", "gridworld", "shielded")) == {
        "method",
        "counterexamples.final_repair",
    }
    assert grid.counterexamples.final_repair == 5
    assert preset_config("quick", "gridworld") == QUICK
    for method in METHODS:
        if method != "cegis":
            assert preset_config("quick", "gridworld", method) == dataclasses.replace(
                QUICK, method=method
            )


def test_presets_without_variants_are_their_config_in_every_domain() -> None:
    for name in ("paper", "paper-regime", "ci"):
        for env in DOMAINS:
            assert preset_config(name, env) == dataclasses.replace(PRESETS[name].config, env=env)


def test_a_preset_refuses_a_variant_of_another_preset_or_filed_under_another_key() -> None:
    with pytest.raises(ShieldkitError, match="another preset"):
        Preset("mine", CI)
    with pytest.raises(ShieldkitError, match="another key"):
        Preset("ci", CI, domains={"overcooked": CI})
    with pytest.raises(ShieldkitError, match="another key"):
        Preset("ci", CI, methods={("gridworld", "cegis"): CI})


def test_an_unknown_preset_is_a_clear_error() -> None:
    with pytest.raises(ShieldkitError, match="unknown preset 'fast'"):
        preset_config("fast", "gridworld")


def test_train_and_experiment_default_to_the_one_default_preset_quick() -> None:
    assert DEFAULT_PRESET == "quick" and DEFAULT_PRESET in PRESETS
    parser = build_parser()
    assert parser.parse_args(["train", "gridworld"]).preset == DEFAULT_PRESET
    assert parser.parse_args(["experiment", "paper", "--out", "x"]).preset == DEFAULT_PRESET


# -- --set overrides ------------------------------------------------------------------------


def test_overrides_set_nested_fields_with_their_types() -> None:
    cfg = apply_overrides(
        CI,
        [
            "shield.lr=3e-4",
            "mappo.hidden=64,64",
            "num_envs=8",
            "mappo.max_grad_norm=none",
            "shield.network.hidden=16",
            "shield.network.argmax_gradient=true",
        ],
    )
    assert cfg.shield.lr == 3e-4 and cfg.mappo.hidden == (64, 64) and cfg.num_envs == 8
    assert cfg.mappo.max_grad_norm is None
    assert cfg.shield.network == dataclasses.replace(
        CI.shield.network, hidden=(16,), argmax_gradient=True
    )
    assert apply_overrides(CI, ["mappo.normalize_advantages=false"]).mappo.normalize_advantages is (
        False
    )


@given(
    hidden=st.lists(st.integers(1, 512), min_size=1, max_size=3),
    threshold=st.floats(0.02, 0.98),
    stopgrad=st.booleans(),
    argmax=st.booleans(),
    rule=st.sampled_from(["first", "split"]),
)
def test_the_old_shield_keys_set_the_same_fields_as_the_new_ones(
    hidden: list[int], threshold: float, stopgrad: bool, argmax: bool, rule: str
) -> None:
    values = {
        "hidden": ",".join(map(str, hidden)),
        "threshold": repr(threshold),
        "stopgrad_denominator": str(stopgrad),
        "argmax_gradient": str(argmax),
        "min_gradient": rule,
    }
    old = apply_overrides(CI, [f"shield.{k}={v}" for k, v in values.items()])
    new = apply_overrides(CI, [f"shield.network.{k}={v}" for k, v in values.items()])
    assert old == new
    assert new.shield.network == ShieldNetConfig(tuple(hidden), threshold, stopgrad, argmax, rule)
    assert set(MOVED_CONFIG_KEYS) == {f"shield.{k}" for k in values}


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("mappo.lrr=1", "unknown config key 'mappo.lrr'"),
        ("nope=1", "unknown config key 'nope'"),
        ("num_envs=two", "bad value for num_envs"),
        ("mappo=3", "is a group"),
        ("shield.network=3", "is a group"),
        ("shield.network.width=3", "unknown config key 'shield.network.width'"),
        ("seed", "expects KEY=VALUE"),
        ("method=fast", "unknown method"),
        ("mappo.clip=2", "mappo.clip"),
        ("shield.hidden=0", "hidden sizes must be positive"),
        ("shield.threshold=1.5", "threshold must lie in"),
        ("shield.network.min_gradient=all", "min_gradient must be one of"),
        ("env.horizon=3", "the episode length is --set horizon=N"),
        ("env.cook_time=3", "GridworldConfig has"),
        ("env.unsafe_reward=loud", "bad value for env.unsafe_reward"),
        ("env.unsafe_reward.x=1", "no subfields"),
        ("shield.update_unit=hours", "update_unit must be one of env, vector"),
    ],
)
def test_bad_overrides_raise_a_clear_error(item: str, message: str) -> None:
    with pytest.raises(ShieldkitError, match=message):
        apply_overrides(CI, [item])


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("shield.hidden=0", "hidden sizes must be positive"),
        ("shield.network.threshold=2", "threshold must lie in (0, 1)"),
        ("shield.network.hidden=a,b", "bad value for shield.network.hidden"),
        ("shield.network.size=3", "unknown config key 'shield.network.size'"),
    ],
)
def test_a_bad_shield_value_exits_2_with_one_line_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], item: str, message: str
) -> None:
    out = tmp_path / "run"
    code = main(["train", "gridworld", "--preset", "ci", "--out", str(out), "--set", item])
    assert code == 2
    assert message in one_line_error(capsys)
    assert not out.exists()


def test_an_unknown_preset_on_the_command_line_exits_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["train", "gridworld", "--preset", "fast", "--out", str(tmp_path / "run")])
    assert stop.value.code == 2
    assert "fast" in one_line_error(capsys)
    assert not (tmp_path / "run").exists()


# -- config.json: round trip and old files --------------------------------------------------


@given(
    name=st.sampled_from(sorted(PRESETS)),
    env=st.sampled_from(DOMAINS),
    method=st.sampled_from([None, *METHODS]),
    hidden=st.lists(st.integers(1, 64), min_size=1, max_size=2),
    unsafe_fraction=st.floats(0.0, 1.0),
)
def test_a_config_survives_config_to_dict_then_a_json_file_then_config_from_dict(
    name: str,
    env: str,
    method: str | None,
    hidden: list[int],
    unsafe_fraction: float,
) -> None:
    config = apply_overrides(
        preset_config(name, env, method),
        [
            f"shield.network.hidden={','.join(map(str, hidden))}",
            f"shield.unsafe_fraction={unsafe_fraction!r}",
            "layout=mine.txt",
        ],
    )
    text = json.dumps(config_to_dict(config), indent=2, sort_keys=True)
    assert config_from_dict(json.loads(text)) == config


def test_a_config_file_written_by_training_reads_back_as_its_config(tmp_path: Path) -> None:
    from shieldkit.train import Trainer

    config = dataclasses.replace(CI, layout="isr", total_steps=600, progress=False)
    Trainer(config, tmp_path).close()
    written = json.loads((tmp_path / "config.json").read_text())
    assert written["shield"]["network"]["hidden"] == [32, 32] and "hidden" not in written["shield"]
    assert config_from_dict(written) == config


def test_an_old_config_json_is_upgraded_to_todays_keys_by_one_function() -> None:
    old = json.loads(OLD_CONFIG.read_text())
    assert {"hidden", "threshold"} <= set(old["shield"]) and "network" not in old["shield"]
    new = upgrade_config(old)
    assert new != old and old == json.loads(OLD_CONFIG.read_text())  # a copy, input untouched
    assert "hidden" not in new["shield"] and new["shield"]["network"]["hidden"] == [32, 32]
    moved = {MOVED_CONFIG_KEYS.get(k, k): v for k, v in flat_config(old).items()}
    assert flat_config(new) == moved
    assert upgrade_config(new) == new
    today = config_to_dict(CI)
    assert upgrade_config(today) == today


def test_an_old_config_json_means_the_config_it_was_written_from() -> None:
    old = json.loads(OLD_CONFIG.read_text())
    config = config_from_dict(old)
    assert config == dataclasses.replace(
        CI, layout="isr", total_steps=config.total_steps, progress=config.progress
    )
    assert config.shield == ShieldConfig(
        network=ShieldNetConfig(hidden=(32, 32)), updates_per_round=2, batch_sequences=8
    )


def test_an_old_run_directory_resumes_through_the_cli_and_is_rewritten_in_todays_shape(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    out.mkdir()
    old = json.loads(OLD_CONFIG.read_text())
    (out / "config.json").write_text(OLD_CONFIG.read_text())
    (out / "metrics.csv").write_text("")  # killed before its first checkpoint: a restart
    args = ["train", "gridworld", "--layout", "isr", "--preset", "ci", "--steps", "600",
            "--out", str(out), "--no-progress"]  # fmt: skip
    assert main(args) == 0
    written = json.loads((out / "config.json").read_text())
    assert flat_config(upgrade_config(old)).items() <= flat_config(written).items()
    assert "hidden" not in written["shield"]
    assert "differ" not in capsys.readouterr().err


def test_a_config_dict_with_an_unknown_or_malformed_key_is_refused() -> None:
    good = config_to_dict(CI)
    with pytest.raises(ShieldkitError, match=r"unknown config key 'shield\.network\.width'"):
        config_from_dict({**good, "shield": {**good["shield"], "network": {"width": 3}}})
    with pytest.raises(ShieldkitError, match="'mappo' must be an object"):
        config_from_dict({**good, "mappo": 3})
    with pytest.raises(ShieldkitError, match="hidden sizes must be positive"):
        config_from_dict({**good, "mappo": {**good["mappo"], "hidden": []}})
