"""The shield's training losses (Section 4.1), each a separate unit, and one update round.

Every loss takes a ``reduction`` ("mean", "sum" or "none" for the per-sample values of the
paper's L(s, a)), as TorchRL's losses do. Shapes: N transitions, K agents.
"""

from __future__ import annotations

import math
from typing import Literal, Protocol

import numpy as np
import torch

from shieldkit.errors import NonFiniteError
from shieldkit.nets import adam
from shieldkit.replay import ReplayBatch, ReplayBuffer
from shieldkit.shield import (
    LearnedShield,
    ShieldConfig,
    least_safety,
    mix_safety,
    round_safety,
    safety_target,
)

Reduction = Literal["mean", "sum", "none"]


def _reduce(values: torch.Tensor, reduction: Reduction) -> torch.Tensor:
    if reduction == "mean":
        return values.mean()
    if reduction == "sum":
        return values.sum()
    return values


def mse_safety_loss(
    F: torch.Tensor, target: torch.Tensor, reduction: Reduction = "mean"
) -> torch.Tensor:
    """L^F(s, a) = (F(s, a) - F~(s, a))^2, Section 4.1. ``F``, ``target`` [N]."""
    return _reduce((F - target) ** 2, reduction)


def determinism_loss(
    f_taken: torch.Tensor, threshold: float, eps_f: float, reduction: Reduction = "mean"
) -> torch.Tensor:
    """L^{F-det}(s, a) = sum_i (F_i(s, a_i) - ROUND_{t, eps_F}(F_i(s, a_i)))^2, Section 4.1.

    ``f_taken`` [N, K]; no gradient flows through ROUND.
    """
    per_sample = ((f_taken - round_safety(f_taken, threshold, eps_f)) ** 2).sum(dim=-1)
    return _reduce(per_sample, reduction)


def nonredundancy_loss(
    f_taken: torch.Tensor, d: torch.Tensor, reduction: Reduction = "mean"
) -> torch.Tensor:
    """L^{F-nr}(s, a) = (CLAMP_[1, inf)(STOPGRAD(min_i F_i(s, a_i)) + D(s, a)) - 1)^2, Section 4.1.

    ``f_taken`` [N, K], ``d`` [N]; only D receives gradient (it is pushed down when
    min_i F_i + D > 1, i.e. when D is redundant).
    """
    least = torch.min(f_taken, dim=-1).values.detach()
    per_sample = (torch.clamp(least + d, min=1.0) - 1.0) ** 2
    return _reduce(per_sample, reduction)


def d_leak_loss(
    F: torch.Tensor,
    f_taken: torch.Tensor,
    d: torch.Tensor,
    unsafe: torch.Tensor,
    reduction: Reduction = "mean",
) -> torch.Tensor:
    """Not in the paper: on safe transitions where D(s, a) < min_i F_i(s, a_i), L^F(s, a) as if
    D were the max, (D - STOPGRAD(D) + STOPGRAD(F) - 1)^2; 0 elsewhere.

    Its value is that transition's L^F and its gradient 2 (F - 1) reaches D only (the max of
    F = max(D, min_i F_i) gives it to min_i F_i alone), so D is pulled up where the F_i block a
    joint action that was safe. ``F``, ``d``, ``unsafe`` [N], ``f_taken`` [N, K].
    """
    least = torch.min(f_taken, dim=-1).values.detach()
    below = (~unsafe) & (d < least)
    leak = d - d.detach() + F.detach() - 1.0
    per_sample = torch.where(below, leak**2, torch.zeros_like(leak))
    return _reduce(per_sample, reduction)


def shield_loss(
    shield: LearnedShield, batch: ReplayBatch, config: ShieldConfig
) -> tuple[torch.Tensor, dict[str, float]]:
    """L^{F-complete} = E_B[L^F + alpha_det L^{F-det} + alpha_nr L^{F-nr}], Section 4.1, plus
    ``config.d_leak`` times ``d_leak_loss`` when it is not 0 (not in the paper).

    Rows with ``batch.allow`` set (``cegis`` progress rows, not in the paper) take L^F on
    min_i F_i(s, a_i) instead of F(s, a): their safe target must open every agent's allowed
    set H_i for that joint action, which a high D(s, a) in F = max(D, min_i F_i) would fit
    without allowing anything. They are left out of ``d_leak_loss`` for the same reason.
    Rows with ``batch.target_agents`` take L^F on max(D, min over the named agents' F_i): the
    ``cegis`` rows of an unsafe pair with K >= 3, whose other agents did not collide (not in
    the paper, whose experiments have K = 2).

    Returns the scalar loss and statistics: each term, the fraction of transitions predicted
    safe (F > t) and labelled unsafe, the unsafe transitions predicted safe, the safe ones
    predicted unsafe, the fraction of individual actions allowed (H_i) on the batch's states,
    and the mean of D and of min_i F_i.
    """
    safety = shield.individual_safety(batch.obs)
    F, f_taken, d = shield.joint_terms(batch.obs, batch.state, batch.joint_actions, safety)
    target = safety_target(batch.unsafe, config.eps_f)
    fitted, f_fit = F, f_taken
    if batch.target_agents is not None:
        # The other agents' F_i can never be the min (F_i <= 1 < 2): the target reaches only
        # the named agents.
        f_fit = torch.where(batch.target_agents, f_taken, torch.full_like(f_taken, 2.0))
        fitted = mix_safety(d, f_fit, config.network.min_gradient)
    leak_excluded = batch.unsafe
    if batch.allow is not None:
        fitted = torch.where(batch.allow, least_safety(f_fit, config.network.min_gradient), fitted)
        leak_excluded = batch.unsafe | batch.allow
    loss_f = mse_safety_loss(fitted, target)
    loss_det = determinism_loss(f_taken, config.network.threshold, config.eps_f)
    loss_nr = nonredundancy_loss(f_taken, d)
    loss = loss_f + config.alpha_det * loss_det + config.alpha_nr * loss_nr
    if config.d_leak:
        loss = loss + config.d_leak * d_leak_loss(F, f_taken, d, leak_excluded)
    with torch.no_grad():
        predicted_safe = F > config.network.threshold
        unsafe = batch.unsafe
        safe = ~unsafe
        allowed = safety > config.network.threshold
        stats = {
            "shield_loss": float(loss.detach()),
            "shield_loss_f": float(loss_f.detach()),
            "shield_loss_det": float(loss_det.detach()),
            "shield_loss_nr": float(loss_nr.detach()),
            "shield_predicted_safe": float(predicted_safe.float().mean()),
            "shield_labelled_unsafe": float(unsafe.float().mean()),
            "shield_false_safe": _ratio(int((predicted_safe & unsafe).sum()), int(unsafe.sum())),
            "shield_false_unsafe": _ratio(int((~predicted_safe & safe).sum()), int(safe.sum())),
            "shield_false_safe_rows": float((predicted_safe & unsafe).sum()),
            "shield_unsafe_rows": float(unsafe.sum()),
            "shield_false_unsafe_rows": float((~predicted_safe & safe).sum()),
            "shield_safe_rows": float(safe.sum()),
            "shield_allowed_fraction": float(allowed.float().mean()),
            "shield_d_mean": float(d.mean()),
            "shield_min_fi_mean": float(torch.min(f_taken, dim=-1).values.mean()),
        }
    return loss, stats


def _ratio(count: float, total: float) -> float:
    """``count / total``; NaN when ``total`` is 0 (no rows of that kind: no estimate)."""
    return count / total if total else math.nan


RATIO_STATS = {
    "shield_false_safe": ("shield_false_safe_rows", "shield_unsafe_rows"),
    "shield_false_unsafe": ("shield_false_unsafe_rows", "shield_safe_rows"),
}
"""Rates of a round computed from the counts summed over all its minibatches (a mean of
per-minibatch ratios would count a minibatch without unsafe rows as 0 and bias the false-safe
rate down); NaN when the round saw no row of the kind. The counts are summed, not averaged."""

MAY_BE_NAN = frozenset(RATIO_STATS)
"""Statistics that are NaN, not an error, when a round has no row to estimate them from."""


PRIORITY_FLOOR = 1e-3
"""Added to every unsafe transition's loss before prioritising, so that none has weight 0."""


def unsafe_priorities(
    shield: LearnedShield, buffer: ReplayBuffer, config: ShieldConfig, chunk: int = 8192
) -> np.ndarray | None:
    """(L^F(s, a) + PRIORITY_FLOOR)^alpha of every held unsafe transition [U], in the order of
    ``buffer.unsafe_steps()``; None when the sampling is uniform or nothing is unsafe.
    """
    if config.unsafe_priority == 0.0 or config.unsafe_fraction == 0.0:
        return None
    envs, steps = buffer.unsafe_steps()
    if envs.size == 0:
        return None
    losses = np.empty(envs.size, np.float64)
    with torch.no_grad():
        for start in range(0, envs.size, chunk):
            rows = slice(start, start + chunk)
            batch = buffer.gather(envs[rows], steps[rows]).to(shield.device)
            F, _, _ = shield.joint_terms(batch.obs, batch.state, batch.joint_actions)
            target = safety_target(batch.unsafe, config.eps_f)
            losses[rows] = mse_safety_loss(F, target, "none").double().cpu().numpy()
    weights: np.ndarray = (losses + PRIORITY_FLOOR) ** config.unsafe_priority
    return weights


class BatchSampler(Protocol):
    """Draws one shield minibatch of ``batch_sequences`` x ``sequence_length`` rows: the
    paper's draws (``sample_minibatch``), or those mixed with counterexample rows
    (``shieldkit.cegis.store.StoreSampler``)."""

    def __call__(
        self,
        buffer: ReplayBuffer,
        config: ShieldConfig,
        rng: np.random.Generator,
        weights: np.ndarray | None,
    ) -> ReplayBatch:
        """One minibatch from ``buffer`` (``weights``: ``unsafe_priorities`` of the round)."""
        ...


def sample_minibatch(
    buffer: ReplayBuffer,
    config: ShieldConfig,
    rng: np.random.Generator,
    weights: np.ndarray | None = None,
) -> ReplayBatch:
    """The paper's shield minibatch: ``batch_sequences`` sequences of ``sequence_length`` steps
    of the replay buffer (``ReplayBuffer.sample`` with ``unsafe_fraction`` and ``weights``)."""
    return buffer.sample(
        config.batch_sequences, config.sequence_length, rng, config.unsafe_fraction, weights
    )


def shield_update(
    shield: LearnedShield,
    optimizer: torch.optim.Optimizer,
    buffer: ReplayBuffer,
    config: ShieldConfig,
    rng: np.random.Generator,
    sampler: BatchSampler | None = None,
) -> dict[str, float]:
    """One update round: ``updates_per_round`` Adam steps on minibatches of the buffer.

    Each minibatch is ``batch_sequences`` sequences of ``sequence_length`` steps (paper:
    10 steps of 16 x 10 every 1000 env steps; ``unsafe_fraction`` of them around unsafe steps,
    drawn by ``unsafe_priorities`` evaluated once at the start of the round). ``sampler``
    draws each minibatch (None: ``sample_minibatch``, the paper's draws; the ``cegis`` method,
    not in the paper, mixes in counterexample rows). Returns the statistics of shield_loss
    averaged over the round (over the whole minibatch, store rows included), plus
    ``shield_updates``. Raises NonFiniteError if the loss is not finite.
    """
    draw = sample_minibatch if sampler is None else sampler
    shield.train()
    device = shield.device
    totals: dict[str, float] = {}
    weights = unsafe_priorities(shield, buffer, config)
    for _ in range(config.updates_per_round):
        batch = draw(buffer, config, rng, weights).to(device)
        loss, stats = shield_loss(shield, batch, config)
        if not torch.isfinite(loss):
            bad = [f"{n} = {v}" for n, v in stats.items() if not math.isfinite(v)]
            where = f" ({', '.join(bad[:2])})" if bad else ""
            raise NonFiniteError(f"shield loss became {loss.item()}{where}")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        for name, value in stats.items():
            totals[name] = totals.get(name, 0.0) + value
    return round_statistics(totals, config.updates_per_round)


def round_statistics(totals: dict[str, float], updates: int) -> dict[str, float]:
    """A round's statistics from the sums of its ``updates`` minibatches' ``shield_loss``
    stats: row counts stay sums, the ratios of ``RATIO_STATS`` are taken of the summed counts
    (NaN without rows), everything else is averaged; plus ``shield_updates``."""
    counts = {c for pair in RATIO_STATS.values() for c in pair}
    out = {name: value if name in counts else value / updates for name, value in totals.items()}
    for name, (count, total) in RATIO_STATS.items():
        if count in out:
            out[name] = _ratio(out[count], out[total])
    out["shield_updates"] = float(updates)
    return out


DIAGNOSTIC_COLUMNS = (
    "unsafe_held",
    "false_safe_held",
    "logit_p01",
    "logit_p50",
    "logit_p99",
    "logit_absmax",
    "d_max_share",
)
"""``shield_diagnostics``: unsafe transitions held; the share of them the shield rates safe
(F > t, over all of them: unbiased; NaN when none is held); percentiles and the largest |value|
of the raw logits F_i* on an evenly spaced sample of the held transitions (the paper's
stop-gradient lets them drift); the share of that sample where D is the max of F."""


def evenly_spaced_sample(buffer: ReplayBuffer, rows: int = 4096) -> ReplayBatch:
    """Up to ``rows`` held transitions evenly spaced over the buffer (no randomness), as a batch
    (``ReplayBuffer.gather``): the sample every diagnostic of a round is taken on."""
    held = len(buffer)
    index = np.unique(np.linspace(0, held - 1, min(rows, held)).astype(np.int64))
    return buffer.gather(index % buffer.num_envs, index // buffer.num_envs)


def shield_diagnostics(
    shield: LearnedShield,
    buffer: ReplayBuffer,
    config: ShieldConfig,
    sample_rows: int = 4096,
    chunk: int = 8192,
    sample: ReplayBatch | None = None,
) -> dict[str, float]:
    """The ``DIAGNOSTIC_COLUMNS`` of the shield on ``buffer`` (no gradient, no randomness: the
    training is unchanged). Cost: one forward pass over the held unsafe transitions and one over
    ``sample_rows`` evenly spaced held transitions (``sample``, when the caller has already
    drawn them with ``evenly_spaced_sample``)."""
    envs, steps = buffer.unsafe_steps()
    false_safe = 0
    with torch.no_grad():
        for start in range(0, envs.size, chunk):
            rows = slice(start, start + chunk)
            batch = buffer.gather(envs[rows], steps[rows]).to(shield.device)
            F, _, _ = shield.joint_terms(batch.obs, batch.state, batch.joint_actions)
            false_safe += int((F > config.network.threshold).sum())
        held = len(buffer)
        out = {"unsafe_held": float(envs.size), "false_safe_held": _ratio(false_safe, envs.size)}
        if held == 0:
            nan = math.nan
            out.update(dict.fromkeys(DIAGNOSTIC_COLUMNS[2:], nan))
            return out
        if sample is None:
            sample = evenly_spaced_sample(buffer, sample_rows)
        sample = sample.to(shield.device)
        logits = shield.individual_logits(sample.obs).double().flatten()
        _, f_taken, d = shield.joint_terms(sample.obs, sample.state, sample.joint_actions)
        q = torch.quantile(logits, torch.tensor([0.01, 0.5, 0.99], dtype=torch.float64))
        out.update(
            logit_p01=float(q[0]),
            logit_p50=float(q[1]),
            logit_p99=float(q[2]),
            logit_absmax=float(logits.abs().max()),
            d_max_share=float((d > torch.min(f_taken, dim=-1).values).double().mean()),
        )
    return out


def make_shield_optimizer(shield: LearnedShield, config: ShieldConfig) -> torch.optim.Adam:
    """Adam over all shield parameters with the config's learning rate (Hyperparameters)."""
    return adam(shield.parameters(), config.lr)
