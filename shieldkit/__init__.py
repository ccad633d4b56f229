"""shieldkit: learned decentralized safety shields for cooperative multi-agent RL.

The method of "Learned Shields for Multi-Agent Reinforcement Learning": per-agent safety
functions F_i, the Individual-Global-Safe mixing F = max(D, min_i F_i), and a MAPPO trainer
adapted to a shield that changes while it learns; plus exhaustive, z3 and sampled checks of
the learned shield (``shieldkit.verify``).

The public names below are imported on first use, so ``import shieldkit`` stays cheap (no
torch, z3 or PettingZoo until a name that needs them is touched)::

    import shieldkit
    shield = shieldkit.load_shield("runs/demo/repaired.safetensors")
    env = shieldkit.ShieldedParallelEnv(shieldkit.parallel_env("gridworld", layout="isr"), shield)
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_EXPORTS: dict[str, str] = {
    # shields and their files
    "Shield": "shieldkit.shield_meta",
    "ShieldMeta": "shieldkit.shield_meta",
    "LearnedShield": "shieldkit.shield",
    "ShieldConfig": "shieldkit.shield",
    "ShieldNetConfig": "shieldkit.shield",
    "TableShield": "shieldkit.table",
    "table_shield_from_dict": "shieldkit.table",
    "load_shield": "shieldkit.shield_io",
    "save_shield": "shieldkit.shield_io",
    # environments and the PettingZoo action mask
    "make": "shieldkit.envs",
    "parallel_env": "shieldkit.envs",
    "ShieldedParallelEnv": "shieldkit.masking",
    "allow_all": "shieldkit.masking",
    "ShieldedVecEnv": "shieldkit.vector",
    "env": "shieldkit.adapters",
    "check_shield_fits_env": "shieldkit.masking",
    "shield_meta_for_env": "shieldkit.masking",
    # verification (repair: ``from shieldkit.repair import repair``; the name is its module's)
    "verify_shield": "shieldkit.verify.command",
    # errors
    "ShieldkitError": "shieldkit.errors",
    "ShieldFileError": "shieldkit.errors",
}
"""Public name -> the module that defines it (imported when the name is first used)."""

__all__ = [
    "LearnedShield",
    "Shield",
    "ShieldConfig",
    "ShieldFileError",
    "ShieldMeta",
    "ShieldNetConfig",
    "ShieldedParallelEnv",
    "ShieldedVecEnv",
    "ShieldkitError",
    "TableShield",
    "__version__",
    "allow_all",
    "check_shield_fits_env",
    "env",
    "load_shield",
    "make",
    "parallel_env",
    "save_shield",
    "shield_meta_for_env",
    "table_shield_from_dict",
    "verify_shield",
]

if TYPE_CHECKING:
    from shieldkit.adapters import env
    from shieldkit.envs import make, parallel_env
    from shieldkit.errors import ShieldFileError, ShieldkitError
    from shieldkit.masking import (
        ShieldedParallelEnv,
        allow_all,
        check_shield_fits_env,
        shield_meta_for_env,
    )
    from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig
    from shieldkit.shield_io import load_shield, save_shield
    from shieldkit.shield_meta import Shield, ShieldMeta
    from shieldkit.table import TableShield, table_shield_from_dict
    from shieldkit.vector import ShieldedVecEnv
    from shieldkit.verify.command import verify_shield


def __getattr__(name: str) -> Any:
    """Import a public name's module on first use (PEP 562) and cache the name here."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'shieldkit' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """The module's names, the lazy public ones included."""
    return sorted(set(globals()) | set(_EXPORTS))
