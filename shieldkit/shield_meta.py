"""The shield's self-description and the Shield protocol (no torch, no file I/O).

``ShieldMeta`` is what a shield file says about the shield (environment, K, A, observation
size, threshold, architecture); ``Shield`` is the protocol the trainer, the verifier and the
PettingZoo wrapper use. Learned shields (``shieldkit.shield``), table shields
(``shieldkit.table``) and exception tables (``shieldkit.exception_table``) all implement it, and
``shieldkit.shield_io`` reads and writes their files.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from shieldkit.errors import ShieldFileError, ShieldkitError
from shieldkit.untrusted import parse_json, small_int

PAPER_HIDDEN: tuple[int, ...] = (1024, 1024, 256)
"""Hidden layer sizes of every network in the paper (Hyperparameters appendix); here, where no
torch is loaded, so that a shield file's default architecture and the reports can name them
(``shieldkit.nets`` re-exports it)."""

SHIELD_FORMAT = "shieldkit.shield/1"
"""Format version of learned shield files (``ShieldMeta.format``)."""

TABLE_FORMAT = "shieldkit.table/1"
"""Format version of table shield files (docs/design.md)."""

ANY_AGENTS = 0
"""``ShieldMeta.agents`` of a shield that serves any number of agents: an unbound local-view
shield (``shieldkit.local_shield``; ``bind(layout, K)`` gives its K-agent meta). Shown as
"any" (``ShieldMeta.agents_label``), and it fits every K (``fit_problems``)."""


@dataclass(frozen=True)
class ShieldMeta:
    """What a shield file says about the shield, so it can be rebuilt with no other input."""

    env_id: str
    """Environment id the shield was trained on (``gridworld``, ``overcooked``)."""

    layout: str | None
    """Layout as given to the environment: a name (``isr``) or a path."""

    layout_text: str | None
    """The layout's grid text, so that the file is self-describing (None if not recorded)."""

    agents: int
    """K, the number of agents (``ANY_AGENTS``, 0: any K, an unbound local-view shield)."""

    num_actions: int
    """A, the actions of each agent."""

    obs_dim: int
    """Length of each agent's flat observation."""

    state_dim: int
    """Length of the global state fed to D."""

    threshold: float = 0.5
    """t of H_i(s) = {a_i : F_i(s, a_i) > t}."""

    env_config: dict[str, Any] = field(default_factory=dict)
    """The environment's resolved config (JSON values), e.g. the gridworld rewards and horizon."""

    architecture: dict[str, Any] = field(
        default_factory=lambda: {"hidden": list(PAPER_HIDDEN), "posact": "softplus"}
    )
    """Network description: ``hidden`` layer sizes and ``posact`` (softplus)."""

    format: str = SHIELD_FORMAT
    """File format version."""

    @property
    def agents_label(self) -> str:
        """K as text: "any" for ``ANY_AGENTS``, else the number."""
        return "any" if self.agents == ANY_AGENTS else str(self.agents)

    def to_json(self) -> str:
        """The metadata as one JSON object (ShieldkitError if a field is not JSON)."""
        try:
            return json.dumps(dataclasses.asdict(self), sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise ShieldkitError(f"shield metadata is not JSON-serialisable: {exc}") from None

    @classmethod
    def from_json(cls, text: str, source: str = "shield metadata") -> ShieldMeta:
        """Parse and validate metadata written by ``to_json`` (ShieldFileError if invalid)."""
        # Overcooked env configs may hold Infinity (a bonus order that pays inf).
        raw = parse_json(text, source, "shield file", part="metadata", allow_nonfinite=True)
        if not isinstance(raw, dict):
            raise ShieldFileError(f"{source}: metadata is not a JSON object")
        return cls.from_dict(raw, source)

    @classmethod
    def from_dict(cls, raw: dict[str, Any], source: str = "shield metadata") -> ShieldMeta:
        """Validate a metadata dict (ShieldFileError naming the bad field)."""
        fmt = raw.get("format")
        if fmt != SHIELD_FORMAT:
            raise ShieldFileError(
                f"{source}: unsupported shield format {fmt!r} (this version reads {SHIELD_FORMAT})"
            )
        names = {f.name for f in dataclasses.fields(cls)}
        missing = sorted(names - raw.keys())
        if missing:
            raise ShieldFileError(f"{source}: metadata lacks {', '.join(missing)}")
        checks: dict[str, tuple[type, ...]] = {
            "env_id": (str,),
            "layout": (str, type(None)),
            "layout_text": (str, type(None)),
            "agents": (int,),
            "num_actions": (int,),
            "obs_dim": (int,),
            "state_dim": (int,),
            "threshold": (float, int),
            "env_config": (dict,),
            "architecture": (dict,),
        }
        for name, types in checks.items():
            value = raw[name]
            if not isinstance(value, types) or isinstance(value, bool):
                raise ShieldFileError(f"{source}: metadata field {name} has a wrong type")
        for name in ("agents", "num_actions", "obs_dim", "state_dim"):
            if not small_int(raw[name]):
                raise ShieldFileError(f"{source}: metadata field {name} is too large")
        for name in ("agents", "num_actions", "obs_dim"):
            if raw[name] <= 0:
                raise ShieldFileError(f"{source}: metadata field {name} must be positive")
        if raw["state_dim"] < 0 or not 0.0 < raw["threshold"] < 1.0:
            raise ShieldFileError(f"{source}: metadata state_dim or threshold out of range")
        hidden = raw["architecture"].get("hidden")
        if (
            not isinstance(hidden, list)
            or not hidden
            or not all(small_int(h) and h > 0 for h in hidden)
        ):
            raise ShieldFileError(f"{source}: metadata architecture.hidden must list layer sizes")
        if raw["architecture"].get("posact") != "softplus":
            raise ShieldFileError(
                f"{source}: unsupported posact {raw['architecture'].get('posact')!r}"
            )
        values = {name: raw[name] for name in names}
        values["threshold"] = float(values["threshold"])
        return cls(**values)


@runtime_checkable
class Shield(Protocol):
    """A decentralized shield, as the trainer and the verifier use it.

    ``safety(obs [B, K, obs_dim]) -> float32 [B, K, A]`` in [0, 1] and
    ``allowed(obs) -> bool [B, K, A]`` (H_i(s) of every agent); ``meta`` describes it.
    """

    @property
    def meta(self) -> ShieldMeta:
        """The environment and network description."""
        ...

    def safety(self, obs: np.ndarray) -> np.ndarray:
        """F_i(s, a_i) for every state, agent and action."""
        ...

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        """H_i(s) as a boolean mask for every state and agent."""
        ...


def fit_problems(
    meta: ShieldMeta,
    *,
    env_id: str | None = None,
    agents: int | None = None,
    obs_dim: int | None = None,
    num_actions: int | None = None,
) -> list[str]:
    """Why a shield described by ``meta`` does not fit an environment with these properties,
    one phrase each ("what the shield is for, not what the environment has"); empty when it
    fits. A property left None is not compared. Every fit check (``shield_io.check_compatible``,
    ``masking.check_shield_fits_env``, ``verify.evaluation.check_shield_fits``) starts here."""
    problems = []
    if env_id is not None and meta.env_id != env_id:
        problems.append(f"environment {meta.env_id!r}, not {env_id!r}")
    if agents is not None and meta.agents not in (agents, ANY_AGENTS):
        problems.append(f"{meta.agents} agents, not {agents}")
    if obs_dim is not None and meta.obs_dim != obs_dim:
        problems.append(f"observation size {meta.obs_dim}, not {obs_dim}")
    if num_actions is not None and meta.num_actions != num_actions:
        problems.append(f"{meta.num_actions} actions, not {num_actions}")
    return problems
