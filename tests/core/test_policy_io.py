"""``shieldkit.policy_io``: a policy file loads back with no other input (weights and metadata),
from the file or its run directory; anything else is refused in one line naming the file; the
shielded sampler acts only inside the shield's allowed sets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save

from shieldkit.errors import ShieldFileError
from shieldkit.mappo import MappoPolicy
from shieldkit.policy_io import POLICY_FORMAT, load_policy, save_policy, shielded_sampler
from shieldkit.run_dir import POLICY_FILENAME
from shieldkit.shield_io import save_shield
from tests.helpers import isr_learned_shield

AGENTS, OBS, STATE, ACTIONS = 2, 7, 9, 5


def policy(seed: int = 0) -> MappoPolicy:
    torch.manual_seed(seed)
    return MappoPolicy(AGENTS, OBS, STATE, ACTIONS, hidden=(8, 8))


def saved(path: Path, net: MappoPolicy | None = None) -> Path:
    save_policy(
        net or policy(), path, env_id="gridworld", layout="isr", method="igs", env_steps=1200
    )
    return path


def test_a_saved_policy_loads_back_with_its_weights_and_metadata(tmp_path: Path) -> None:
    original = policy()
    loaded, meta = load_policy(saved(tmp_path / POLICY_FILENAME, original))
    assert meta == {
        "format": POLICY_FORMAT, "env_id": "gridworld", "layout": "isr", "agents": AGENTS,
        "obs_dim": OBS, "state_dim": STATE, "num_actions": ACTIONS, "hidden": [8, 8],
        "method": "igs", "env_steps": 1200,
    }  # fmt: skip
    for (name, a), (_, b) in zip(original.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), name
    # A run directory stands for its policy file.
    again, _ = load_policy(tmp_path)
    assert all(torch.equal(a, b) for a, b in zip(loaded.parameters(), again.parameters()))


def _write(path: Path, tensors: dict[str, torch.Tensor], meta: object) -> Path:
    path.write_bytes(save(tensors, metadata={"shieldkit": json.dumps(meta)}))
    return path


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("a shield", "not a shieldkit policy file"),
        ("no metadata", "not a shieldkit policy file"),
        ("negative size", "invalid policy metadata"),
        ("zero hidden", "invalid policy metadata"),
        ("other sizes", "weights do not match the metadata"),
        ("truncated", "corrupted policy file"),
    ],
)
def test_a_file_that_is_not_this_policy_is_refused_in_one_line_naming_it(
    tmp_path: Path, damage: str, message: str
) -> None:
    good = saved(tmp_path / "good.safetensors")
    tensors = {n: t.contiguous() for n, t in policy().state_dict().items()}
    meta = json.loads(json.dumps({"format": POLICY_FORMAT, "agents": AGENTS, "obs_dim": OBS,
                                  "state_dim": STATE, "num_actions": ACTIONS, "hidden": [8, 8]}))  # fmt: skip
    path = tmp_path / "bad.safetensors"
    if damage == "a shield":
        save_shield(isr_learned_shield(hidden=(8,)), path)
    elif damage == "no metadata":
        path.write_bytes(save(tensors))
    elif damage == "negative size":
        _write(path, tensors, {**meta, "obs_dim": -1})
    elif damage == "zero hidden":
        _write(path, tensors, {**meta, "hidden": [8, 0]})
    elif damage == "other sizes":
        _write(path, tensors, {**meta, "obs_dim": OBS + 1})
    else:
        path.write_bytes(good.read_bytes()[:-40])
    with pytest.raises(ShieldFileError, match=message) as info:
        load_policy(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_the_shielded_sampler_acts_only_inside_the_allowed_sets_and_repeats_under_its_seed() -> (
    None
):
    shield = isr_learned_shield(hidden=(8,))
    obs_dim = shield.meta.obs_dim
    net = MappoPolicy(AGENTS, obs_dim, obs_dim, ACTIONS, hidden=(8,))
    obs = np.random.default_rng(0).integers(0, 2, (64, AGENTS, obs_dim)).astype(np.uint8)
    allowed = shield.allowed(obs)
    first = shielded_sampler(net, shield, seed=3)(obs)
    assert first.shape == (64, AGENTS) and first.dtype == np.int64
    assert allowed[np.arange(64)[:, None], np.arange(AGENTS)[None], first].all()
    assert np.array_equal(shielded_sampler(net, shield, seed=3)(obs), first)
