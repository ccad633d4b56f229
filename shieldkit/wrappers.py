"""Deprecated old name of ``shieldkit.masking`` (the PettingZoo action-mask wrapper): it
re-exports that module's names, with a DeprecationWarning, until 0.2."""

from __future__ import annotations

import warnings

from shieldkit.masking import ShieldedParallelEnv, check_shield_fits_env, shield_meta_for_env

__all__ = ["ShieldedParallelEnv", "check_shield_fits_env", "shield_meta_for_env"]

warnings.warn(
    "shieldkit.wrappers is deprecated: import from shieldkit.masking (removed in 0.2)",
    DeprecationWarning,
    stacklevel=2,
)
