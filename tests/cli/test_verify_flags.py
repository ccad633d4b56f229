"""Flags that do not apply are refused with a hint, never silently ignored."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from shieldkit.errors import ShieldkitError
from shieldkit.shield_meta import ShieldMeta
from shieldkit.table import stay_only
from shieldkit.verify.command import verify_shield


class OvercookedShield:
    """Only the metadata of an Overcooked shield: the refusal comes before any evaluation."""

    meta = dataclasses.replace(stay_only("isr", 2).meta, env_id="overcooked", layout="cramped_room")

    def safety(self, obs: np.ndarray) -> np.ndarray:
        raise AssertionError("not evaluated")

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        raise AssertionError("not evaluated")


@pytest.mark.parametrize("method", ["z3", "both"])
def test_z3_or_both_on_an_overcooked_shield_is_refused_with_a_hint(method: str) -> None:
    assert isinstance(OvercookedShield.meta, ShieldMeta)
    with pytest.raises(ShieldkitError, match=f"--method {method} needs a finite gridworld"):
        verify_shield(OvercookedShield(), method)
