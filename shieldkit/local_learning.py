"""Learning a local-view shield from interaction, then cegis on the compositional check.

The paper's method (docs/design.md, "The method") adapted to one network g shared by every
agent and read on the agent's safety view (``shieldkit.local_shield``); docs/design.md,
"Learning a local-view shield", states the adaptation and which guarantees still hold.

1. **Interaction** (``collect_gridworld``, ``collect_fleet``): a seeded random policy on
   gridworld layouts (any K) and on the fleet env. Every agent-step gives one row (view code,
   action, label): unsafe when the agent is in a colliding pair of the joint action
   (``colliding_agents`` / the fleet's ``info["colliding"]``), safe when no collision involves
   it. A frozen agent's action has no effect, so its rows are left out. Rows are aggregated
   (``LocalData``: per distinct (view, action), how often unsafe and how often safe), so the
   loss over the aggregate equals the per-transition loss and memory follows distinct rows.
2. **Training** (``train_local``): Adam on ``local_safety_loss`` (L^F with targets 1 / eps_F on
   the agent's own F_i) + alpha_det ``local_determinism_loss`` (L^det); minibatches drawn in
   proportion to the rows' counts, and a fixed fraction from the counterexample rows.
3. **cegis** (``learn_local_shield``): the compositional join (``verify.compositional``) of the
   current shield on every map gives its violations; ``compositional_counterexamples`` turns
   each into the views and action to block (the rule below), added as unsafe rows; retrain,
   re-check, up to ``rounds`` times.
4. **Repair** (``repair_exceptions``): if the networks alone still violate, an exception table
   keyed by view code overrides their sets in the violating views (only moves are removed; a
   set left empty becomes {stay}), repeated until the join finds nothing; then the result is
   verified by ``verify_compositional`` and is certified for every K on each map.

Which agent of a violating pair is blocked (the rule of gridworld cegis, where the unsafe
target goes to min_i F_i over the colliding agents): an agent that stays or is frozen cannot
be blamed (its next cell is its own whatever it does), so the mover is blocked; when both move,
the one whose action is allowed more weakly (the lower largest F over the views that realize
the violation) is blocked, the agent the min's gradient would push down.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from shieldkit.envs.gridworld import (
    NUM_ACTIONS,
    GridworldConfig,
    GridworldVecEnv,
    Layout,
    colliding_agents,
)
from shieldkit.envs.local_view import ViewSpec, frozen_flags, view_features, views
from shieldkit.errors import ShieldkitError
from shieldkit.local_shield import LearnedLocalShield, LocalShield
from shieldkit.shield import normalized_safety
from shieldkit.shield_losses import determinism_loss, mse_safety_loss

STAY = 0

BLAME_RULES = ("weaker", "fewer")
"""Which mover of a violating pair ``compositional_counterexamples`` blocks."""


@dataclass(frozen=True)
class LocalLearnConfig:
    """Hyperparameters of learning a local-view shield (paper defaults where they apply)."""

    hidden: tuple[int, ...] = (128, 128)
    """Hidden layer sizes of the shared MLP."""
    features: tuple[str, ...] = ("frozen",)
    """The view's agent features (``ViewSpec.features``)."""
    eps_f: float = 0.01
    """eps_F, the L^F target of an unsafe action (the paper's 0.01)."""
    threshold: float = 0.5
    """t: H = {a : F > t} (the paper's 0.5)."""
    alpha_det: float = 0.01
    """Weight of L^det (the paper's 0.01)."""
    lr: float = 1e-3
    """Adam learning rate (the paper's 1e-4 is for 2e6 steps; a shared view net sees fewer)."""
    batch_size: int = 512
    """Rows per minibatch."""
    train_steps: int = 2000
    """Adam steps on the interaction data before the first check."""
    retrain_steps: int = 500
    """Adam steps after each cegis round."""
    counterexample_fraction: float = 0.25
    """Share of every minibatch drawn from the counterexample rows (once there are any)."""
    rounds: int = 5
    """cegis rounds: check, add the counterexamples, retrain (the last check follows them)."""
    repair: bool = True
    """Add an exception table when the networks alone are not certified after the rounds."""
    max_counterexamples: int = 200_000
    """Counterexample rows kept at most (the newest are kept)."""
    seed: int = 0
    """Seed of the network, the minibatches and the collection."""

    def __post_init__(self) -> None:
        if not 0.0 < self.eps_f < self.threshold < 1.0:
            raise ValueError("need 0 < eps_f < threshold < 1")
        if not 0.0 <= self.counterexample_fraction < 1.0:
            raise ValueError("counterexample_fraction must lie in [0, 1)")
        for name in ("batch_size", "train_steps", "rounds", "max_counterexamples"):
            if getattr(self, name) < (0 if name in ("train_steps", "rounds") else 1):
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


@dataclass(frozen=True)
class LocalData:
    """Labelled (view, action) rows, aggregated: one entry per distinct pair."""

    codes: np.ndarray
    """int64 ``[N]``: view codes."""
    actions: np.ndarray
    """int64 ``[N]``: the agent's action."""
    unsafe: np.ndarray
    """float64 ``[N]``: how many transitions had the agent in a colliding pair."""
    safe: np.ndarray
    """float64 ``[N]``: how many transitions had no collision involving the agent."""

    @staticmethod
    def empty() -> LocalData:
        """No rows."""
        z = np.zeros(0, dtype=np.int64)
        return LocalData(z, z, np.zeros(0), np.zeros(0))

    def __len__(self) -> int:
        return len(self.codes)

    @property
    def transitions(self) -> int:
        """Agent-steps the rows aggregate."""
        return int(self.unsafe.sum() + self.safe.sum())

    def merge(self, other: LocalData) -> LocalData:
        """Both row sets, aggregated again."""
        return aggregate(
            np.concatenate([self.codes, other.codes]),
            np.concatenate([self.actions, other.actions]),
            np.concatenate([self.unsafe, other.unsafe]),
            np.concatenate([self.safe, other.safe]),
        )


def aggregate(
    codes: np.ndarray, actions: np.ndarray, unsafe: np.ndarray, safe: np.ndarray
) -> LocalData:
    """Sum the counts of equal (code, action) rows."""
    key = np.asarray(codes, dtype=np.int64) * NUM_ACTIONS + np.asarray(actions, dtype=np.int64)
    uniq, inverse = np.unique(key, return_inverse=True)
    inverse = inverse.reshape(-1)
    return LocalData(
        codes=uniq // NUM_ACTIONS,
        actions=uniq % NUM_ACTIONS,
        unsafe=np.bincount(inverse, np.asarray(unsafe, float), len(uniq)),
        safe=np.bincount(inverse, np.asarray(safe, float), len(uniq)),
    )


def label_transitions(
    codes: np.ndarray, actions: np.ndarray, colliding: np.ndarray, frozen: np.ndarray
) -> LocalData:
    """Rows of a batch of joint steps: ``codes``, ``actions``, ``colliding``, ``frozen`` all
    ``[B, K]``. A colliding agent's (view, action) is unsafe, any other moving agent's safe;
    frozen agents give no row (their actions are ignored by the env)."""
    keep = ~np.asarray(frozen, dtype=bool).ravel()
    hit = np.asarray(colliding, dtype=bool).ravel()[keep]
    return aggregate(np.asarray(codes).ravel()[keep], np.asarray(actions).ravel()[keep], hit, ~hit)


def collect_gridworld(
    layout: Layout,
    agents: int,
    steps: int,
    *,
    num_envs: int = 16,
    seed: int = 0,
    spec: ViewSpec | None = None,
    freeze_on_goal: bool = True,
) -> LocalData:
    """``steps`` joint steps of a seeded uniform random policy in ``num_envs`` gridworlds of
    ``agents`` agents on ``layout`` (episodes end on a collision, as in the paper)."""
    spec = spec or ViewSpec()
    env = GridworldVecEnv(
        layout, agents, num_envs, seed, GridworldConfig(freeze_on_goal=freeze_on_goal)
    )
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    goals = np.asarray(layout.goals[:agents], dtype=np.int64)
    data = LocalData.empty()
    for _ in range(max(1, steps // num_envs)):
        pos = env.positions
        frozen = frozen_flags(goals, pos, freeze_on_goal)
        codes = views(layout.walls, pos, frozen, None, spec)
        acts = rng.integers(0, NUM_ACTIONS, size=(num_envs, agents))
        hit = colliding_agents(layout, pos, acts, freeze_on_goal)
        data = data.merge(label_transitions(codes, acts, hit, frozen))
        env.step(acts)
    return data


def collect_fleet(
    map_name: str,
    agents: int,
    steps: int,
    *,
    num_envs: int = 4,
    seed: int = 0,
    spec: ViewSpec | None = None,
) -> LocalData:
    """``steps`` joint steps of a seeded uniform random policy in the fleet env (freeze on
    goal, collisions blocked), labelled by its ``info["colliding"]``."""
    from shieldkit.envs.registry import make

    spec = spec or ViewSpec()
    env: Any = make("fleet", layout=map_name, agents=agents, num_envs=num_envs, seed=seed)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    walls = env.grid.walls
    parts = []
    for _ in range(max(1, steps // num_envs)):
        pos, frozen = env.positions, env.frozen
        codes = views(walls, pos, frozen, None, spec)
        acts = rng.integers(0, NUM_ACTIONS, size=(num_envs, agents))
        _, _, _, _, info = env.step(acts)
        parts.append(label_transitions(codes, acts, info["colliding"], frozen))
    data = LocalData.empty()
    for part in parts:
        data = data.merge(part)
    return data


def worst_case_labels(data: LocalData) -> LocalData:
    """The rows with every (view, action) that collided in ANY of its transitions labelled
    unsafe in all of them (unsafe share 1), the others as they are. With the aggregated share
    u, L^F pushes F towards 1 - u (1 - eps_F), which allows an action that collides only with
    some partner actions (u well below 1/2: moving next to a neighbour that could move into
    the same cell); cegis then has to remove each such violation, and its blocks and the
    exception table end up blocking far more than the violation needs. Labelled worst case,
    the network starts close to the rule "never move where a neighbour could move", which the
    compositional check nearly certifies as it is (measured in reports/local_vs_joint)."""
    hit = data.unsafe > 0
    total = data.unsafe + data.safe
    return LocalData(
        data.codes, data.actions, np.where(hit, total, 0.0), np.where(hit, 0.0, data.safe)
    )


# -- losses ------------------------------------------------------------------------------------
def local_safety_loss(
    f_taken: torch.Tensor, unsafe_share: torch.Tensor, eps_f: float
) -> torch.Tensor:
    """L^F of Section 4.1, (F - F~)^2 with F~ = 1 (safe) or eps_F (unsafe), adapted to a local
    view: F is the agent's own F_i(view_i, a_i) instead of max(D, min_i F_i), and the label is
    the agent's (in a colliding pair or not). A row that aggregates transitions with unsafe
    share u contributes u (F - eps_F)^2 + (1 - u) (F - 1)^2, the mean of its transitions'
    L^F. ``f_taken``, ``unsafe_share`` [N]."""
    ones = torch.ones_like(f_taken)
    unsafe = mse_safety_loss(f_taken, ones * eps_f, reduction="none")
    safe = mse_safety_loss(f_taken, ones, reduction="none")
    return (unsafe_share * unsafe + (1.0 - unsafe_share) * safe).mean()


def local_determinism_loss(f_taken: torch.Tensor, threshold: float, eps_f: float) -> torch.Tensor:
    """L^det of Section 4.1, (F_i - ROUND_{t, eps_F}(F_i))^2 on the agent's own F_i(view_i, a_i)
    (one agent per row, so the paper's sum over agents has one term). ``f_taken`` [N]."""
    return determinism_loss(f_taken[:, None], threshold, eps_f)


# -- training ----------------------------------------------------------------------------------
@dataclass
class Trainer:
    """The optimizer state of one shield across the cegis rounds."""

    shield: LearnedLocalShield
    """The shield being trained (its ``net``)."""
    config: LocalLearnConfig
    """Hyperparameters."""
    rng: np.random.Generator
    """Minibatch sampler."""
    optimizer: torch.optim.Optimizer = field(init=False)

    def __post_init__(self) -> None:
        self.optimizer = torch.optim.Adam(self.shield.net.parameters(), lr=self.config.lr)


def _forward(shield: LearnedLocalShield, codes: np.ndarray, actions: np.ndarray) -> torch.Tensor:
    x = torch.from_numpy(view_features(codes, shield.spec))
    f = normalized_safety(shield.logits(x))
    return f.gather(1, torch.from_numpy(actions)[:, None]).squeeze(1)


def train_local(
    trainer: Trainer, data: LocalData, counterexamples: LocalData, steps: int
) -> dict[str, float]:
    """``steps`` Adam steps of L^F + alpha_det L^det; returns the last minibatch's losses."""
    cfg = trainer.config
    shield, rng = trainer.shield, trainer.rng
    if not len(data) and not len(counterexamples):
        raise ShieldkitError("no labelled rows to train the local shield on")
    weight = data.unsafe + data.safe
    prob = weight / weight.sum() if len(data) else None
    share = data.unsafe / np.maximum(weight, 1e-12)
    n_cex = round(cfg.batch_size * cfg.counterexample_fraction) if len(counterexamples) else 0
    n_data = cfg.batch_size - n_cex if len(data) else 0
    n_cex = cfg.batch_size - n_data
    shield.net.train()
    stats = {"loss_f": float("nan"), "loss_det": float("nan")}
    for _ in range(steps):
        i = rng.choice(len(data), n_data, p=prob) if n_data else np.zeros(0, np.int64)
        j = rng.integers(0, len(counterexamples), n_cex) if n_cex else np.zeros(0, np.int64)
        codes = np.concatenate([data.codes[i], counterexamples.codes[j]])
        actions = np.concatenate([data.actions[i], counterexamples.actions[j]])
        u = torch.from_numpy(np.concatenate([share[i], np.ones(n_cex)]).astype(np.float32))
        f = _forward(shield, codes, actions)
        loss_f = local_safety_loss(f, u, cfg.eps_f)
        loss_det = local_determinism_loss(f, cfg.threshold, cfg.eps_f)
        loss = loss_f + cfg.alpha_det * loss_det
        trainer.optimizer.zero_grad()
        loss.backward()
        trainer.optimizer.step()
        stats = {"loss_f": loss_f.item(), "loss_det": loss_det.item()}
    shield.net.eval()
    return stats


# -- counterexamples of the compositional check ------------------------------------------------
@dataclass(frozen=True)
class Blocks:
    """What the compositional join of one shield on one map asks to block."""

    codes: np.ndarray
    """int64 ``[M]``: views that allow an action taking part in a violation."""
    actions: np.ndarray
    """int64 ``[M]``: the action to block in each."""
    violations: int
    """Violating (overlap assignment, action pair) hits of the join."""


def compositional_counterexamples(
    shield: LocalShield,
    layout: Layout,
    freeze_on_goal: bool | None = None,
    blame: str = "weaker",
) -> Blocks:
    """Every violation of (1') on ``layout``, as (view, action) rows to block.

    For each violating hit of the join (an overlap assignment o with a_p in S_p(o), a_q in
    S_q(o), unsafe), one side is chosen by the module's rule and its action is blocked in
    EVERY view of that side that has o's overlap and allows the action (the completions that
    realize the hit), so the rows remove the hit exactly rather than one realization of it.
    ``blame`` picks the side when both agents move: ``"weaker"`` (the module's rule, what
    cegis uses) or ``"fewer"``, the side whose block removes fewer (view, action) pairs (what
    ``shieldkit repair`` uses: on two random 32-32 shields on ISR it removed 17-19% fewer).
    """
    if blame not in BLAME_RULES:
        raise ShieldkitError(f"unknown blame rule {blame!r}: use one of {', '.join(BLAME_RULES)}")
    from shieldkit.verify.compositional import (
        POSITIVE,
        build_plan,
        check_triple,
        overlap_offsets,
        plan_side_keys,
    )

    plan = build_plan(shield, layout, freeze_on_goal)
    spec = plan.spec
    f_spec, l_spec = bool(spec.bit("frozen")), bool(spec.bit("lower_id"))

    def side(cls: int, di: int, s: int) -> tuple[np.ndarray, np.ndarray]:
        return plan_side_keys(plan, cls, di, s)

    safety_cache: dict[int, np.ndarray] = {}

    def safety(cls: int) -> np.ndarray:
        if cls not in safety_cache:
            safety_cache[cls] = shield.safety_for_views(plan.codes[cls])
        return safety_cache[cls]

    allowing_cache: dict[tuple[int, int, int, int], np.ndarray] = {}

    def allowing(cls: int, di: int, s: int, a: int) -> np.ndarray:
        """Indices of the side's views that have a partner and allow ``a``."""
        group = (cls, di, s, a)
        if group not in allowing_cache:
            _, valid = side(cls, di, s)
            allowing_cache[group] = np.flatnonzero(valid & (((plan.masks[cls] >> a) & 1) == 1))
        return allowing_cache[group]

    strength_cache: dict[tuple[int, int, int, int], tuple[np.ndarray, np.ndarray]] = {}

    def strength(cls: int, di: int, s: int, keys: np.ndarray, acts: np.ndarray) -> np.ndarray:
        """Per hit, the largest F(view, action) among the side's views with its key that
        allow its action (one table per side and action, shared by every triple)."""
        all_keys, _ = side(cls, di, s)
        top_f = np.zeros(len(keys))
        for a in np.unique(acts):
            sel = allowing(cls, di, s, int(a))
            if not sel.size:
                continue
            group = (cls, di, s, int(a))
            if group not in strength_cache:
                f_sel = safety(cls)[sel, a]
                k_sel = all_keys[sel]
                order = np.argsort(k_sel, kind="stable")
                k_sorted, f_sorted = k_sel[order], f_sel[order]
                starts = np.flatnonzero(np.r_[True, k_sorted[1:] != k_sorted[:-1]])
                strength_cache[group] = (k_sorted[starts], np.maximum.reduceat(f_sorted, starts))
            uniq, top = strength_cache[group]
            want = acts == a
            at = np.searchsorted(uniq, keys[want])
            top_f[want] = top[np.minimum(at, len(uniq) - 1)]
        return top_f

    # Keys to block per (class, offset, side, action), gathered over every triple and matched
    # against the side's views once at the end (the result is a set: order does not matter).
    to_block: dict[tuple[int, int, int, int], list[np.ndarray]] = {}

    def block(cls: int, di: int, s: int, keys: np.ndarray, acts: np.ndarray) -> None:
        for a in np.unique(acts):
            to_block.setdefault((cls, di, s, int(a)), []).append(keys[acts == a])

    def views_to_block(cls: int, di: int, s: int, keys: np.ndarray, acts: np.ndarray) -> np.ndarray:
        """Per hit, how many views of the side have its key and allow its action."""
        all_keys, valid = side(cls, di, s)
        masks = plan.masks[cls]
        out = np.zeros(len(keys), dtype=np.int64)
        for a in np.unique(acts):
            uniq, count = np.unique(all_keys[valid & (((masks >> a) & 1) == 1)], return_counts=True)
            want = np.flatnonzero(acts == a)
            at = np.minimum(np.searchsorted(uniq, keys[want]), max(len(uniq) - 1, 0))
            found = uniq[at] == keys[want] if len(uniq) else np.zeros(len(want), dtype=bool)
            out[want] = np.where(found, count[at] if len(uniq) else 0, 0)
        return out

    codes: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    hits_total = 0
    for t in range(len(plan.triples)):
        h = check_triple(plan, t)
        n = len(h.a_p)
        if not n:
            continue
        hits_total += n
        cp, di, cq = (int(x) for x in plan.triples[t])
        m = len(overlap_offsets(POSITIVE[di]))
        radix = spec.radix ** np.arange(m, dtype=np.int64)
        vp, vq = (h.fp, h.fq) if f_spec else (h.fp * 0, h.fq * 0)
        lower_p, lower_q = (1 - h.p_lower, h.p_lower) if l_spec else (h.fp * 0, h.fp * 0)
        key_p = vp + 2 * (vq + 2 * (lower_p + 2 * (h.overlap[:, :, 0] * radix).sum(axis=1)))
        key_q = vq + 2 * (vp + 2 * (lower_q + 2 * (h.overlap[:, :, 1] * radix).sum(axis=1)))
        frozen_p = (h.fp == 1) & plan.freeze
        frozen_q = (h.fq == 1) & plan.freeze
        moves_p = ~frozen_p & (h.a_p != STAY)
        moves_q = ~frozen_q & (h.a_q != STAY)
        both = np.flatnonzero(moves_p & moves_q)
        weaker_p = np.zeros(n, dtype=bool)
        if both.size:
            if blame == "fewer":
                weaker_p[both] = views_to_block(cp, di, 0, key_p[both], h.a_p[both]) <= (
                    views_to_block(cq, di, 1, key_q[both], h.a_q[both])
                )
            else:
                strength_p = strength(cp, di, 0, key_p[both], h.a_p[both])
                strength_q = strength(cq, di, 1, key_q[both], h.a_q[both])
                weaker_p[both] = strength_p <= strength_q
        block_p = moves_p & (~moves_q | weaker_p)
        block_q = moves_q & ~block_p
        for s, cls, keys, acts, chosen in (
            (0, cp, key_p, h.a_p, block_p),
            (1, cq, key_q, h.a_q, block_q),
        ):
            if chosen.any():
                block(cls, di, s, keys[chosen], acts[chosen])
    for (cls, di, s, a), parts in to_block.items():
        all_keys, _ = side(cls, di, s)
        sel = allowing(cls, di, s, a)
        sel = sel[np.isin(all_keys[sel], np.concatenate(parts))]
        codes.append(plan.codes[cls][sel])
        actions.append(np.full(sel.size, a, dtype=np.int64))
    if not codes:
        z = np.zeros(0, dtype=np.int64)
        return Blocks(z, z, hits_total)
    key = np.unique(np.concatenate(codes) * NUM_ACTIONS + np.concatenate(actions))
    return Blocks(key // NUM_ACTIONS, key % NUM_ACTIONS, hits_total)


def counterexample_rows(blocks: Blocks) -> LocalData:
    """Blocks as unsafe rows (count 1 each)."""
    ones = np.ones(len(blocks.codes))
    return LocalData(blocks.codes, blocks.actions, ones, np.zeros(len(blocks.codes)))


def fill_empty_views(
    shield: LocalShield, layouts: Sequence[Layout], freeze_on_goal: bool | None = None
) -> int:
    """Give every view that can occur on the maps and has an empty set (a rule table's
    default "none", say) the exception {stay}: property (2'). Returns the views filled."""
    from shieldkit.verify.compositional import build_plan

    filled = 0
    for layout in layouts:
        plan = build_plan(shield, layout, freeze_on_goal)
        for codes, masks in zip(plan.codes, plan.masks):
            empty = codes[masks == 0].tolist()
            shield.exceptions.update(dict.fromkeys(empty, 1 << STAY))
            filled += len(empty)
    return filled


def repair_exceptions(
    shield: LocalShield,
    layouts: Sequence[Layout],
    freeze_on_goal: bool | None = None,
    max_iterations: int = 100,
    blame: str = "weaker",
) -> int:
    """Override the shield's sets in the violating views until the join finds nothing on any
    map: each block removes a move from the view's current set; a set left empty becomes
    {stay} (stay is never blocked: a violation always has a mover to block). A rule table's
    empty sets become {stay} first (``fill_empty_views``; a learned shield's never are empty:
    F = 1 at the argmax). ``blame``: which mover of a violating pair loses its move
    (``compositional_counterexamples``). Returns the iterations run; ShieldkitError if
    ``max_iterations`` do not suffice."""
    if not isinstance(shield, LearnedLocalShield):
        fill_empty_views(shield, layouts, freeze_on_goal)
    for it in range(max_iterations):
        found = 0
        for layout in layouts:
            blocks = compositional_counterexamples(shield, layout, freeze_on_goal, blame)
            if not len(blocks.codes):
                continue
            found += len(blocks.codes)
            uniq, inverse = np.unique(blocks.codes, return_inverse=True)
            masks = shield.masks_for_views(uniq).astype(np.int64)
            drop = np.zeros(len(uniq), dtype=np.int64)
            np.bitwise_or.at(drop, inverse.reshape(-1), 1 << blocks.actions)
            masks &= ~drop
            masks[masks == 0] = 1 << STAY
            shield.exceptions.update(zip(uniq.tolist(), masks.tolist()))
        if not found:
            return it
    raise ShieldkitError(f"the exception table did not converge in {max_iterations} iterations")


# -- the whole loop ----------------------------------------------------------------------------
@dataclass(frozen=True)
class RoundStats:
    """One check of the cegis loop."""

    round: int
    """0 = the check after the initial training."""
    violations: int
    """Violating hits of the join, summed over the maps."""
    counterexamples: int
    """(view, action) rows it added."""
    seconds: float
    """Check and retraining time."""


@dataclass(frozen=True)
class LocalLearnResult:
    """What ``learn_local_shield`` produced."""

    shield: LearnedLocalShield
    """The shield (with its exception table, if one was needed)."""
    certified: bool
    """The compositional check passes on every map: (1) and (2) for every K."""
    network_certified: bool
    """The networks alone passed (no exception table needed)."""
    rounds: tuple[RoundStats, ...]
    """Each check of the loop."""
    exceptions: int
    """Views in the exception table."""
    train_seconds: float
    """Time of the initial training."""
    seconds: float
    """Total time."""
    results: tuple[Any, ...]
    """The final ``CompositionalResult`` of each map."""


def learn_local_shield(
    data: LocalData,
    layouts: Sequence[Layout],
    config: LocalLearnConfig = LocalLearnConfig(),
    *,
    freeze_on_goal: bool = True,
) -> LocalLearnResult:
    """Train a local-view shield on ``data``, then cegis on the compositional check of every
    map in ``layouts`` and, if still violating, an exception table; the final shield is
    verified with ``verify_compositional`` on every map. The shield records ``layouts[0]``."""
    from shieldkit.verify.compositional import verify_compositional

    if not layouts:
        raise ShieldkitError("learning a local shield needs at least one map to certify on")
    start = time.perf_counter()
    shield = LearnedLocalShield(
        ViewSpec(config.features),
        config.hidden,
        config.threshold,
        layouts[0],
        freeze_on_goal,
        seed=config.seed,
    )
    trainer = Trainer(shield, config, np.random.default_rng(config.seed))
    train_local(trainer, data, LocalData.empty(), config.train_steps)
    train_seconds = time.perf_counter() - start
    cex = LocalData.empty()
    rounds: list[RoundStats] = []
    clean = False
    for r in range(config.rounds + 1):
        t0 = time.perf_counter()
        found = [compositional_counterexamples(shield, lay, freeze_on_goal) for lay in layouts]
        hits = sum(b.violations for b in found)
        added = 0
        if hits == 0:
            clean = True
        elif r < config.rounds:
            for b in found:
                rows = counterexample_rows(b)
                added += len(rows)
                cex = cex.merge(rows)
            if len(cex) > config.max_counterexamples:
                keep = trainer.rng.choice(len(cex), config.max_counterexamples, replace=False)
                cex = LocalData(
                    cex.codes[keep], cex.actions[keep], cex.unsafe[keep], cex.safe[keep]
                )
            train_local(trainer, data, cex, config.retrain_steps)
        rounds.append(RoundStats(r, hits, added, time.perf_counter() - t0))
        if clean or r == config.rounds:
            break
    if not clean and config.repair:
        repair_exceptions(shield, layouts, freeze_on_goal)
    results = tuple(
        verify_compositional(shield, lay, freeze_on_goal=freeze_on_goal, max_listed=10)
        for lay in layouts
    )
    return LocalLearnResult(
        shield=shield,
        certified=all(res.certified for res in results),
        network_certified=clean,
        rounds=tuple(rounds),
        exceptions=len(shield.exceptions),
        train_seconds=train_seconds,
        seconds=time.perf_counter() - start,
        results=results,
    )


def stay_only_share(shield: LocalShield, codes: np.ndarray, frozen: np.ndarray) -> float:
    """The share of non-frozen agent-steps whose allowed set is {stay} alone (``codes``,
    ``frozen`` ``[B, K]``): how often the shield blocks every move."""
    moving = ~np.asarray(frozen, dtype=bool).ravel()
    sel = np.asarray(codes).ravel()[moving]
    if not sel.size:
        return 0.0
    uniq, inverse = np.unique(sel, return_inverse=True)
    masks = shield.masks_for_views(uniq)[inverse.reshape(-1)]
    return float((masks == 1 << STAY).mean())
