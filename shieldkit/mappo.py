"""MAPPO under a (learned) pre-posed shield: Sections 3.2 and 4.2 of the paper.

Shapes: N samples (a flattened batch of time steps and environments), T steps, B envs,
K agents, A actions per agent, O = obs_dim, S = state_dim.

Each agent i has its own actor pi_i* (one member of a ``GroupedMLP``, so all K actors run in
one batched matmul per layer); a centralized critic V(s) reads the global state. The shield
enters through a boolean mask ``[.., K, A]`` (H_i(s)): logits outside it are set to -inf before
the log-softmax (footnote 3). The policy loss is L^{PPO-Delta} + entropy + value + L^US with the
coefficients of the Hyperparameters appendix (``MappoConfig`` in ``shieldkit.config``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from shieldkit.errors import NonFiniteError
from shieldkit.nets import GroupedMLP, mlp
from shieldkit.shield_meta import PAPER_HIDDEN

if TYPE_CHECKING:
    from shieldkit.config import MappoConfig

LOG_RATIO_LIMIT = 20.0
"""|log pi_new - log pi_old| is clamped here before exp: exp(20) is far outside any PPO clip
range, and an unclamped exp of a logit gap of 1e4 would overflow float32 to inf."""


class Actors(nn.Module):
    """The K decentralized actors pi_i*: obs ``[N, K, O]`` -> raw logits ``[N, K, A]``."""

    def __init__(
        self, agents: int, obs_dim: int, num_actions: int, hidden: Sequence[int] = PAPER_HIDDEN
    ) -> None:
        super().__init__()
        self.net = GroupedMLP(agents, obs_dim, num_actions, hidden)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs`` [N, K, O] (any dtype, cast to float32) -> logits [N, K, A]."""
        out: torch.Tensor = self.net(obs.float())
        return out


class Critic(nn.Module):
    """The centralized critic V(s): state ``[N, S]`` -> value ``[N]``."""

    def __init__(self, state_dim: int, hidden: Sequence[int] = PAPER_HIDDEN) -> None:
        super().__init__()
        self.net = mlp(state_dim, 1, hidden)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """``state`` [N, S] -> V(s) [N]."""
        out: torch.Tensor = self.net(state.float()).squeeze(-1)
        return out


class MappoPolicy(nn.Module):
    """Actors and critic together (one optimizer, one ``policy.safetensors``)."""

    def __init__(
        self,
        agents: int,
        obs_dim: int,
        state_dim: int,
        num_actions: int,
        hidden: Sequence[int] = PAPER_HIDDEN,
    ) -> None:
        super().__init__()
        self.agents = agents
        self.obs_dim = obs_dim
        self.state_dim = state_dim
        self.num_actions = num_actions
        self.hidden = tuple(hidden)
        self.actors = Actors(agents, obs_dim, num_actions, hidden)
        self.critic = Critic(state_dim, hidden)


# -- masked policy (Section 3.2, footnote 3) -------------------------------------------------


def masked_logits(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Pre-posed shielding, Section 3.2 / footnote 3: logits outside H_i(s) become -inf.

    ``logits`` [..., A] float, ``mask`` [..., A] bool (True = allowed) -> [..., A].
    A row whose mask is all False (impossible for the learned shield, whose constraint (2)
    keeps H_i(s) nonempty, but possible for a hand-made mask) is left unmasked: that agent
    acts with its unshielded policy instead of producing NaN.
    """
    empty = ~mask.any(dim=-1, keepdim=True)
    keep = mask | empty
    return logits.masked_fill(~keep, float("-inf"))


def masked_log_probs(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """log pi_i(a_i | s) of the shielded policy: [..., A], -inf outside the mask, never NaN."""
    return torch.log_softmax(masked_logits(logits, mask), dim=-1)


def masked_entropy(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Entropy of the shielded policy per row: [..., A] -> [...].

    Disallowed actions contribute 0 (p = 0); their -inf log-probabilities are replaced before
    the product so that neither the value nor the gradient sees 0 * inf.
    """
    logp = masked_log_probs(logits, mask)
    safe_logp = torch.where(torch.isfinite(logp), logp, torch.zeros_like(logp))
    return -(logp.exp() * safe_logp).sum(dim=-1)


def sample_actions(
    logits: torch.Tensor, mask: torch.Tensor, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample a_i ~ pi_i(. | s) restricted to H_i(s).

    ``logits`` [B, K, A], ``mask`` [B, K, A] -> (actions [B, K] int64, log-probs [B, K]).
    A disallowed action has probability exactly 0 and is never drawn.
    """
    logp = masked_log_probs(logits, mask)
    flat = logp.reshape(-1, logp.shape[-1])
    probs = flat.exp()
    actions = torch.multinomial(probs, 1, generator=generator).squeeze(-1)
    chosen = flat.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    shape = logits.shape[:-1]
    return actions.reshape(shape), chosen.reshape(shape)


# -- losses (Section 4.2 and the Hyperparameters appendix) ----------------------------------


def ppo_clip_loss(
    logp_new: torch.Tensor, logp_old: torch.Tensor, advantages: torch.Tensor, clip: float
) -> torch.Tensor:
    """The standard clipped PPO loss L^PPO (Schulman et al. 2017), per sample, to minimise.

    All arguments broadcast to the same shape (e.g. [N, K]); returns that shape.
    """
    log_ratio = (logp_new - logp_old).clamp(-LOG_RATIO_LIMIT, LOG_RATIO_LIMIT)
    ratio = log_ratio.exp()
    unclipped = ratio * advantages
    clipped = ratio.clamp(1.0 - clip, 1.0 + clip) * advantages
    return -torch.minimum(unclipped, clipped)


def ppo_delta_loss(
    logits: torch.Tensor,
    mask: torch.Tensor,
    actions: torch.Tensor,
    logp_old: torch.Tensor,
    advantages: torch.Tensor,
    clip: float,
    delta: float,
) -> torch.Tensor:
    """L^{PPO-Delta}, Section 4.2: the PPO loss with its gradient stopped once a logit gap
    reaches Delta, so that no action becomes ~e^Delta times likelier than another.

    ``logits`` [N, K, A] raw pi_i* (unmasked; the gaps are measured on these),
    ``mask`` [N, K, A] bool H_i(s) used when acting, ``actions`` [N, K] int64,
    ``logp_old`` [N, K] behaviour log-probs, ``advantages`` [N] or [N, K].
    Returns [N, K]: STOPGRAD[L^PPO] where A > 0 and pi_i*(a_i|s) > min_a' pi_i*(a'|s) + Delta, or
    A < 0 and pi_i*(a_i|s) < max_a' pi_i*(a'|s) - Delta; L^PPO otherwise.
    """
    adv = advantages if advantages.dim() == actions.dim() else advantages.unsqueeze(-1)
    adv = adv.expand_as(logp_old)
    logp_new = masked_log_probs(logits, mask).gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    loss = ppo_clip_loss(logp_new, logp_old, adv, clip)
    chosen = logits.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    too_high = (adv > 0) & (chosen > logits.amin(dim=-1) + delta)
    too_low = (adv < 0) & (chosen < logits.amax(dim=-1) - delta)
    return torch.where(too_high | too_low, loss.detach(), loss)


def unsafe_logit_loss(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """L^US, Section 4.2: pull every logit outside H_i(s) to the worst logit inside it.

    ``logits`` [N, K, A] raw, ``mask`` [N, K, A] bool -> [N]:
    sum_i sum_{a notin H_i(s)} (pi_i*(a|s) - STOPGRAD[min_{a' in H_i(s)} pi_i*(a'|s)])^2.
    Rows with an empty mask have no "worst safe logit" and contribute 0.
    """
    has_safe = mask.any(dim=-1, keepdim=True)
    inf = torch.full_like(logits, float("inf"))
    worst_safe = torch.where(mask, logits, inf).amin(dim=-1, keepdim=True).detach()
    worst_safe = torch.where(has_safe, worst_safe, torch.zeros_like(worst_safe))
    gap = torch.where(~mask & has_safe, logits - worst_safe, torch.zeros_like(logits))
    return gap.square().sum(dim=(-1, -2))


def logit_center_loss(logits: torch.Tensor) -> torch.Tensor:
    """Not in the paper: sum_i (mean_a pi_i*(a|s))^2, pinning the level of the raw logits.

    ``logits`` [N, K, A] -> [N]. The softmax ignores a common shift of a row, so PPO and the
    entropy have gradients that sum to zero over each row and never hold the level; L^US is
    the one policy loss whose gradient does not (it pulls unsafe logits towards a
    stop-gradient target), so the level drifts (docs/measurements.md). This loss has the
    same gradient for every action of a row, so it changes no probability.
    """
    return logits.mean(dim=-1).square().sum(dim=-1)


POLICY_LEVEL_COLUMNS = ("policy_level_p01", "policy_level_p50")
"""``policy_logit_level``: the 1st and 50th percentiles of the row mean of the raw actor logits,
the level ``logit_center_loss`` pins (``shield_diagnostics.csv``; not in the paper)."""


def policy_logit_level(logits: torch.Tensor) -> dict[str, float]:
    """``POLICY_LEVEL_COLUMNS`` of raw actor logits ``[N, K, A]`` (N >= 1): percentiles over the
    N x K rows of mean_a pi_i*(a|s). The softmax ignores the level, so it drifts unseen
    otherwise (docs/measurements.md)."""
    level = logits.detach().double().mean(dim=-1).flatten()
    q = torch.quantile(level, torch.tensor([0.01, 0.5], dtype=torch.float64))
    return {"policy_level_p01": float(q[0]), "policy_level_p50": float(q[1])}


def value_loss(values: torch.Tensor, returns: torch.Tensor) -> torch.Tensor:
    """Critic regression (V(s) - R)^2 per sample, [N] -> [N] (coefficient 0.01 in the paper)."""
    return (values - returns).square()


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    gamma: float = 1.0,
    lam: float = 0.95,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation (Schulman et al. 2016), lambda 0.95, gamma 1.

    All inputs [T, B] (float32 / bool). ``next_values[t]`` is V of the state reached by step t:
    V(final_state) when the episode ended there, V(s_{t+1}) otherwise, V(current state) at the
    end of the segment. A termination does not bootstrap (the value after it is 0); a
    truncation (time limit) does, with V(final_state). Either ends the lambda-recursion.
    Returns (advantages [T, B], returns = advantages + values [T, B]), float32.
    """
    steps = rewards.shape[0]
    adv = np.zeros_like(values, dtype=np.float32)
    carry = np.zeros(values.shape[1:], dtype=np.float32)
    live = (~terminated).astype(np.float32)
    cont = (~(terminated | truncated)).astype(np.float32)
    for t in range(steps - 1, -1, -1):
        delta = rewards[t] + gamma * live[t] * next_values[t] - values[t]
        carry = delta + gamma * lam * cont[t] * carry
        adv[t] = carry
    return adv, (adv + values).astype(np.float32)


# -- one MAPPO update round ----------------------------------------------------------------


@dataclass
class PolicyBatch:
    """Flattened on-policy samples (tensors, N rows) for the MAPPO losses."""

    obs: torch.Tensor
    """[N, K, O] uint8 observations."""
    state: torch.Tensor
    """[N, S] uint8 global states."""
    actions: torch.Tensor
    """[N, K] int64 actions taken."""
    mask: torch.Tensor
    """[N, K, A] bool allowed sets H_i(s) used when acting."""
    logp_old: torch.Tensor
    """[N, K] behaviour log-probabilities."""
    advantages: torch.Tensor
    """[N] (team) advantages, shared by the K agents."""
    returns: torch.Tensor
    """[N] value targets."""

    def take(self, index: torch.Tensor) -> PolicyBatch:
        """The rows ``index`` [M] of every field."""
        return PolicyBatch(
            self.obs[index],
            self.state[index],
            self.actions[index],
            self.mask[index],
            self.logp_old[index],
            self.advantages[index],
            self.returns[index],
        )


def check_finite(name: str, value: torch.Tensor) -> None:
    """Raise ``NonFiniteError`` naming ``name`` when ``value`` holds a NaN or an inf."""
    if not bool(torch.isfinite(value).all()):
        kind = "NaN" if bool(torch.isnan(value).any()) else "inf"
        raise NonFiniteError(f"{name} became {kind}")


def standardize(advantages: torch.Tensor) -> torch.Tensor:
    """(A - mean A) / (std A + 1e-8) over all of ``advantages`` ([N]); one sample is returned
    unchanged."""
    if advantages.numel() <= 1:
        return advantages
    return (advantages - advantages.mean()) / (advantages.std() + 1e-8)


def mappo_loss(
    policy: MappoPolicy, batch: PolicyBatch, config: MappoConfig, normalize: bool
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The complete policy objective on one minibatch, Section 4.2 + Hyperparameters:
    mean L^{PPO-Delta} - c_ent * entropy + c_v * value loss + c_us * L^US.

    Returns (scalar loss, detached terms by name). ``normalize`` standardises the advantages
    within the minibatch (``mappo_update`` standardises them over the segment instead when
    ``advantage_scope`` is "segment").
    """
    logits = policy.actors(batch.obs)
    check_finite("policy logits", logits)
    adv = standardize(batch.advantages) if normalize else batch.advantages
    ppo = ppo_delta_loss(
        logits, batch.mask, batch.actions, batch.logp_old, adv, config.clip, config.delta
    ).mean()
    entropy = masked_entropy(logits, batch.mask).mean()
    values = policy.critic(batch.state)
    v_loss = value_loss(values, batch.returns).mean()
    us = unsafe_logit_loss(logits, batch.mask).mean()
    total = ppo - config.entropy_coef * entropy + config.value_coef * v_loss + config.us_coef * us
    center = logit_center_loss(logits).mean() if config.center_coef else None
    if center is not None:
        total = total + config.center_coef * center
    terms = {
        "loss_policy": total.detach(),
        "loss_ppo": ppo.detach(),
        "entropy": entropy.detach(),
        "loss_value": v_loss.detach(),
        "loss_us": us.detach(),
    }
    if center is not None:
        terms["loss_center"] = center.detach()
    for name, value in terms.items():
        check_finite(name, value)
    return total, terms


def sequence_index(
    rng: np.random.Generator, steps: int, envs: int, sequences: int, length: int
) -> np.ndarray:
    """Row indices [sequences * length] of random length-``length`` windows in a [T, B]
    segment flattened as t * B + b (the paper's minibatches of sequences)."""
    length = min(length, steps)
    starts = rng.integers(0, steps - length + 1, size=sequences)
    env = rng.integers(0, envs, size=sequences)
    t = starts[:, None] + np.arange(length)[None, :]
    return (t * envs + env[:, None]).reshape(-1)


def mappo_update(
    policy: MappoPolicy,
    optimizer: torch.optim.Optimizer,
    batch: PolicyBatch,
    steps: int,
    envs: int,
    config: MappoConfig,
    rng: np.random.Generator,
) -> dict[str, float]:
    """``config.updates`` Adam steps, each on ``config.batch_sequences`` sequences of
    ``config.seq_len`` steps drawn from the on-policy segment ``batch`` (N = steps * envs rows,
    ordered t * envs + b). Returns the mean of every loss term over the steps.

    With ``config.normalize_advantages``, the advantages are standardised over the whole
    segment here (``advantage_scope`` "segment") or within each minibatch ("minibatch")."""
    if config.normalize_advantages and config.advantage_scope == "segment":
        batch = dataclasses.replace(batch, advantages=standardize(batch.advantages))
    per_minibatch = config.normalize_advantages and config.advantage_scope == "minibatch"
    sums: dict[str, torch.Tensor] = {}
    params = [p for p in policy.parameters() if p.requires_grad]
    for _ in range(config.updates):
        index = torch.from_numpy(
            sequence_index(rng, steps, envs, config.batch_sequences, config.seq_len)
        )
        loss, terms = mappo_loss(policy, batch.take(index), config, per_minibatch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        limit = config.max_grad_norm if config.max_grad_norm is not None else float("inf")
        grad_norm = torch.nn.utils.clip_grad_norm_(params, limit)
        check_finite("policy gradient norm", grad_norm)
        optimizer.step()
        terms["grad_norm_policy"] = grad_norm.detach()
        for name, value in terms.items():
            sums[name] = sums.get(name, torch.zeros(())) + value
    return {name: float(value) / config.updates for name, value in sums.items()}
