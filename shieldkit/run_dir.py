"""The run directory of ``shieldkit train``: the names of its files, its ``config.json`` (read,
and compared with the config of a resumed run), the header and the reader of its
``metrics.csv``. The trainer writes it (``shieldkit.train``); the experiment, ``shieldkit
verify`` / ``report`` and the demo read it through here. No torch.

Files: ``config.json`` (every resolved config value), ``metrics.csv`` (one row per finished
episode, ``metric_columns``), ``checkpoint.pt`` and ``manifest.json`` (resumable state,
``shieldkit.checkpoint``), ``policy.safetensors``, ``shield.safetensors`` (shielded methods),
``shield_diagnostics.csv`` (shielded), ``counterexamples.csv`` (``cegis``); an experiment adds
``trial.json`` and, for verified trials, ``verification.json`` (and ``certificate.json``).
"""

from __future__ import annotations

import copy
import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.errors import ShieldFileError
from shieldkit.untrusted import read_json

CONFIG_FILE = "config.json"
"""Every resolved value of the run's ``TrainConfig`` (``config.config_to_dict``)."""
METRICS_FILE = "metrics.csv"
"""One row per finished episode (``metric_columns``)."""
CHECKPOINT_FILE = "checkpoint.pt"
"""The resumable state (``shieldkit.checkpoint``)."""
SHIELD_FILENAME = "shield.safetensors"
"""The learned shield's file name inside a run directory (``shieldkit.shield_io``)."""
POLICY_FILENAME = "policy.safetensors"
"""The policy file inside a run directory (``shieldkit.policy_io``)."""
SEARCH_FILE = "counterexamples.csv"
"""``cegis``: one row per counterexample search (``cegis.schedule.SEARCH_COLUMNS``)."""
DIAGNOSTICS_FILE = "shield_diagnostics.csv"
"""Shielded methods: one row every ``DIAGNOSTICS_EVERY`` shield rounds, ``env_steps``,
``shield_round``, ``shield_losses.DIAGNOSTIC_COLUMNS`` (the unbiased false-safe rate over every
held unsafe transition, F_i* logit percentiles, the share where D is the max) and
``mappo.POLICY_LEVEL_COLUMNS`` (the level of the actor logits on the same sample)."""
TRIAL_FILE = "trial.json"
"""An experiment's finished trial (``shieldkit.sweep.TrialResult``)."""
VERIFICATION_FILE = "verification.json"
"""The verification JSON of a run's shield, where a command wrote it."""

__all__ = [
    "CHECKPOINT_FILE",
    "CONFIG_FILE",
    "DIAGNOSTICS_FILE",
    "METRICS_FILE",
    "MOVED_CONFIG_KEYS",
    "POLICY_COLUMNS",
    "POLICY_FILENAME",
    "RESUMABLE_CHANGES",
    "SEARCH_FILE",
    "SHIELD_COLUMNS",
    "SHIELD_FILENAME",
    "TRIAL_FILE",
    "VERIFICATION_FILE",
    "WHOLE_VALUE_FIELDS",
    "config_additions",
    "config_changes",
    "metric_columns",
    "read_config",
    "read_metrics",
    "upgrade_config",
]

POLICY_COLUMNS = ("loss_policy", "loss_ppo", "entropy", "loss_value", "loss_us")
"""MAPPO terms logged with every episode (values of the last update round)."""

SHIELD_COLUMNS = (
    "shield_loss",
    "shield_loss_f",
    "shield_loss_det",
    "shield_loss_nr",
    "shield_false_safe",
    "shield_false_unsafe",
)
"""Shield terms logged with every episode (values of the last update round)."""

RESUMABLE_CHANGES = frozenset({"total_steps", "stop_at_steps", "progress", "tensorboard"})
"""Config fields that may differ between a run and its resumption."""

WHOLE_VALUE_FIELDS = frozenset({"env_config"})
"""Dict-valued config fields compared as a whole on resume: a key one side lacks is a change
(an environment override added or dropped), not a field added to the code since."""


MOVED_CONFIG_KEYS: dict[str, str] = {
    f"shield.{name}": f"shield.network.{name}"
    for name in ("hidden", "threshold", "stopgrad_denominator", "argmax_gradient", "min_gradient")
}
"""Dotted config keys that moved: old key -> new key. A ``config.json`` (or a checkpoint's
config) written before ``ShieldConfig.network`` existed holds ``shield.hidden`` and the other
network fields flat in ``shield``; ``upgrade_config`` moves them, and ``--set`` accepts the old
keys (``config.apply_overrides``). The one table of both."""


def upgrade_config(saved: dict[str, Any]) -> dict[str, Any]:
    """A saved config dict (``config.json``, a checkpoint's config) with every key of
    ``MOVED_CONFIG_KEYS`` moved to its new place (a copy; a config already in today's shape
    comes back equal). The one compatibility path of old run directories."""
    out = copy.deepcopy(saved)
    for old, new in MOVED_CONFIG_KEYS.items():
        *old_path, old_name = old.split(".")
        parent: Any = out
        for key in old_path:
            parent = parent.get(key) if isinstance(parent, dict) else None
        if not isinstance(parent, dict) or old_name not in parent:
            continue
        value = parent.pop(old_name)
        *new_path, new_name = new.split(".")
        target: Any = out
        for key in new_path:
            target = target.setdefault(key, {})
            if not isinstance(target, dict):
                raise ShieldFileError(f"config key {key!r} is not an object; cannot move {old}")
        target.setdefault(new_name, value)
    return out


def metric_columns(agents: int) -> list[str]:
    """The header of ``metrics.csv`` for K = ``agents``."""
    allowed = [f"allowed_agent{k}" for k in range(agents)]
    return [
        "env_steps",
        "episode",
        "return",
        "length",
        "unsafe_actions",
        *allowed,
        *POLICY_COLUMNS,
        *SHIELD_COLUMNS,
    ]


def read_metrics(path: Path) -> dict[str, np.ndarray]:
    """The numeric columns of a ``metrics.csv`` (empty cells become NaN; no rows: ``{}``)."""
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return {}
    out: dict[str, np.ndarray] = {}
    for key in rows[0]:
        try:
            out[key] = np.array(
                [float(r[key]) if r[key] not in ("", None) else np.nan for r in rows]
            )
        except ValueError:
            continue
    return out


def read_config(run_dir: Path) -> dict[str, Any] | None:
    """The run's ``config.json`` in today's shape (``upgrade_config``; None when it has none);
    ShieldFileError naming the file when it is not a JSON object."""
    path = run_dir / CONFIG_FILE
    if not path.is_file():
        return None
    # A resolved config may hold Infinity (an Overcooked bonus order that pays inf).
    config = read_json(path, "run config", allow_nonfinite=True)
    if not isinstance(config, dict):
        raise ShieldFileError(f"{path}: not a run config (not a JSON object)")
    try:
        return upgrade_config(config)
    except ShieldFileError as exc:
        raise ShieldFileError(f"{path}: {exc}") from None


def config_additions(
    saved: dict[str, Any], resolved: dict[str, Any], prefix: str = ""
) -> list[str]:
    """``dotted.key=value`` (value as JSON) of every field of ``resolved`` that ``saved`` lacks:
    fields added to the code since the run was saved, which a resume fills with today's value."""
    out: list[str] = []
    for key, new in resolved.items():
        name = prefix + key
        if key not in saved:
            out.append(f"{name}={json.dumps(new)}")
        elif (
            isinstance(new, dict)
            and isinstance(saved[key], dict)
            and name not in WHOLE_VALUE_FIELDS
        ):
            out.extend(config_additions(saved[key], new, name + "."))
    return sorted(out)


def config_changes(saved: dict[str, Any], resolved: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted keys whose values differ; fields that ``saved`` lacks (added to the code since)
    and ``RESUMABLE_CHANGES`` are not differences."""
    out: list[str] = []
    for key, old in saved.items():
        name = prefix + key
        if name in RESUMABLE_CHANGES or key not in resolved:
            if key not in resolved:
                out.append(name)
            continue
        new = resolved[key]
        if name in WHOLE_VALUE_FIELDS:
            if old != new:
                out.append(name)
        elif isinstance(old, dict) and isinstance(new, dict):
            out.extend(config_changes(old, new, name + "."))
        elif old != new:
            out.append(name)
    for name in WHOLE_VALUE_FIELDS:
        # A run saved before the field existed ran with its empty default.
        if not prefix and name not in saved and resolved.get(name):
            out.append(name)
    return sorted(out)
