"""Vectorized multi-agent environments with ground-truth safety (numpy only, no torch).

``make(env_id, layout=..., agents=K, num_envs=B, seed=...)`` builds a batched ``VecEnv``
(see ``shieldkit.envs.base`` for the contract and the auto-reset semantics);
``parallel_env(...)`` gives a PettingZoo ``ParallelEnv`` view of one environment;
``ENV_SPECS`` (``shieldkit.envs.spec``) holds one ``EnvSpec`` record per environment.
"""

from __future__ import annotations

from typing import Any

from shieldkit.envs.base import VecEnv
from shieldkit.envs.registry import make
from shieldkit.envs.spec import ENV_IDS, ENV_SPECS, EnvSpec, env_spec


def parallel_env(env_id: str, render_mode: str | None = None, **kwargs: Any) -> Any:
    """A PettingZoo ``ParallelEnv`` over one environment of ``make(env_id, **kwargs)``."""
    from shieldkit.envs.pettingzoo_env import VecParallelEnv

    return VecParallelEnv(env_id, render_mode=render_mode, **kwargs)


def describe_envs() -> str:
    """A table of environments, layouts and agent counts (``shieldkit envs``)."""
    from shieldkit.envs.gridworld import BUILTIN_LAYOUTS, load_layout

    rows = [("env", "layout", "agents", "notes")]
    for name in BUILTIN_LAYOUTS:
        lay = load_layout(name)
        rows.append(
            (
                "gridworld",
                name,
                f"1-{lay.max_agents}",
                f"{lay.height}x{lay.width}, {len(lay.floor_cells)} floor cells",
            )
        )
    rows.append(("gridworld", "<file.txt>", "1-#goals", "any layout file ('#', '.', digits)"))
    from shieldkit.envs import overcooked_layout as oc

    for name in oc.BUILTIN_LAYOUTS:
        rows.append(("overcooked", name, "2", oc.layout_summary(oc.load_overcooked_layout(name))))
    for name, why in oc.UNSUPPORTED_REFERENCE_LAYOUTS.items():
        rows.append(("overcooked", name, "-", f"not supported: {why}"))
    rows.append(("overcooked", "<file.layout>", "2", "any reference .layout file"))
    from shieldkit.envs.maps import BUILTIN_MAPS, load_map

    for name in BUILTIN_MAPS:
        grid = load_map(name)
        rows.append(
            (
                "fleet",
                name,
                f"1-{grid.num_free // 2}",
                f"{grid.height}x{grid.width}, {grid.num_free} free cells",
            )
        )
    rows.append(
        ("fleet", "warehouse-L-R-N-h-a", "1-free/2", "generated warehouse (docs/design.md)")
    )
    rows.append(("fleet", "random-H-W-D[-sSEED]", "1-free/2", "random obstacles, D % density"))
    rows.append(("fleet", "<file.map>", "1-free/2", "any MovingAI .map file (+ scenario=.scen)"))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


__all__ = [
    "ENV_IDS",
    "ENV_SPECS",
    "EnvSpec",
    "VecEnv",
    "describe_envs",
    "env_spec",
    "make",
    "parallel_env",
]
