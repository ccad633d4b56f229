"""Learning a local-view shield: labels, losses, the exception table, cegis to a certificate."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from shieldkit.cli import main
from shieldkit.envs.gridworld import load_layout
from shieldkit.envs.local_view import ViewSpec
from shieldkit.errors import ShieldFileError
from shieldkit.local_learning import (
    LocalData,
    LocalLearnConfig,
    collect_gridworld,
    compositional_counterexamples,
    label_transitions,
    learn_local_shield,
    local_safety_loss,
)
from shieldkit.local_shield import METADATA_KEY, LearnedLocalShield
from shieldkit.shield_io import load_shield

ISR = load_layout("isr")


def test_a_colliding_agent_is_unsafe_a_free_one_safe_and_a_frozen_one_gives_no_row() -> None:
    codes = np.array([[10, 20, 30]])
    actions = np.array([[4, 3, 1]])
    data = label_transitions(
        codes,
        actions,
        colliding=np.array([[True, True, False]]),
        frozen=np.array([[False, True, False]]),
    )
    rows = {
        (int(c), int(a)): (u, s)
        for c, a, u, s in zip(data.codes, data.actions, data.unsafe, data.safe)
    }
    assert rows == {(10, 4): (1.0, 0.0), (30, 1): (0.0, 1.0)}


def test_aggregated_rows_give_the_mean_of_their_transitions_l_f() -> None:
    f = torch.tensor([0.3])
    got = local_safety_loss(f, torch.tensor([0.25]), 0.01)
    want = 0.25 * (0.3 - 0.01) ** 2 + 0.75 * (0.3 - 1.0) ** 2
    assert float(got) == pytest.approx(want)


def test_random_play_on_isr_labels_some_actions_unsafe_and_counts_every_moving_agent_step() -> None:
    data = collect_gridworld(ISR, 3, 400, num_envs=8, seed=1)
    assert data.unsafe.sum() > 0 and data.safe.sum() > 0
    assert data.transitions <= 400 * 3


def test_an_exception_table_overrides_the_networks_sets_and_survives_save_and_load(
    tmp_path: Path,
) -> None:
    shield = LearnedLocalShield(ViewSpec(), (8,), layout=ISR, seed=0)
    code = int(shield.view_codes(ISR, np.array([[[1, 1], [1, 2]]]))[0, 0])
    shield.exceptions[code] = 0b00001  # stay only
    assert shield.allowed_for_views(np.array([code])).tolist() == [
        [True, False, False, False, False]
    ]
    loaded = load_shield(shield.save(tmp_path / "s.safetensors"))
    assert isinstance(loaded, LearnedLocalShield)
    assert loaded.exceptions == {code: 1}
    assert loaded.architecture()["exceptions"] == 1


@pytest.mark.parametrize(
    ("exceptions", "message"),
    [
        ({"codes": [-1], "allowed": [[0]]}, "is not a code of the view"),
        ({"codes": [5], "allowed": [[]]}, "allows no action"),
        ({"codes": [5, 5], "allowed": [[0], [0]]}, "twice"),
        ({"codes": [5], "allowed": [[9]]}, "must be"),
        ({"codes": [5]}, "one allowed list per code"),
    ],
)
def test_a_bad_exception_table_is_one_line_naming_it_and_exit_two(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], exceptions: dict, message: str
) -> None:
    path = LearnedLocalShield(ViewSpec(), (8,), layout=ISR, seed=0).save(tmp_path / "s.safetensors")
    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    raw = json.loads(meta[METADATA_KEY])
    raw["exceptions"] = exceptions
    save_file(tensors, str(path), metadata={METADATA_KEY: json.dumps(raw)})
    with pytest.raises(ShieldFileError, match=message):
        load_shield(path)
    capsys.readouterr()
    assert main(["verify", str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_a_learned_local_shield_ends_certified_for_every_k_on_isr_and_its_certificate_rechecks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = LocalData.empty()
    for k in (2, 3, 4):
        data = data.merge(collect_gridworld(ISR, k, 600, num_envs=8, seed=k))
    cfg = LocalLearnConfig(hidden=(16,), train_steps=40, retrain_steps=20, rounds=1, batch_size=128)
    result = learn_local_shield(data, [ISR], cfg)
    assert result.certified and result.results[0].holds
    assert len(compositional_counterexamples(result.shield, ISR).codes) == 0
    path = result.shield.save(tmp_path / "local.safetensors")
    assert main(["verify", str(path), "--certificate-out", str(tmp_path / "cert.json")]) == 0
    assert main(["verify", str(path), "--certificate", str(tmp_path / "cert.json")]) == 0
    assert "re-checked" in capsys.readouterr().out
    # The exhaustive check of K = 2 agrees: no allowed unsafe joint action in any state.
    assert main(["verify", str(path), "--agents", "2", "--json", str(tmp_path / "k.json")]) in (
        0,
        1,
    )
    assert json.loads((tmp_path / "k.json").read_text())["constraint1"]["holds"]
