"""Shielded MAPPO at fleet scale: the paper's method on local views with shared parameters.

docs/design.md, "Shielded MAPPO at fleet scale", states the adaptation beside the paper's
equations and which guarantees still hold. Shapes: B envs, T steps, K agents, A actions,
N rows (agent-steps or agent pairs), O = the policy's observation size.

- **One policy, one shield, shared by every agent.** ``FleetPolicy``: an actor pi*(o_i) and a
  critic V(o_i) on the agent's POGEMA window (obstacles, agents, goal projected on the border,
  four goal-direction bits; ``envs/views.py``). The shield is a ``LearnedLocalShield`` g on
  the 12-cell safety view (``envs/local_view.py``). Nothing reads K, an id or the whole floor,
  so one forward pass over B x K rows serves all agents and the networks fit any K.
- **Mixing, adapted** (``pair_safety``): the paper's F(s, a) = max(D(s, a), min_i F_i(s, a_i))
  over all K agents becomes, for every pair of agents that can interact (Manhattan distance
  1 or 2, ``interacting_pairs``), F_ij = min(F(view_i, a_i), F(view_j, a_j)), and F_i alone for
  an agent with no such partner. There is no D: it would read the joint state.
- **L^F, adapted** (``pair_safety_loss``): (F_ij - F~_ij)^2 with F~_ij = eps_F when the pair
  collides (same next cell or swap, ``pair_unsafe``) and 1 otherwise; isolated agents have
  target 1 (nothing can collide with them). Each term involves exactly the two agents of one
  pair, and a collision always involves a pair within distance 2, so every unsafe step gives
  at least one unsafe pair row.
- **L^det** on each row's F_i, the paper's; **L^nr** has no D to act on and is left out.
- **PPO-Delta and L^US** (``policy_loss``): the paper's losses (``shieldkit.mappo``) on each
  agent's own row with its mask H_i = g(view_i); the advantage is the agent's own (GAE on its
  own reward: its goal, its collisions), so the signal of agent i involves only i and the
  agents it collided with.
- The masked policy samples inside H_i (``shieldkit.mappo.sample_actions``), as the paper's
  ``shielded`` method does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from shieldkit.envs.local_view import OFFSETS
from shieldkit.errors import ShieldkitError
from shieldkit.mappo import (
    check_finite,
    masked_entropy,
    ppo_delta_loss,
    standardize,
    unsafe_logit_loss,
    value_loss,
)
from shieldkit.nets import mlp
from shieldkit.shield import least_safety
from shieldkit.shield_losses import determinism_loss, mse_safety_loss

PAIR_OFFSETS: tuple[tuple[int, int], ...] = tuple(
    o for o in OFFSETS if o[0] > 0 or (o[0] == 0 and o[1] > 0)
)
"""The 6 offsets q - p (distance 1 or 2) with q after p in row-major order: each unordered
pair of cells within collision range once."""
NO_PARTNER = -1
"""The partner code of an isolated agent's row (an agent with no other agent within range)."""


@dataclass(frozen=True)
class FleetMappoConfig:
    """Hyperparameters of shielded MAPPO on the fleet env (the paper's values where they apply;
    docs/design.md, "Shielded MAPPO at fleet scale", gives the others' reasons)."""

    map_name: str = "warehouse-10-20-10-2-1"
    """The training map (a shipped or generated map name, or a MovingAI ``.map`` file)."""
    agents: int = 32
    """K, the agents per environment during training."""
    num_envs: int = 4
    """B, environments stepped together."""
    total_steps: int = 200_000
    """Joint env steps summed over the B envs (agent-steps = K x this)."""
    rollout_steps: int = 64
    """T, steps per env between two MAPPO update rounds."""
    horizon: int = 500
    """Steps until an episode is truncated (the paper's 500); goals are lifelong."""
    shielded: bool = True
    """Act inside H_i = g(view_i) and train g; False: unshielded MAPPO (g neither used nor
    trained)."""
    features: tuple[str, ...] = ()
    """The safety view's agent features: occupancy only. Lifelong goals freeze nobody, so
    ``frozen`` adds nothing; ``lower_id`` would break the symmetry of two agents facing each
    other, but its compositional check evaluates 62x the views (measured on random-20-20-10:
    6.2M views, 185 s, against 100k views, 14 s)."""
    policy_hidden: tuple[int, ...] = (128, 128)
    """Hidden sizes of the actor and of the critic (the paper's 1024-1024-256 reads the joint
    state; a 367-value window needs far less)."""
    shield_hidden: tuple[int, ...] = (128, 128)
    """Hidden sizes of g (``LocalLearnConfig``'s)."""
    lr: float = 1e-4
    """Adam learning rate of the policy (the paper's 1e-4)."""
    shield_lr: float = 1e-4
    """Adam learning rate of the shield (the paper's 1e-4)."""
    clip: float = 0.1
    """PPO clip (the paper's 0.1)."""
    gae_lambda: float = 0.95
    """GAE lambda (the paper's 0.95)."""
    gamma: float = 0.99
    """Discount. The paper's 1 is for episodes that end; lifelong goals never end, so the
    undiscounted return of a lifelong agent grows without bound."""
    entropy_coef: float = 0.1
    """Entropy bonus (the paper's 0.1)."""
    value_coef: float = 0.01
    """Value loss (the paper's 0.01)."""
    us_coef: float = 0.01
    """L^US (the paper's 0.01)."""
    delta: float = 20.0
    """Delta of L^{PPO-Delta} (the paper's 20)."""
    updates: int = 32
    """Adam steps per MAPPO round (the paper's 32)."""
    batch_sequences: int = 32
    """Sequences per MAPPO minibatch, each of ``seq_len`` steps of one env and all K agents
    (the paper's 32 sequences of 10: 320 joint steps, here 320 K agent rows)."""
    seq_len: int = 10
    """Length of a sequence (the paper's 10)."""
    eps_f: float = 0.01
    """eps_F, the L^F target of an unsafe pair (the paper's 0.01)."""
    threshold: float = 0.5
    """t: H = {a : F > t} (the paper's 0.5)."""
    alpha_det: float = 0.01
    """Weight of L^det (the paper's 0.01)."""
    shield_updates: int = 10
    """Adam steps per shield round (the paper's 10), one round per MAPPO round."""
    shield_batch: int = 4096
    """Pair rows per shield minibatch (the paper's 160 joint transitions of K agents; a pair
    row is the unit here)."""
    buffer_capacity: int = 2_000_000
    """Pair rows the shield's replay buffer keeps (the paper's 2e6 transitions)."""
    progress_reward: float = 0.1
    """Potential-based shaping (Ng, Harada and Russell 1999): each step an agent earns this
    times the shortest-path moves it gained toward its goal (``progress_shaping``). Not in the
    paper, whose episodes are short; on a lifelong warehouse the goal reward alone is too
    sparse to learn from at this machine's budget. 0 turns it off."""
    free_moves: bool = False
    """Add every free move of a view to the shield's set (``local_view.free_moves``: safe
    whatever the others do) during training and in the final file. Not in the paper, whose
    shield is learned alone; the fleet report measures it added after training."""
    cegis_rounds: int = 3
    """Rounds of the compositional cegis after training (check, add rows, retrain)."""
    cegis_steps: int = 300
    """Adam steps of the shield after each cegis round."""
    counterexample_fraction: float = 0.25
    """Share of every cegis minibatch drawn from the counterexample rows."""
    seed: int = 0
    """Seed of the networks, the envs and the sampling."""

    def __post_init__(self) -> None:
        for name in (
            "agents",
            "num_envs",
            "total_steps",
            "rollout_steps",
            "horizon",
            "updates",
            "batch_sequences",
            "seq_len",
            "shield_updates",
            "shield_batch",
            "buffer_capacity",
        ):
            if getattr(self, name) < 1:
                raise ShieldkitError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("cegis_rounds", "cegis_steps"):
            if getattr(self, name) < 0:
                raise ShieldkitError(f"{name} must be at least 0, got {getattr(self, name)}")
        if not 0.0 < self.eps_f < self.threshold < 1.0:
            raise ShieldkitError("need 0 < eps_f < threshold < 1")
        if not 0.0 < self.gamma <= 1.0 or not 0.0 <= self.gae_lambda <= 1.0:
            raise ShieldkitError("need 0 < gamma <= 1 and 0 <= gae_lambda <= 1")
        if self.progress_reward < 0:
            raise ShieldkitError(f"progress_reward must be at least 0, got {self.progress_reward}")
        if not 0.0 <= self.counterexample_fraction < 1.0:
            raise ShieldkitError("counterexample_fraction must lie in [0, 1)")
        if self.lr <= 0 or self.shield_lr <= 0:
            raise ShieldkitError("learning rates must be positive")
        if not self.policy_hidden or min(self.policy_hidden) < 1:
            raise ShieldkitError(f"policy_hidden sizes must be positive, got {self.policy_hidden}")


class FleetPolicy(nn.Module):
    """The shared actor pi*(o_i) -> logits [N, A] and critic V(o_i) -> [N] of every agent."""

    def __init__(self, obs_dim: int, num_actions: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.num_actions = num_actions
        self.hidden = tuple(hidden)
        self.actor = mlp(obs_dim, num_actions, hidden)
        self.critic = mlp(obs_dim, 1, hidden)

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs`` [N, O] (any dtype) -> raw logits [N, A]."""
        out: torch.Tensor = self.actor(obs.float())
        return out

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs`` [N, O] -> V(o_i) [N]."""
        out: torch.Tensor = self.critic(obs.float()).squeeze(-1)
        return out

    def matmul_flops(self, rows: int) -> tuple[int, int]:
        """Multiply-add FLOPs (2 per MAC) of one forward pass of actor and critic on ``rows``
        rows, and of forward + backward (3x: the backward pass does two matmuls per layer)."""
        fwd = 0
        for net in (self.actor, self.critic):
            for layer in net:
                if isinstance(layer, nn.Linear):
                    fwd += 2 * rows * layer.in_features * layer.out_features
        return fwd, 3 * fwd


# -- which agents can interact -------------------------------------------------------------
def interacting_pairs(cells: np.ndarray, height: int, width: int) -> np.ndarray:
    """Every unordered pair of agents within Manhattan distance 1 or 2, O(B K).

    ``cells`` int [B, K]: flat cells ``row * width + col``, distinct within an env. Returns
    int64 [P, 3] rows (env, i, j) with agent j at ``PAIR_OFFSETS`` of agent i (each pair once).
    One occupancy grid per env, padded by 2, is read at the 6 offsets: no K^2 pairs.
    """
    b, k = cells.shape
    pw = width + 4
    rows, cols = np.divmod(np.asarray(cells, dtype=np.int64), width)
    padded = (rows + 2) * pw + cols + 2
    size = (height + 4) * pw
    occ = np.full(b * size, -1, dtype=np.int64)
    base = (np.arange(b, dtype=np.int64) * size)[:, None]
    occ[(padded + base).ravel()] = np.tile(np.arange(k, dtype=np.int64), b)
    env = np.repeat(np.arange(b, dtype=np.int64), k)
    me = np.tile(np.arange(k, dtype=np.int64), b)
    flat = (padded + base).ravel()
    out = []
    for dr, dc in PAIR_OFFSETS:
        other = occ[flat + dr * pw + dc]
        hit = other >= 0
        out.append(np.stack([env[hit], me[hit], other[hit]], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 3), dtype=np.int64)


def pair_unsafe(cells: np.ndarray, next_cells: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """bool [P]: the pair (env, i, j) collides: the same next cell, or a swap (the fleet env's
    rule, next cells after wall blocking and freezing, before collision blocking)."""
    e, i, j = pairs[:, 0], pairs[:, 1], pairs[:, 2]
    ni, nj = next_cells[e, i], next_cells[e, j]
    swap = (ni == cells[e, j]) & (nj == cells[e, i])
    out: np.ndarray = (ni == nj) | swap
    return out


def isolated_agents(pairs: np.ndarray, num_envs: int, agents: int) -> np.ndarray:
    """bool [B, K]: the agent is in no interacting pair."""
    alone = np.ones((num_envs, agents), dtype=bool)
    alone[pairs[:, 0], pairs[:, 1]] = False
    alone[pairs[:, 0], pairs[:, 2]] = False
    return alone


# -- the shield's losses -------------------------------------------------------------------
def pair_safety(f_i: torch.Tensor, f_j: torch.Tensor, has_partner: torch.Tensor) -> torch.Tensor:
    """The paper's mixing min_i F_i(s, a_i) (Section 3.1.1) restricted to the agents that can
    interact: F_ij = min(F_i, F_j) for a pair, F_i for an isolated agent (no D: it would read
    the joint state). ``f_i``, ``f_j`` [N], ``has_partner`` bool [N] -> [N]; the min's gradient
    goes to the smaller of the two, as the paper's (``least_safety``)."""
    both = torch.stack([f_i, torch.where(has_partner, f_j, f_i)], dim=-1)
    return least_safety(both)


def pair_safety_loss(f_pair: torch.Tensor, unsafe: torch.Tensor, eps_f: float) -> torch.Tensor:
    """L^F of Section 4.1, (F - F~)^2 with F~ = eps_F (unsafe) or 1 (safe), on the pair's
    F_ij instead of the joint F(s, a): the label is whether that pair collides. ``f_pair``,
    ``unsafe`` [N] -> scalar mean."""
    target = torch.where(unsafe, torch.full_like(f_pair, eps_f), torch.ones_like(f_pair))
    return mse_safety_loss(f_pair, target)


def pair_determinism_loss(
    f_i: torch.Tensor, f_j: torch.Tensor, has_partner: torch.Tensor, threshold: float, eps_f: float
) -> torch.Tensor:
    """L^det of Section 4.1, sum over the row's agents of (F_i - ROUND(F_i))^2, where a row's
    agents are the pair (or the isolated agent). ``f_i``, ``f_j`` [N] -> scalar mean."""
    f = torch.stack([f_i, torch.where(has_partner, f_j, torch.ones_like(f_j))], dim=-1)
    return determinism_loss(f, threshold, eps_f)


# -- the policy's losses -------------------------------------------------------------------
@dataclass
class AgentBatch:
    """On-policy rows, one per agent-step (tensors, N rows)."""

    obs: torch.Tensor
    """[N, O] uint8 windows."""
    actions: torch.Tensor
    """[N] int64 actions taken."""
    mask: torch.Tensor
    """[N, A] bool H_i used when acting (all True unshielded)."""
    logp_old: torch.Tensor
    """[N] behaviour log-probabilities."""
    advantages: torch.Tensor
    """[N] the agent's own advantages (GAE on its own reward)."""
    returns: torch.Tensor
    """[N] value targets."""

    def take(self, index: torch.Tensor) -> AgentBatch:
        """The rows ``index`` [M]."""
        return AgentBatch(
            self.obs[index],
            self.actions[index],
            self.mask[index],
            self.logp_old[index],
            self.advantages[index],
            self.returns[index],
        )


def policy_loss(
    policy: FleetPolicy, batch: AgentBatch, config: FleetMappoConfig
) -> tuple[torch.Tensor, dict[str, float]]:
    """Section 4.2 on local rows: mean L^{PPO-Delta} - c_ent entropy + c_v value + c_us L^US,
    each agent-step a row with its own mask and advantage (``shieldkit.mappo``'s losses with
    one agent per row). Returns (scalar loss, detached terms)."""
    logits = policy.logits(batch.obs)
    check_finite("policy logits", logits)
    adv = standardize(batch.advantages)
    lg, mk = logits[:, None, :], batch.mask[:, None, :]
    ppo = ppo_delta_loss(
        lg,
        mk,
        batch.actions[:, None],
        batch.logp_old[:, None],
        adv[:, None],
        config.clip,
        config.delta,
    ).mean()
    entropy = masked_entropy(logits, batch.mask).mean()
    v_loss = value_loss(policy.value(batch.obs), batch.returns).mean()
    us = unsafe_logit_loss(lg, mk).mean()
    total = ppo - config.entropy_coef * entropy + config.value_coef * v_loss + config.us_coef * us
    check_finite("policy loss", total)
    return total, {
        "loss_ppo": ppo.item(),
        "entropy": entropy.item(),
        "loss_value": v_loss.item(),
        "loss_us": us.item(),
    }


def agent_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    truncated: np.ndarray,
    gamma: float,
    lam: float,
) -> tuple[np.ndarray, np.ndarray]:
    """GAE (lambda) per agent: ``rewards``, ``values``, ``next_values`` [T, N] float32 (N = B K
    agent slots), ``truncated`` [T, N] bool (the episode was cut there; it bootstraps with
    ``next_values`` = V(final obs) and ends the recursion). Lifelong goals never terminate.
    Returns (advantages, returns) [T, N] float32."""
    steps = rewards.shape[0]
    adv = np.zeros_like(values, dtype=np.float32)
    carry = np.zeros(values.shape[1:], dtype=np.float32)
    cont = (~truncated).astype(np.float32)
    for t in range(steps - 1, -1, -1):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        carry = delta + gamma * lam * cont[t] * carry
        adv[t] = carry
    return adv, (adv + values).astype(np.float32)
