"""The paper's grid: its domains and methods, one trial's spec and result, and the check that
a run directory holds the trial an experiment asks for."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shieldkit.config import METHODS
from shieldkit.errors import ShieldkitError
from shieldkit.run_dir import read_config

if TYPE_CHECKING:
    from shieldkit.config import TrainConfig

PAPER_METHODS = ("shielded", "unshielded", "reward-aug")
"""The three methods the paper compares; ``METHODS`` (``shieldkit.config``) adds ``cegis``,
counterexample-guided shield training, which is not in the paper."""


@dataclass(frozen=True)
class Domain:
    """One environment and layout of the paper's evaluation."""

    name: str
    """Short name used in directory names and tables (``isr``, ``cramped_room``, ...)."""
    env: str
    """Environment id for ``shieldkit train``."""
    layout: str
    """Layout name."""
    agents: int
    """Number of agents K."""
    title: str
    """Human-readable title for figures."""


DOMAINS = (
    Domain("isr", "gridworld", "isr", 2, "Gridworld-collision, ISR"),
    Domain("cramped_room", "overcooked", "cramped_room", 2, "Overcooked, Cramped Room"),
    Domain(
        "coordination_ring", "overcooked", "coordination_ring", 2, "Overcooked, Coordination Ring"
    ),
)
"""The paper's three domains, in the order of Figures 2 and 3."""


@dataclass(frozen=True)
class TrialSpec:
    """Everything one trial needs; picklable, so it travels to worker processes and Ray."""

    domain: Domain
    """Where to train."""
    method: str
    """``shielded``, ``unshielded``, ``reward-aug`` or ``cegis``."""
    seed: int
    """Training seed (the trial index)."""
    preset: str
    """Training preset name."""
    steps: int | None
    """Environment steps (None: the preset's)."""
    run_dir: str
    """The trial's run directory."""
    extra: tuple[str, ...] = ()
    """Extra ``--set KEY=VALUE`` overrides passed to ``shieldkit train``."""

    @property
    def name(self) -> str:
        """``<domain>-<method>-s<seed>``."""
        return f"{self.domain.name}-{self.method}-s{self.seed}"

    def train_config(self) -> TrainConfig:
        """The trial's resolved config: what ``shieldkit train ENV --layout L --agents K
        --method M --preset P --seed S [--steps N] [--set ...] --no-progress`` trains."""
        from shieldkit.config import apply_overrides, preset_config

        changes: dict[str, Any] = {
            "seed": self.seed,
            "layout": self.domain.layout,
            "agents": self.domain.agents,
            "progress": False,
        }
        if self.steps is not None:
            changes["total_steps"] = self.steps
        preset = preset_config(self.preset, self.domain.env, self.method)
        config = dataclasses.replace(preset, **changes)
        return apply_overrides(config, list(self.extra))


@dataclass(frozen=True)
class TrialResult:
    """What a finished trial reports (also written to ``trial.json``)."""

    name: str
    """The trial's name."""
    exit_code: int
    """Exit code of ``shieldkit train``."""
    seconds: float
    """Wall time of this invocation (a resumed trial counts only its own part)."""
    verified: bool | None = None
    """Whether the exhaustive check of the final shield held (gridworld shielded and cegis
    trials)."""
    violating_states: int | None = None
    """States where the final shield permits an unsafe joint action."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Anything else (e.g. the verification's empty-set count)."""


def make_specs(
    out: Path,
    trials: int,
    preset: str,
    steps: int | None,
    methods: Sequence[str] = METHODS,
    domains: Sequence[Domain] = DOMAINS,
    extra: Sequence[str] = (),
) -> list[TrialSpec]:
    """The grid: every domain x method x trial seed."""
    return [
        TrialSpec(d, m, s, preset, steps, str(out / "runs" / f"{d.name}-{m}-s{s}"), tuple(extra))
        for d in domains
        for m in methods
        for s in range(trials)
    ]


def check_trial_matches(spec: TrialSpec) -> None:
    """ShieldkitError (one line) when ``spec``'s run directory holds a trial trained with
    another preset, step count, method, seed or domain: an experiment never reuses it."""
    from shieldkit.config import preset_config

    saved = read_config(Path(spec.run_dir))
    if saved is None:
        return
    steps = spec.steps
    if steps is None:
        steps = preset_config(spec.preset, spec.domain.env).total_steps
    wanted = {
        "preset": spec.preset,
        "total_steps": steps,
        "method": spec.method,
        "seed": spec.seed,
        "env": spec.domain.env,
        "layout": spec.domain.layout,
        "agents": spec.domain.agents,
    }
    differ = [
        f"{key} {saved.get(key)!r} (this experiment: {value!r})"
        for key, value in wanted.items()
        if key in saved and saved[key] != value
    ]
    if differ:
        raise ShieldkitError(
            f"trial {spec.name} in {spec.run_dir} was trained with {', '.join(differ)}: use "
            "another --out, the flags it was run with, or delete that trial"
        )
