"""Training shielded MAPPO on the fleet env, certifying its shield for every K, deploying it.

``train_fleet`` runs the loop of ``shieldkit.fleet_mappo`` (docs/design.md, "Shielded MAPPO
at fleet scale") on B lifelong fleet envs of K agents (collisions blocked, POGEMA's
``block_both``, with the per-agent ``collision_penalty``):

1. **Rollout** (T steps of B envs): every agent's view code (one O(B K) pass), H_i =
   g(view_i) evaluated once per distinct view, one policy forward pass over the B K windows,
   actions sampled inside H_i; the step's interacting pairs and whether each collides go to
   the shield's replay buffer.
2. **Shield rounds**: ``shield_updates`` Adam steps of L^F (pairs) + alpha_det L^det every
   ``shield_every`` env steps, on minibatches from the replay buffer.
3. **MAPPO round**: ``updates`` Adam steps of PPO-Delta + entropy + value + L^US on
   minibatches of 32 sequences x 10 steps x K agents.
   Each agent's reward is the env's plus ``progress_shaping`` (``progress_reward`` per
   shortest-path move gained toward its goal, potential-based).
4. **cegis at the end** (``certify``): the compositional join of the map
   (``local_learning.compositional_counterexamples``) gives counterexample rows, the shield is
   retrained on them with the replay, re-checked; if still violating, ``repair_exceptions``
   writes the exception table; ``verify_compositional`` decides the final certificate (every
   K on the map, frozen agents included, so lifelong fleets are covered too).

Fine-tuning (``train_fleet(policy=, fixed_shield=)``): steps 1 and 3 alone, from a trained
policy, inside a certified shield that is neither trained nor repaired and is checked again at
the end, so the policy learns inside the shield it is deployed with.

The run directory (``write_run``): ``config.json``, ``metrics.csv``, ``shield.safetensors``
(a local shield ``shieldkit verify`` reads), ``policy.safetensors``, ``summary.json``.
Imports ``verify`` inside functions (learning that uses verification).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from shieldkit.envs.fleet import FleetVecEnv, make_fleet, next_cells, transition_tables
from shieldkit.envs.local_view import ViewSpec, view_features
from shieldkit.envs.maps import GoalDistances
from shieldkit.errors import ShieldFileError, ShieldkitError
from shieldkit.fileio import atomic_write_bytes, atomic_write_text
from shieldkit.fleet_mappo import (
    NO_PARTNER,
    AgentBatch,
    FleetMappoConfig,
    FleetPolicy,
    agent_gae,
    interacting_pairs,
    isolated_agents,
    pair_determinism_loss,
    pair_safety,
    pair_safety_loss,
    pair_unsafe,
    policy_loss,
)
from shieldkit.local_shield import LearnedLocalShield, LocalShield
from shieldkit.mappo import sample_actions, sequence_index
from shieldkit.nets import adam
from shieldkit.shield import normalized_safety

POLICY_FORMAT = "shieldkit.fleet-policy/1"
"""Format of ``policy.safetensors`` of a fleet run (safetensors + JSON metadata)."""
POLICY_KEY = "shieldkit.fleet-policy"
"""The safetensors ``__metadata__`` key of a fleet policy."""
STAY = 0
METRIC_COLUMNS = (
    "round",
    "env_steps",
    "agent_steps",
    "seconds",
    "goals_per_agent_1000",
    "collisions_per_agent_1000",
    "stay_only_share",
    "shield_loss",
    "shield_unsafe_rows",
    "loss_ppo",
    "entropy",
    "loss_value",
    "loss_us",
)
"""Columns of a fleet run's ``metrics.csv``, one row per MAPPO round."""


# -- the shield's replay buffer ------------------------------------------------------------
class PairReplay:
    """A ring buffer of shield rows: (code_i, a_i, code_j, a_j, unsafe); ``code_j`` is
    ``NO_PARTNER`` for an isolated agent's row."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.code_i = np.zeros(capacity, dtype=np.int64)
        self.act_i = np.zeros(capacity, dtype=np.int64)
        self.code_j = np.zeros(capacity, dtype=np.int64)
        self.act_j = np.zeros(capacity, dtype=np.int64)
        self.unsafe = np.zeros(capacity, dtype=bool)
        self.size = 0
        self._next = 0

    def add(
        self,
        code_i: np.ndarray,
        act_i: np.ndarray,
        code_j: np.ndarray,
        act_j: np.ndarray,
        unsafe: np.ndarray,
    ) -> None:
        """Append rows (all [N]); the oldest are overwritten once full."""
        n = len(code_i)
        if n > self.capacity:
            code_i, act_i, code_j, act_j, unsafe = (
                x[-self.capacity :] for x in (code_i, act_i, code_j, act_j, unsafe)
            )
            n = self.capacity
        at = (self._next + np.arange(n)) % self.capacity
        self.code_i[at], self.act_i[at] = code_i, act_i
        self.code_j[at], self.act_j[at] = code_j, act_j
        self.unsafe[at] = unsafe
        self._next = int((self._next + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` row indices drawn uniformly."""
        return rng.integers(0, self.size, n)


def step_rows(
    codes: np.ndarray, actions: np.ndarray, cells: np.ndarray, nxt: np.ndarray, grid_shape: Any
) -> tuple[np.ndarray, ...]:
    """The shield rows of one joint step of B envs (all inputs [B, K]): every interacting pair
    with its collision label, then every isolated agent (safe)."""
    b, k = codes.shape
    pairs = interacting_pairs(cells, *grid_shape)
    unsafe = pair_unsafe(cells, nxt, pairs)
    alone_b, alone_k = np.nonzero(isolated_agents(pairs, b, k))
    e, i, j = pairs[:, 0], pairs[:, 1], pairs[:, 2]
    none = np.full(alone_b.size, NO_PARTNER, dtype=np.int64)
    return (
        np.concatenate([codes[e, i], codes[alone_b, alone_k]]),
        np.concatenate([actions[e, i], actions[alone_b, alone_k]]),
        np.concatenate([codes[e, j], none]),
        np.concatenate([actions[e, j], np.zeros(alone_b.size, np.int64)]),
        np.concatenate([unsafe, np.zeros(alone_b.size, bool)]),
    )


def _taken_safety(
    shield: LearnedLocalShield,
    codes_i: np.ndarray,
    act_i: np.ndarray,
    codes_j: np.ndarray,
    act_j: np.ndarray,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(F(view_i, a_i), F(view_j, a_j), has partner) with gradient, rows [N]: one forward pass
    over the rows' own views and the partners' (an isolated row's F_j is 1, unused)."""
    partner = codes_j != NO_PARTNER
    codes = np.concatenate([codes_i, codes_j[partner]])
    acts = np.concatenate([act_i, act_j[partner]])
    x = torch.from_numpy(view_features(codes, shield.spec))
    f = normalized_safety(shield.logits(x)).gather(1, torch.from_numpy(acts)[:, None]).squeeze(1)
    n = len(codes_i)
    f_j = torch.ones(n).masked_scatter(torch.from_numpy(partner), f[n:])
    return f[:n], f_j, torch.from_numpy(partner)


def shield_step(
    shield: LearnedLocalShield,
    optimizer: torch.optim.Optimizer,
    replay: PairReplay,
    rows: np.ndarray,
    config: FleetMappoConfig,
    cex: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[float, int, int]:
    """One Adam step of L^F (pairs, ``pair_safety_loss``) + alpha_det L^det on replay rows
    ``rows`` [N], plus, in cegis, counterexample rows (codes, actions) with target eps_F.
    Returns (L^F, unsafe rows in the minibatch, views evaluated)."""
    ci, ai, cj, aj = (x[rows] for x in (replay.code_i, replay.act_i, replay.code_j, replay.act_j))
    unsafe = replay.unsafe[rows]
    if cex is not None and len(cex[0]):
        ci = np.concatenate([ci, cex[0]])
        ai = np.concatenate([ai, cex[1]])
        cj = np.concatenate([cj, np.full(len(cex[0]), NO_PARTNER)])
        aj = np.concatenate([aj, np.zeros(len(cex[0]), np.int64)])
        unsafe = np.concatenate([unsafe, np.ones(len(cex[0]), bool)])
    shield.net.train()
    f_i, f_j, partner = _taken_safety(shield, ci, ai, cj, aj)
    f_pair = pair_safety(f_i, f_j, partner)
    loss_f = pair_safety_loss(f_pair, torch.from_numpy(unsafe), config.eps_f)
    loss_det = pair_determinism_loss(f_i, f_j, partner, config.threshold, config.eps_f)
    loss = loss_f + config.alpha_det * loss_det
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    shield.net.eval()
    return float(loss_f.detach()), int(unsafe.sum()), len(ci) + int(partner.sum())


def progress_shaping(
    distances: GoalDistances,
    goals: np.ndarray,
    cells: np.ndarray,
    next_cells: np.ndarray,
    coef: float,
) -> np.ndarray:
    """The shaping reward coef (d(s, g) - d(s', g)) of each agent, float32 ``[B, K]``.

    Potential-based shaping F = gamma Phi(s') - Phi(s) with Phi = -coef d(s, g) (Ng, Harada and
    Russell 1999), taken at gamma = 1 so that it telescopes to coef d(start, g) whatever the
    path: the shortest-path distance gained toward the agent's goal ``g`` as it was before the
    step. ``goals``, ``cells``, ``next_cells`` int ``[B, K]`` flat cells (``next_cells`` the
    cells after the step, before any reset); a blocked or staying agent gains 0."""
    out = np.empty(goals.size, dtype=np.float32)
    for n, (g, c, c2) in enumerate(zip(goals.ravel(), cells.ravel(), next_cells.ravel())):
        field_ = distances(int(g))
        out[n] = field_[c] - field_[c2]
    return (coef * out).reshape(goals.shape)


# -- policy files --------------------------------------------------------------------------
def save_policy(policy: FleetPolicy, path: str | Path, obs_radius: int) -> Path:
    """Write the shared policy (safetensors weights + ``POLICY_FORMAT`` metadata)."""
    from safetensors.torch import save

    meta = {
        "format": POLICY_FORMAT,
        "obs": "window",
        "obs_radius": obs_radius,
        "obs_dim": policy.obs_dim,
        "num_actions": policy.num_actions,
        "hidden": list(policy.hidden),
    }
    tensors = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    try:
        return atomic_write_bytes(
            Path(path), save(tensors, metadata={POLICY_KEY: json.dumps(meta)})
        )
    except OSError as exc:
        raise ShieldFileError(f"cannot write policy file {path}: {exc.strerror}") from None


def load_policy(path: str | Path) -> tuple[FleetPolicy, int]:
    """Read a fleet policy file: (policy, obs_radius); ShieldFileError on a bad file."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as fh:
            raw = (fh.metadata() or {}).get(POLICY_KEY)
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    except Exception as exc:  # safetensors raises its own (Rust) error types.
        raise ShieldFileError(f"{path}: not a readable fleet policy file ({exc})") from None
    if raw is None:
        raise ShieldFileError(f"{path}: not a fleet policy file (no {POLICY_KEY} metadata)")
    try:
        meta = json.loads(raw)
        policy = FleetPolicy(int(meta["obs_dim"]), int(meta["num_actions"]), meta["hidden"])
        policy.load_state_dict(tensors)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ShieldFileError(f"{path}: bad fleet policy file ({exc})") from None
    policy.eval()
    return policy, int(meta["obs_radius"])


# -- timing --------------------------------------------------------------------------------
@dataclass
class PhaseTimes:
    """Wall time and matmul FLOPs of each phase of a run."""

    rollout: float = 0.0
    """Seconds stepping envs, computing masks and acting."""
    shield_update: float = 0.0
    """Seconds in shield Adam steps."""
    mappo_update: float = 0.0
    """Seconds in MAPPO Adam steps (GAE included)."""
    certify: float = 0.0
    """Seconds of the final cegis, repair and check."""
    shield_flops: float = 0.0
    """Matmul FLOPs of the shield steps (forward + backward)."""
    mappo_flops: float = 0.0
    """Matmul FLOPs of the MAPPO steps (forward + backward)."""


def _mlp_flops(net: torch.nn.Module, rows: int) -> int:
    """Forward matmul FLOPs of an MLP on ``rows`` rows (2 per multiply-add)."""
    return sum(
        2 * rows * m.in_features * m.out_features
        for m in net.modules()
        if isinstance(m, torch.nn.Linear)
    )


def matmul_peak(size: int = 2048, seconds: float = 1.0) -> float:
    """This machine's float32 matmul rate now (FLOP/s): square ``size`` matmuls for about
    ``seconds``, the best of them. Measured in the same process as the run it is compared to,
    so the share of peak is a ratio under the same load."""
    a = torch.randn(size, size)
    b = torch.randn(size, size)
    torch.mm(a, b)
    best = 0.0
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        t0 = time.perf_counter()
        torch.mm(a, b)
        best = max(best, 2 * size**3 / (time.perf_counter() - t0))
    return best


# -- the run -------------------------------------------------------------------------------
@dataclass
class FleetRun:
    """What ``train_fleet`` produced."""

    config: FleetMappoConfig
    """The run's configuration."""
    policy: FleetPolicy
    """The trained shared policy."""
    shield: LocalShield | None
    """The certified (or not) shield; None for an unshielded run."""
    obs_radius: int
    """The policy's window radius."""
    metrics: list[dict[str, float]] = field(default_factory=list)
    """One row per MAPPO round (``METRIC_COLUMNS``)."""
    times: PhaseTimes = field(default_factory=PhaseTimes)
    """The phases' wall times and FLOPs."""
    certification: dict[str, Any] = field(default_factory=dict)
    """The cegis rounds, exception count and the final check's verdict and counts."""
    seconds: float = 0.0
    """Total wall time."""

    @property
    def certified(self) -> bool:
        """The final shield passed the compositional check (False when unshielded)."""
        return bool(self.certification.get("certified", False))


def _shield_masks(shield: LocalShield | None, codes: np.ndarray) -> np.ndarray:
    """H of codes [B, K] -> bool [B, K, A], evaluated once per distinct view; all True
    without a shield."""
    if shield is None:
        return np.ones((*codes.shape, 5), dtype=bool)
    uniq, inverse = np.unique(codes.ravel(), return_inverse=True)
    return np.asarray(shield.allowed_for_views(uniq))[inverse.ravel()].reshape(*codes.shape, -1)


def train_fleet(
    config: FleetMappoConfig,
    progress: Callable[[dict[str, float]], None] | None = None,
    policy: FleetPolicy | None = None,
    fixed_shield: LocalShield | None = None,
) -> FleetRun:
    """Train the shared policy (and, when ``config.shielded``, the shared shield, then
    ``certify`` it) on the fleet env. ``progress`` gets each metrics row.

    Fine-tuning: ``policy`` starts from a trained policy instead of a fresh one, and
    ``fixed_shield`` (a certified local shield) masks every step and is neither trained nor
    repaired: the policy learns inside the shield it will be deployed with. Its certificate is
    checked again at the end (``verify_compositional`` on the training map)."""
    from shieldkit.verify.compositional import map_layout, verify_compositional

    start = time.perf_counter()
    cfg = config
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    env = make_fleet(
        cfg.map_name,
        cfg.agents,
        cfg.num_envs,
        cfg.seed,
        on_goal="restart",
        collision="block",
        horizon=cfg.horizon,
    )
    grid = env.grid
    b, k = cfg.num_envs, cfg.agents
    if policy is None:
        policy = FleetPolicy(env.obs_dim, env.num_actions, cfg.policy_hidden)
    elif policy.obs_dim != env.obs_dim:
        raise ShieldkitError(
            f"the initial policy reads {policy.obs_dim} values, the env gives {env.obs_dim}"
        )
    policy.train()
    opt = adam(policy.parameters(), cfg.lr)
    spec = ViewSpec(cfg.features)
    shield: LocalShield | None = fixed_shield
    shield_opt: torch.optim.Optimizer | None = None
    if fixed_shield is not None:
        if not cfg.shielded:
            raise ShieldkitError("a fixed shield needs a shielded run (not --unshielded)")
        spec = fixed_shield.spec
    elif cfg.shielded:
        layout = map_layout(cfg.map_name)
        learned = LearnedLocalShield(
            spec,
            cfg.shield_hidden,
            cfg.threshold,
            layout,
            True,
            seed=cfg.seed,
            layout_ref=cfg.map_name,
            free_moves=cfg.free_moves,
        )
        shield, shield_opt = learned, adam(learned.net.parameters(), cfg.shield_lr)
    replay = PairReplay(cfg.buffer_capacity)
    target, bump = transition_tables(grid.walls)
    distances = GoalDistances(target)
    run = FleetRun(cfg, policy, shield, env.config.obs_radius)
    times = run.times
    obs, _ = env.reset(seed=cfg.seed)
    t_len = cfg.rollout_steps
    rounds = max(1, cfg.total_steps // (t_len * b))
    shield_rounds = max(1, t_len * b // 1000) if cfg.shielded else 0
    o_dim = env.obs_dim
    for rnd in range(rounds):
        t0 = time.perf_counter()
        buf_obs = np.empty((t_len, b * k, o_dim), dtype=np.uint8)
        buf_act = np.empty((t_len, b * k), dtype=np.int64)
        buf_mask = np.empty((t_len, b * k, 5), dtype=bool)
        buf_logp = np.empty((t_len, b * k), dtype=np.float32)
        buf_val = np.empty((t_len + 1, b * k), dtype=np.float32)
        buf_rew = np.empty((t_len, b * k), dtype=np.float32)
        buf_trunc = np.zeros((t_len, b * k), dtype=bool)
        final_val = np.zeros((t_len, b * k), dtype=np.float32)
        goals = collisions = stay_only = moving = 0
        for t in range(t_len):
            codes = env.local_codes(spec)
            mask = _shield_masks(shield, codes)
            flat_obs = obs.reshape(b * k, o_dim)
            with torch.inference_mode():
                x = torch.from_numpy(flat_obs)
                logits = policy.logits(x)
                buf_val[t] = policy.value(x).numpy()
                acts_t, logp_t = sample_actions(
                    logits[:, None, :], torch.from_numpy(mask.reshape(b * k, 1, 5)), gen
                )
            acts = acts_t.numpy().reshape(b, k)
            cells = env.cells
            if shield is not None:
                if shield_opt is not None:
                    nxt, _ = next_cells(target, bump, cells, acts, np.zeros((b, k), bool))
                    replay.add(*step_rows(codes, acts, cells, nxt, grid.walls.shape))
                stay_only += int((mask.reshape(-1, 5) == np.eye(5, dtype=bool)[STAY]).all(1).sum())
                moving += b * k
            buf_obs[t], buf_act[t] = flat_obs, acts.ravel()
            buf_mask[t], buf_logp[t] = mask.reshape(b * k, 5), logp_t.numpy().ravel()
            goal_cells = env.goal_cells if cfg.progress_reward else None
            obs, _, _, trunc, info = env.step(acts)
            buf_rew[t] = info["agent_reward"].ravel()
            if goal_cells is not None:
                # A truncated env is already reset: its agents' shaping that step is 0.
                after = np.where(trunc[:, None], cells, env.cells)
                buf_rew[t] += progress_shaping(
                    distances, goal_cells, cells, after, cfg.progress_reward
                ).ravel()
            goals += int(info["arrivals"].sum())
            collisions += int(info["collisions"].sum())
            if trunc.any():
                rows = np.flatnonzero(trunc)
                slots = (rows[:, None] * k + np.arange(k)).ravel()
                buf_trunc[t, slots] = True
                with torch.inference_mode():
                    fin = torch.from_numpy(info["final_obs"][rows].reshape(-1, o_dim))
                    final_val[t, slots] = policy.value(fin).numpy()
        with torch.inference_mode():
            buf_val[t_len] = policy.value(torch.from_numpy(obs.reshape(b * k, o_dim))).numpy()
        t1 = time.perf_counter()
        times.rollout += t1 - t0
        shield_loss, shield_unsafe = float("nan"), 0
        if isinstance(shield, LearnedLocalShield) and shield_opt is not None:
            for _ in range(shield_rounds * cfg.shield_updates):
                rows_idx = replay.sample(rng, cfg.shield_batch)
                shield_loss, n_unsafe, n_views = shield_step(
                    shield, shield_opt, replay, rows_idx, cfg
                )
                shield_unsafe += n_unsafe
                times.shield_flops += 3 * _mlp_flops(shield.net, n_views)
        t2 = time.perf_counter()
        times.shield_update += t2 - t1
        next_val = np.where(buf_trunc, final_val, buf_val[1:])
        adv, ret = agent_gae(
            buf_rew, buf_val[:t_len], next_val, buf_trunc, cfg.gamma, cfg.gae_lambda
        )
        batch = AgentBatch(
            torch.from_numpy(buf_obs.reshape(-1, o_dim)),
            torch.from_numpy(buf_act.ravel()),
            torch.from_numpy(buf_mask.reshape(-1, 5)),
            torch.from_numpy(buf_logp.ravel()),
            torch.from_numpy(adv.ravel()),
            torch.from_numpy(ret.ravel()),
        )
        sums: dict[str, float] = {}
        for _ in range(cfg.updates):
            joint = sequence_index(rng, t_len, b, cfg.batch_sequences, cfg.seq_len)
            # Row t * B + e of the segment is env e at step t; its K agents follow each other.
            index = (joint[:, None] * k + np.arange(k)).ravel()
            loss, terms = policy_loss(policy, batch.take(torch.from_numpy(index)), cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            times.mappo_flops += policy.matmul_flops(len(index))[1]
            for name, value in terms.items():
                sums[name] = sums.get(name, 0.0) + value / cfg.updates
        times.mappo_update += time.perf_counter() - t2
        agent_steps = t_len * b * k
        row = {
            "round": rnd,
            "env_steps": (rnd + 1) * t_len * b,
            "agent_steps": (rnd + 1) * agent_steps,
            "seconds": time.perf_counter() - start,
            "goals_per_agent_1000": 1000.0 * goals / agent_steps,
            "collisions_per_agent_1000": 1000.0 * collisions / agent_steps,
            "stay_only_share": stay_only / moving if moving else 0.0,
            "shield_loss": shield_loss,
            "shield_unsafe_rows": shield_unsafe,
            **sums,
        }
        run.metrics.append(row)
        if progress is not None:
            progress(row)
    t3 = time.perf_counter()
    if isinstance(shield, LearnedLocalShield) and shield_opt is not None:
        run.certification = certify(shield, shield_opt, replay, cfg, rng)
    elif fixed_shield is not None:
        check = verify_compositional(fixed_shield, map_layout(cfg.map_name), freeze_on_goal=True)
        run.certification = {
            "certified": bool(check.certified),
            "network_certified": None,
            "exceptions": len(fixed_shield.exceptions),
            "rounds": [],
            "fixed_shield": True,
            **check_numbers(check),
        }
    times.certify = time.perf_counter() - t3
    run.seconds = time.perf_counter() - start
    return run


def certify(
    shield: LearnedLocalShield,
    optimizer: torch.optim.Optimizer,
    replay: PairReplay,
    config: FleetMappoConfig,
    rng: np.random.Generator,
) -> dict[str, Any]:
    """cegis on the compositional check of the shield's map, then the exception-table repair
    if needed, then the check that decides the certificate (freeze on goal: every frozen flag
    is enumerated, so the certificate covers lifelong fleets, where nobody is frozen)."""
    from shieldkit.local_learning import compositional_counterexamples, repair_exceptions
    from shieldkit.verify.compositional import verify_compositional

    layout = shield.layout
    if layout is None:
        raise ShieldkitError("the fleet shield records no map to certify on")
    rounds = []
    cex_codes = np.zeros(0, np.int64)
    cex_acts = np.zeros(0, np.int64)
    clean = False
    n_cex = round(config.shield_batch * config.counterexample_fraction)
    for r in range(config.cegis_rounds + 1):
        t0 = time.perf_counter()
        blocks = compositional_counterexamples(shield, layout, True)
        clean = blocks.violations == 0
        if not clean and r < config.cegis_rounds:
            key = np.unique(
                np.concatenate([cex_codes * 5 + cex_acts, blocks.codes * 5 + blocks.actions])
            )
            cex_codes, cex_acts = key // 5, key % 5
            for _ in range(config.cegis_steps):
                pick = rng.integers(0, len(cex_codes), n_cex)
                size = config.shield_batch - n_cex if replay.size else 0
                shield_step(
                    shield,
                    optimizer,
                    replay,
                    replay.sample(rng, size),
                    config,
                    (cex_codes[pick], cex_acts[pick]),
                )
        rounds.append(
            {
                "round": r,
                "violations": int(blocks.violations),
                "rows": len(blocks.codes),
                "seconds": time.perf_counter() - t0,
            }
        )
        if clean or r == config.cegis_rounds:
            break
    if not clean:
        repair_exceptions(shield, [layout], True)
    result = verify_compositional(shield, layout, freeze_on_goal=True, max_listed=10)
    return {
        "certified": bool(result.certified),
        "network_certified": bool(clean),
        "exceptions": len(shield.exceptions),
        "rounds": rounds,
        **check_numbers(result),
    }


def check_numbers(result: Any) -> dict[str, Any]:
    """What a run's ``summary.json`` records of a final compositional check
    (``verify_compositional``'s result) beside its verdict: its time and its counts."""
    return {
        "check_seconds": result.seconds,
        "views_evaluated": result.views_evaluated,
        "pairs_checked": result.pairs,
        "constraint1_violations": len(result.patterns),
        "constraint2_empty": result.empty_total,
    }


def summary(run: FleetRun, peak_flops: float | None = None) -> dict[str, Any]:
    """The run's numbers for ``summary.json``: phases, throughput, the shares of matmul peak
    (when ``peak_flops`` is given), the certificate."""
    t = run.times
    agent_steps = run.metrics[-1]["agent_steps"] if run.metrics else 0
    train_seconds = t.rollout + t.shield_update + t.mappo_update
    out: dict[str, Any] = {
        "config": dataclasses.asdict(run.config),
        "seconds": run.seconds,
        "train_seconds": train_seconds,
        "agent_steps": agent_steps,
        "agent_steps_per_second": agent_steps / train_seconds if train_seconds else 0.0,
        "phases": {
            "rollout": t.rollout,
            "shield_update": t.shield_update,
            "mappo_update": t.mappo_update,
            "certify": t.certify,
        },
        "flops": {"shield_update": t.shield_flops, "mappo_update": t.mappo_flops},
        "final": run.metrics[-1] if run.metrics else {},
        "certification": run.certification,
    }
    if peak_flops:
        out["matmul_peak_flops"] = peak_flops
        out["peak_share"] = {
            "shield_update": t.shield_flops / t.shield_update / peak_flops
            if t.shield_update
            else None,
            "mappo_update": t.mappo_flops / t.mappo_update / peak_flops if t.mappo_update else None,
        }
    return out


def write_run(run: FleetRun, out: str | Path, peak_flops: float | None = None) -> Path:
    """Write the run directory (module docstring); returns it."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.json", json.dumps(dataclasses.asdict(run.config), indent=1))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=METRIC_COLUMNS, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(run.metrics)
    atomic_write_text(out / "metrics.csv", buf.getvalue())
    save_policy(run.policy, out / "policy.safetensors", run.obs_radius)
    if run.shield is not None:
        run.shield.save(out / "shield.safetensors")
    atomic_write_text(out / "summary.json", json.dumps(summary(run, peak_flops), indent=1) + "\n")
    return out


# -- deployment ----------------------------------------------------------------------------
@dataclass(frozen=True)
class DeployStats:
    """A policy (with or without a shield) run on a lifelong fleet."""

    agents: int
    """K."""
    agent_steps: int
    """Agent-steps run (B x K x steps)."""
    collisions: int
    """Colliding agent pairs summed over the steps (counted before the env blocks them)."""
    goals: int
    """Goals reached."""
    stay_only_steps: int
    """Agent-steps whose allowed set was {stay} alone (0 without a shield)."""
    seconds: float
    """Wall time."""

    @property
    def throughput(self) -> float:
        """Goals reached per agent per 1,000 steps."""
        return 1000.0 * self.goals / self.agent_steps if self.agent_steps else 0.0

    @property
    def stay_only_share(self) -> float:
        """The share of agent-steps whose allowed set was {stay} alone."""
        return self.stay_only_steps / self.agent_steps if self.agent_steps else 0.0


class MaskCache:
    """H of view codes for a fixed shield, evaluated once per distinct view ever seen (a
    deployed fleet meets the same few thousand views again and again)."""

    def __init__(self, shield: LocalShield) -> None:
        self.shield = shield
        self.codes = np.zeros(0, dtype=np.int64)
        self.masks = np.zeros((0, 5), dtype=bool)

    def __call__(self, codes: np.ndarray) -> np.ndarray:
        """``codes`` int64 [B, K] -> bool [B, K, A]."""
        uniq, inverse = np.unique(codes.ravel(), return_inverse=True)
        at = np.searchsorted(self.codes, uniq)
        known = np.zeros(len(uniq), dtype=bool)
        if len(self.codes):
            known = self.codes[np.minimum(at, len(self.codes) - 1)] == uniq
        if not known.all():
            new = uniq[~known]
            codes_all = np.concatenate([self.codes, new])
            masks_all = np.concatenate([self.masks, self.shield.allowed_for_views(new)])
            order = np.argsort(codes_all)
            self.codes, self.masks = codes_all[order], masks_all[order]
            at = np.searchsorted(self.codes, uniq)
        return self.masks[at][inverse.ravel()].reshape(*codes.shape, -1)


def deploy(
    policy: FleetPolicy,
    shield: LocalShield | None,
    map_name: str,
    agents: int,
    agent_steps: int,
    seed: int = 0,
    num_envs: int | None = None,
    horizon: int = 500,
    obs_radius: int = 5,
    observe: Callable[[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]], None] | None = None,
) -> DeployStats:
    """Run the policy (sampling inside H_i when ``shield`` is given, ``masked_sampler``) on
    lifelong fleets of ``agents`` agents on ``map_name`` (collisions blocked) for at least
    ``agent_steps``. ``observe``, if given, sees every step: (cells before it int64 [B, K],
    actions [B, K], allowed sets bool [B, K, A], the step's info)."""
    b = num_envs or max(1, 256 // agents)
    env: FleetVecEnv = make_fleet(
        map_name,
        agents,
        b,
        seed,
        on_goal="restart",
        collision="block",
        horizon=horizon,
        obs_radius=obs_radius,
    )
    act = masked_sampler(policy, seed)
    obs, _ = env.reset(seed=seed)
    steps = -(-agent_steps // (b * agents))
    stay = np.eye(5, dtype=bool)[STAY]
    collisions = goals = stay_only = 0
    cache = MaskCache(shield) if shield is not None else None
    t0 = time.perf_counter()
    for _ in range(steps):
        if shield is not None and cache is not None:
            mask = cache(env.local_codes(shield.spec))
            stay_only += int((mask == stay).all(-1).sum())
        else:
            mask = np.ones((b, agents, 5), dtype=bool)
        actions = act(obs, mask)
        cells = env.cells if observe is not None else None
        obs, _, _, _, info = env.step(actions)
        collisions += int(info["collisions"].sum())
        goals += int(info["arrivals"].sum())
        if observe is not None and cells is not None:
            observe(cells, actions, mask, info)
    return DeployStats(
        agents, steps * b * agents, collisions, goals, stay_only, time.perf_counter() - t0
    )


def masked_sampler(
    policy: FleetPolicy, seed: int = 0
) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The policy as a function (windows uint8 ``[B, K, O]``, allowed bool ``[B, K, A]``) ->
    actions int64 ``[B, K]`` sampled inside the allowed sets, as ``deploy`` acts (the form
    ``verify.fleet_audit.audit_fleet`` takes)."""
    gen = torch.Generator().manual_seed(seed)

    def act(obs: np.ndarray, allowed: np.ndarray) -> np.ndarray:
        b, k = allowed.shape[:2]
        with torch.inference_mode():
            logits = policy.logits(torch.from_numpy(obs.reshape(b * k, -1)))
            acts, _ = sample_actions(
                logits[:, None, :], torch.from_numpy(allowed.reshape(b * k, 1, -1)), gen
            )
        out: np.ndarray = acts.numpy().reshape(b, k)
        return out

    return act
