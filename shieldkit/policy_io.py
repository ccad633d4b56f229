"""Saving and loading a trained MAPPO policy (``policy.safetensors``), and running it under a
shield.

A policy file holds the actor and critic weights and JSON metadata (``shieldkit.policy/1``:
env, layout, agents, obs_dim, state_dim, num_actions, hidden, method, env_steps), written by
``save_policy`` (``shieldkit train``). Loading never runs code. ``shielded_sampler`` turns a policy and a
shield into the rollout function the sampled audit uses: the deployed system, the policy's
actions restricted to H_i(s).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from safetensors.torch import save

from shieldkit.errors import ShieldFileError
from shieldkit.fileio import atomic_write_bytes
from shieldkit.mappo import MappoPolicy, sample_actions
from shieldkit.run_dir import POLICY_FILENAME
from shieldkit.shield_io import (
    assign_weights,
    check_dtypes,
    load_weights,
    read_file,
    read_safetensors_header,
)
from shieldkit.shield_meta import Shield
from shieldkit.untrusted import parse_json, small_int

POLICY_FORMAT = "shieldkit.policy/1"
"""The ``format`` entry of a policy file's metadata."""


_METADATA_KEY = "shieldkit"


def save_policy(
    policy: MappoPolicy,
    path: str | os.PathLike[str],
    *,
    env_id: str,
    layout: str,
    method: str,
    env_steps: int,
) -> None:
    """Write ``policy`` (actor and critic weights plus the ``POLICY_FORMAT`` metadata) to
    ``path``, atomically."""
    tensors = {n: t.detach().contiguous() for n, t in policy.state_dict().items()}
    meta = {
        "format": POLICY_FORMAT,
        "env_id": env_id,
        "layout": layout,
        "agents": policy.agents,
        "obs_dim": policy.obs_dim,
        "state_dim": policy.state_dim,
        "num_actions": policy.num_actions,
        "hidden": list(policy.hidden),
        "method": method,
        "env_steps": env_steps,
    }
    atomic_write_bytes(path, save(tensors, metadata={_METADATA_KEY: json.dumps(meta)}))


def load_policy(path: str | os.PathLike[str]) -> tuple[MappoPolicy, dict[str, Any]]:
    """The policy at ``path`` (a policy file or a run directory) and its metadata.

    Raises ShieldFileError with one clear line for a missing, truncated, corrupted or foreign
    file, or weights that do not fit the metadata.
    """
    p, data = read_file(path, POLICY_FILENAME, "policy")
    header = read_safetensors_header(p, data, what="policy")
    metadata = header.get("__metadata__")
    raw = metadata.get(_METADATA_KEY) if isinstance(metadata, dict) else None
    meta = parse_json(raw, str(p), "policy file", part="metadata") if isinstance(raw, str) else None
    if not isinstance(meta, dict) or meta.get("format") != POLICY_FORMAT:
        raise ShieldFileError(f"{p}: not a shieldkit policy file (no {POLICY_FORMAT} metadata)")
    sizes: list[Any] = [meta.get(k) for k in ("agents", "obs_dim", "state_dim", "num_actions")]
    hidden: Any = meta.get("hidden")
    if (
        not all(small_int(n) and n >= 0 for n in sizes)
        or not isinstance(hidden, list)
        or not all(small_int(h) and h > 0 for h in hidden)
    ):
        raise ShieldFileError(
            f"{p}: invalid policy metadata (agents, obs_dim, state_dim, num_actions and hidden "
            "must be integers of a network's size)"
        )
    check_dtypes(header, p, "policy")
    try:
        with torch.device("meta"):
            agents, obs_dim, state_dim, actions = sizes
            policy = MappoPolicy(agents, obs_dim, state_dim, actions, hidden)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ShieldFileError(f"{p}: invalid policy metadata ({exc})") from None
    assign_weights(policy, load_weights(data, p, "policy"), p)
    return policy, meta


def shielded_sampler(
    policy: MappoPolicy, shield: Shield, seed: int = 0
) -> Callable[[np.ndarray], np.ndarray]:
    """``obs [B, K, obs_dim] -> actions int64 [B, K]``: each agent samples from its actor,
    restricted to H_i(s) of ``shield`` (pre-posed shielding, as in training)."""
    generator = torch.Generator().manual_seed(seed)

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            logits = policy.actors(torch.from_numpy(np.asarray(obs)).float())
            mask = torch.from_numpy(np.asarray(shield.allowed(obs), dtype=bool))
            actions, _ = sample_actions(logits, mask, generator)
        out: np.ndarray = actions.numpy()
        return out

    return act
