"""``shieldkit.cegis.search``: one entry point for both environments' searches."""

from __future__ import annotations

import types

import pytest

from shieldkit.cegis.search import search
from shieldkit.errors import ShieldkitError


def test_an_environment_without_a_counterexample_search_is_refused_naming_it() -> None:
    env = types.SimpleNamespace(env_id="fleet")
    with pytest.raises(ShieldkitError, match="no counterexample search for environment 'fleet'"):
        search(object(), env, None, 10)  # type: ignore[arg-type]
