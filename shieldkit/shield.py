"""The learned decentralized shield of Sections 3.1 and 4.1 of the paper.

Each agent i has a safety function F_i(s, a_i) in [0, 1] built from an unconstrained network
F_i* by the softplus normalisation (Section 3.1.2), and the joint safety function
F(s, a) = max(D(s, a), min_i F_i(s, a_i)) (Section 3.1.1) is trained end-to-end to the safety
indicator. Agent i may take the actions of H_i(s) = {a_i : F_i(s, a_i) > t}.

Shapes: B states (or envs), K agents, A actions per agent, S state features.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, TypeVar, cast

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F_nn

from shieldkit.errors import NonFiniteError, ShieldkitError
from shieldkit.nets import GroupedLinear, GroupedMLP, mlp
from shieldkit.shield_meta import PAPER_HIDDEN, ShieldMeta

ArrayT = TypeVar("ArrayT", torch.Tensor, np.ndarray)
"""A torch tensor or a numpy array (``allowed_actions`` works on either)."""

POSACT = "softplus"
"""The positive activation of the normalisation (Section 3.1.2: softplus works well)."""

_FLOAT32_MAX = float(np.finfo(np.float32).max)

# Below this logit softplus(x) = exp(x) * (1 - exp(x)/2 + ...) so log(softplus(x)) equals x to
# within 1e-9 relative, far below float32 resolution; the identity never underflows.
_LOG_SOFTPLUS_LINEAR_BELOW = -20.0


SHIELD_UPDATE_UNITS = ("env", "vector")
MIN_GRADIENTS = ("first", "split")
"""What ``ShieldConfig.update_every`` counts: summed environment steps or vectorized steps."""


@dataclass(frozen=True)
class ShieldNetConfig:
    """The network of a learned shield: what ``LearnedShield`` needs to build and evaluate it
    (a shield file records ``hidden`` and ``threshold``; the gradient flags change only how it
    trains, never its values). ``ShieldConfig.network`` (``--set shield.network.FIELD=...``)."""

    hidden: tuple[int, ...] = PAPER_HIDDEN
    """Hidden layer sizes of F_i* and D (paper: 1024-1024-256, ReLU, Xavier normal)."""

    threshold: float = 0.5
    """t in H_i(s) = {a_i : F_i(s, a_i) > t}; must lie in (eps_f, 1) (Section 3.1, t = 0.5)."""

    stopgrad_denominator: bool = True
    """No gradient through the max of the normalisation (footnote 2 of Section 3.1.2). With it,
    the pseudo-gradient keeps pushing the argmax logit although its F_i stays exactly 1, and
    the logits drift (docs/presets.md); False trains the same function with its true gradient.
    Values are identical either way."""

    argmax_gradient: bool = False
    """With ``stopgrad_denominator`` False: give the entry of the largest logit the paper's
    gradient (its denominator stopped). Its true gradient is exactly 0 (F_i = x_max / x_max),
    so when every agent's most-safe action collides jointly, the unsafe target reaches no
    parameter and the shield keeps permitting the collision. False: the true gradient."""

    min_gradient: str = "first"
    """Where the gradient of min_i F_i(s, a_i) goes when several agents tie for the min (the
    paper does not say): ``first``, all of it to the first of them (torch.min's rule, what
    shieldkit always did); ``split``, evenly to all of them (torch.amin's rule). Ties are the
    common case, not an edge: each agent's most-safe action has F_i = 1.0 exactly, so an unsafe
    joint action of most-safe actions ties all K agents at 1.0, and under ``first`` its unsafe
    target only ever lowers agent 0's F_0. Values are identical either way."""

    def __post_init__(self) -> None:
        if self.min_gradient not in MIN_GRADIENTS:
            raise ShieldkitError(
                f"shield min_gradient must be one of {', '.join(MIN_GRADIENTS)}, "
                f"got {self.min_gradient!r}"
            )
        if not self.hidden or any(h <= 0 for h in self.hidden):
            raise ShieldkitError(f"shield hidden sizes must be positive, got {self.hidden}")
        if not 0.0 < self.threshold < 1.0:
            raise ShieldkitError(f"shield threshold must lie in (0, 1), got {self.threshold}")


@dataclass(frozen=True)
class ShieldConfig:
    """Hyperparameters of the learned shield (paper defaults, Section 4.1 and Hyperparameters):
    its network (``network``: hidden sizes, threshold, gradient flags) and its training (the
    rest)."""

    network: ShieldNetConfig = field(default_factory=ShieldNetConfig)
    """The network F_i*, D and its threshold t (what ``LearnedShield`` takes)."""

    eps_f: float = 0.01
    """Training target of F for unsafe joint actions instead of 0 (Section 4.1)."""

    alpha_det: float = 0.01
    """Coefficient of the determinism loss L^{F-det} (Section 4.1)."""

    alpha_nr: float = 0.01
    """Coefficient of the nonredundancy loss L^{F-nr} (Section 4.1)."""

    lr: float = 1e-4
    """Adam learning rate of the shield (Hyperparameters)."""

    update_every: int = 1000
    """Steps between two shield update rounds, counted in ``update_unit`` (Hyperparameters:
    "every 1000 steps")."""

    update_unit: str = "env"
    """What ``update_every`` counts: ``env``, environment steps summed over the B parallel
    environments (one per transition, our reading of the paper); or ``vector``, batched steps
    of all B environments at once (every 1000 vectorized steps = 1000 * B transitions, so B
    times fewer shield rounds per transition). The paper does not say which."""

    updates_per_round: int = 10
    """Gradient steps per shield update round (Hyperparameters)."""

    batch_sequences: int = 16
    """Sequences per shield minibatch (Hyperparameters: 16 sequences of length 10 = 160)."""

    sequence_length: int = 10
    """Consecutive steps of one environment per sampled sequence (Hyperparameters)."""

    buffer_capacity: int = 2_000_000
    """Transitions kept in the replay buffer; the newest are kept when it is full."""

    unsafe_fraction: float = 0.0
    """Fraction of each minibatch's sequences drawn around an unsafe transition; 0 samples
    uniformly, as the paper does. Not in the paper: it helps when unsafe transitions are rare
    (a random policy in ISR labels 0.27% of its transitions unsafe)."""

    unsafe_priority: float = 0.0
    """Exponent alpha of prioritised sampling of the sequences placed around unsafe
    transitions (``unsafe_fraction``): each is drawn with probability proportional to
    (L^F(s, a) + 1e-3)^alpha, its current loss, evaluated once per update round, as in
    prioritised experience replay (Schaul et al., 2016). 0 draws them uniformly. Not in the
    paper: a collision the shield still permits is one of hundreds of held unsafe transitions,
    most of them learned long ago, so uniform draws revisit it about once per round."""

    d_leak: float = 0.0
    """Coefficient of ``shield_losses.d_leak_loss`` (not in the paper: 0). On the safe
    transitions where D(s, a) < min_i F_i(s, a_i), it gives D the gradient that the max sends
    only to min_i F_i, so that D can rise above a low min_i F_i and fit the safe target there,
    instead of that target pulling the F_i back up: D then does the paper's job of letting the
    F_i block an action that is unsafe with some partner actions. Without it D falls below
    min_i F_i on every sample early in training and never receives a gradient again, like a
    dead ReLU. Too large a coefficient blocks the agents in (docs/presets.md)."""

    def __post_init__(self) -> None:
        if self.d_leak < 0.0:
            raise ShieldkitError(f"shield d_leak must be >= 0, got {self.d_leak}")
        if not 0.0 <= self.eps_f < self.network.threshold < 1.0:
            raise ShieldkitError(
                f"shield config needs 0 <= eps_f < threshold < 1, got eps_f={self.eps_f}, "
                f"threshold={self.network.threshold}"
            )
        if self.update_unit not in SHIELD_UPDATE_UNITS:
            raise ShieldkitError(
                f"shield update_unit must be one of {', '.join(SHIELD_UPDATE_UNITS)}, "
                f"got {self.update_unit!r}"
            )
        if not 0.0 <= self.unsafe_fraction <= 1.0:
            raise ShieldkitError(
                f"shield unsafe_fraction must be in [0, 1], got {self.unsafe_fraction}"
            )
        if self.unsafe_priority < 0.0:
            raise ShieldkitError(f"shield unsafe_priority must be >= 0, got {self.unsafe_priority}")
        for name in (
            "update_every",
            "updates_per_round",
            "batch_sequences",
            "sequence_length",
            "buffer_capacity",
        ):
            if getattr(self, name) <= 0:
                raise ShieldkitError(f"shield config {name} must be positive")


def network_config(config: ShieldNetConfig | ShieldConfig) -> ShieldNetConfig:
    """``config`` itself, or a ShieldConfig's network part."""
    return config.network if isinstance(config, ShieldConfig) else config


def shield_architecture(config: ShieldNetConfig | ShieldConfig) -> dict[str, Any]:
    """The ``architecture`` entry of a ShieldMeta for a LearnedShield built with ``config``."""
    return {"hidden": list(network_config(config).hidden), "posact": POSACT}


def log_posact(logits: torch.Tensor) -> torch.Tensor:
    """log(softplus(x)) without underflow: equals x below -20, where softplus(x) ~ exp(x).

    ``logits``: any shape. Finite for every finite float32 input (softplus itself rounds to 0
    below about -104 in float32, its log to -inf).
    """
    linear = logits < _LOG_SOFTPLUS_LINEAR_BELOW
    # Clamp the input of the unused branch, so that its gradient (1/softplus) stays finite and
    # torch.where does not turn 0 * inf into NaN.
    safe = torch.clamp(logits, min=_LOG_SOFTPLUS_LINEAR_BELOW)
    return torch.where(linear, logits, torch.log(F_nn.softplus(safe)))


def normalized_safety(
    logits: torch.Tensor, stopgrad_denominator: bool = True, argmax_gradient: bool = False
) -> torch.Tensor:
    """F_i(s, a_i) = POSACT(F_i*(s, a_i)) / STOPGRAD(max_a' POSACT(F_i*(s, a'))).

    Section 3.1.2 (the normalisation) with footnote 2 (no gradient through the denominator);
    POSACT = softplus. ``logits`` [..., A] (the F_i* outputs) -> [..., A] in [0, 1].

    Computed in log space as exp(min(log POSACT(x) - STOPGRAD(log POSACT(x_max)), 0)), where
    x_max is the largest logit: the same function, but it never divides 0 by 0. The entry of
    the largest logit (and every tie of it) is exp(0) = 1.0 exactly in float32 for every finite
    input, also when every logit is below -104 and softplus itself underflows to 0; the other
    entries lie in [0, 1] (the min with 0 only guards against rounding in log/softplus), so
    H_i is never empty (constraint (2)) for any threshold t < 1.

    ``stopgrad_denominator=False`` lets the gradient through the max as well (same values);
    see ShieldConfig.stopgrad_denominator. ``argmax_gradient`` (only with it False) keeps the
    stopped denominator for the argmax's own entry, the one entry whose true gradient is 0;
    see ShieldConfig.argmax_gradient.

    Non-finite input: +inf and -inf are saturated to the largest finite float32 magnitude, so
    the guarantees hold as for that finite input; a NaN logit makes its whole row NaN (never a
    silent number; LearnedShield.safety raises NonFiniteError on it).
    """
    x = torch.clamp(logits, min=-_FLOAT32_MAX, max=_FLOAT32_MAX)
    log_p = log_posact(x)
    top = torch.argmax(x, dim=-1, keepdim=True)
    log_max = torch.gather(log_p, -1, top)
    if stopgrad_denominator:
        log_max = log_max.detach()
    elif argmax_gradient:
        # The argmax's own entry is x_max / x_max: its true gradient is 0, so an unsafe target
        # could never lower it. Give that entry the paper's gradient (denominator stopped).
        is_top = torch.zeros_like(log_p, dtype=torch.bool).scatter_(-1, top, True)
        log_max = torch.where(is_top, log_max.detach(), log_max)
    return torch.exp(torch.clamp(log_p - log_max, max=0.0))


def least_safety(f_taken: torch.Tensor, min_gradient: str = "first") -> torch.Tensor:
    """min_i F_i(s, a_i): ``f_taken`` [B, K] -> [B].

    The same values for both ``min_gradient`` rules (ShieldConfig.min_gradient); on a tie the
    gradient goes to the first tied agent (``first``) or is split evenly among them (``split``).
    """
    if min_gradient == "split":
        return torch.amin(f_taken, dim=-1)
    return torch.min(f_taken, dim=-1).values


def mix_safety(d: torch.Tensor, f_taken: torch.Tensor, min_gradient: str = "first") -> torch.Tensor:
    """F(s, a) = max(D(s, a), min_i F_i(s, a_i)), the IGS mixing of Section 3.1.1 (Theorem 2).

    ``d`` [B] (D(s, a), unconstrained), ``f_taken`` [B, K] (F_i(s, a_i) of each agent's action
    in the joint action) -> F [B]. Gradients go to the extreme element only: of the max, to D
    when D > min_i F_i, else to the min, and of the min to its agents as ``least_safety`` says.
    """
    least = least_safety(f_taken, min_gradient)
    return torch.where(d > least, d, least)


def allowed_actions(f: ArrayT, threshold: float) -> ArrayT:
    """H_i(s) = {a_i : F_i(s, a_i) > t} (Section 3.1): ``f`` [..., K, A] -> bool [..., K, A]
    (a torch tensor or a numpy array, returned as the same kind)."""
    return f > threshold


def safety_target(unsafe: torch.Tensor, eps_f: float) -> torch.Tensor:
    """Training target of F (Section 4.1): 1 for safe, eps_F instead of 0 for unsafe.

    ``unsafe`` bool [B] -> float32 [B].
    """
    return torch.where(unsafe, eps_f, 1.0).to(torch.float32)


def round_safety(f: torch.Tensor, threshold: float, eps_f: float) -> torch.Tensor:
    """ROUND_{t, eps_F}(F_i) of the determinism loss (Section 4.1), without gradient.

    Values above t round to 1, the others (t itself included, as for H_i) to eps_F.
    ``f`` any shape -> same shape, detached.
    """
    f = f.detach()
    return torch.where(f > threshold, torch.ones_like(f), torch.full_like(f, eps_f))


class LearnedShield(nn.Module):
    """The learned IGS shield: K networks F_i* (one grouped MLP) and the joint network D.

    ``meta`` describes the environment (agents K, actions A, obs_dim, state_dim, threshold t).
    F_i*(o_i) = one MLP per agent over its observation, all K in one grouped computation;
    D(s, a) = MLP over [global state, one-hot joint action (K * A)].
    """

    def __init__(self, meta: ShieldMeta, config: ShieldNetConfig | ShieldConfig) -> None:
        """``config``: the network (a full ShieldConfig gives its ``network``; its training
        fields are the trainer's, not the shield's)."""
        super().__init__()
        config = network_config(config)
        if meta.threshold != config.threshold:
            raise ShieldkitError(
                f"shield metadata threshold {meta.threshold} differs from config threshold "
                f"{config.threshold}"
            )
        if meta.architecture != shield_architecture(config):
            raise ShieldkitError(
                f"shield metadata architecture {meta.architecture} does not match config "
                f"{shield_architecture(config)}"
            )
        self.meta = meta
        self.config = config
        self.threshold = config.threshold
        k, a = meta.agents, meta.num_actions
        self.individual = GroupedMLP(k, meta.obs_dim, a, config.hidden)
        self.joint = mlp(meta.state_dim + k * a, 1, config.hidden)

    def individual_logits(self, obs: torch.Tensor) -> torch.Tensor:
        """F_i*(o_i, .) for every agent: ``obs`` float32 [B, K, obs_dim] -> [B, K, A]."""
        out: torch.Tensor = self.individual(obs)
        return out

    def individual_safety(self, obs: torch.Tensor) -> torch.Tensor:
        """F_i(s, .) in [0, 1] for every agent: [B, K, obs_dim] -> [B, K, A]."""
        cfg = self.config
        return normalized_safety(
            self.individual_logits(obs), cfg.stopgrad_denominator, cfg.argmax_gradient
        )

    def allowed_mask(self, obs: torch.Tensor) -> torch.Tensor:
        """H_i(s) as a mask: [B, K, obs_dim] -> bool [B, K, A]."""
        return allowed_actions(self.individual_safety(obs), self.threshold)

    def joint_terms(
        self,
        obs: torch.Tensor,
        state: torch.Tensor,
        joint_actions: torch.Tensor,
        safety: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The mixed F(s, a) and its parts for a batch of (state, joint action).

        ``obs`` float32 [B, K, obs_dim], ``state`` float32 [B, S], ``joint_actions`` long
        [B, K] -> (F [B], f_taken = F_i(s, a_i) [B, K], d = D(s, a) [B]). ``safety``: the
        caller's ``individual_safety(obs)`` [B, K, A], to reuse instead of recomputing.
        """
        f = self.individual_safety(obs) if safety is None else safety
        f_taken = torch.gather(f, -1, joint_actions.unsqueeze(-1)).squeeze(-1)
        one_hot = F_nn.one_hot(joint_actions, self.meta.num_actions).flatten(1).to(state.dtype)
        d = self.joint(torch.cat([state, one_hot], dim=-1)).squeeze(-1)
        return mix_safety(d, f_taken, self.config.min_gradient), f_taken, d

    @property
    def device(self) -> torch.device:
        """The device of the parameters."""
        return next(self.parameters()).device

    def safety(self, obs: np.ndarray, batch_size: int = 8192) -> np.ndarray:
        """The Shield protocol: F_i(s, .) for numpy observations, evaluated without gradient.

        ``obs`` [B, K, obs_dim] of any integer, bool or float dtype -> float32 [B, K, A].
        Raises ShieldkitError on a wrong shape, NonFiniteError when a logit is NaN.
        """
        obs = np.asarray(obs)
        expected = (self.meta.agents, self.meta.obs_dim)
        if obs.ndim != 3 or obs.shape[1:] != expected:
            raise ShieldkitError(
                f"shield expects observations of shape [B, {expected[0]}, {expected[1]}], "
                f"got {list(obs.shape)}"
            )
        if not (np.issubdtype(obs.dtype, np.number) or obs.dtype == np.bool_):
            raise ShieldkitError(f"shield observations must be numeric, got dtype {obs.dtype}")
        out = np.empty((obs.shape[0], self.meta.agents, self.meta.num_actions), np.float32)
        # One parameter's device (``self.device`` walks every module: slow at small B).
        device = cast(GroupedLinear, self.individual.layers[0]).bias.device
        with torch.inference_mode():
            for start in range(0, obs.shape[0], batch_size):
                chunk = torch.from_numpy(obs[start : start + batch_size].astype(np.float32))
                logits = self.individual_logits(chunk.to(device))
                if torch.isnan(logits).any():
                    raise NonFiniteError("shield logits F_i* are NaN")
                out[start : start + batch_size] = normalized_safety(logits).cpu().numpy()
        return out

    def allowed(self, obs: np.ndarray, batch_size: int = 8192) -> np.ndarray:
        """The Shield protocol: H_i(s) for numpy observations -> bool [B, K, A]."""
        return allowed_actions(self.safety(obs, batch_size), self.threshold)


def config_from_meta(meta: ShieldMeta) -> ShieldNetConfig:
    """The network config that rebuilds the network described by ``meta`` (a shield file's)."""
    hidden = tuple(int(h) for h in meta.architecture.get("hidden", ()))
    return ShieldNetConfig(hidden=hidden, threshold=meta.threshold)
