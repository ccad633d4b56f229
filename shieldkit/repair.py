"""``shieldkit repair``: turn a gridworld shield that fails verification into one that passes.

The paper learns the shield from interaction only, so a shield can permit a collision in a
state the agents never tried it in. Verification finds every such state; repair uses them:

1. **Targets.** From the shield's allowed sets on every state, the nearest certified sets:
   in each state that violates (1) or (2), the largest safe box inside the shield's own sets
   (only actions are removed, the fewest allowed joint actions are lost: exact, by trying
   every box, ``verify.permissive.best_boxes``); then, while some state is deadlocked
   (property (3)), the largest safe box that keeps a joint action leading towards the goal
   (``verify.liveness.progress_joint_actions``). Every other state keeps its sets. Then, with
   ``RepairConfig.permissive``, the blocked safe actions are given back: every state's target
   becomes a largest safe box, the one closest to the shield's sets (``permissive_targets``),
   so the result blocks the bound of ``verify.permissive`` wherever liveness allows.
2. **Fine-tuning** (learned shields): the F_i networks are trained towards the targets on
   every state at once, the violations as unsafe targets and every other decision as a
   retention target, with a margin around the threshold (a squared hinge), then verified;
   repeated up to ``rounds`` times until the networks alone are certified.
3. **Exception table.** Where the fine-tuned networks still differ from the targets, those
   states get a per-state override stored in the same shield file
   (``shieldkit.exception_table``); by construction the result satisfies (1), (2) and (3), and
   ``load_shield`` serves it through the ``Shield`` protocol.

The output is verified again (exhaustively and with z3) before it is written; a repair that
does not certify exits 1 and writes nothing, and the input file is never modified. Overcooked
shields cannot be repaired this way: their states cannot be enumerated.

A local-view shield (``shieldkit.local_shield``) is repaired for every K on one map instead
(``repair_local``): the compositional check's violations become an exception table keyed by
view code (``local_learning.repair_exceptions``), checked compositionally again, and written
with its certificate of scope "any K on this map" through the same pair
(``write_certified_pair``).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.contract import (
    DEFAULT_REPAIR_ROUNDS,
    DEFAULT_REPAIR_STEPS,
    EXIT_OK,
    EXIT_VIOLATION,
    MIN_MARGIN,
)
from shieldkit.envs.gridworld import (
    NUM_ACTIONS,
    Layout,
    encode_obs,
    pair_unsafe_tables,
)
from shieldkit.errors import ShieldkitError
from shieldkit.exception_table import ExceptionShield
from shieldkit.fileio import atomic_write_text, check_outputs, fsync_dir, run_dir_lock
from shieldkit.shield_meta import Shield
from shieldkit.table import TableShield
from shieldkit.untrusted import resolve_path

REPAIR_METHODS = ("auto", "exhaustive", "both")
"""How a repaired file is verified (``after_method``): ``auto`` picks ``both`` where z3's
whole-space query applies, else ``exhaustive``."""


@dataclass(frozen=True)
class RepairConfig:
    """How ``repair`` fine-tunes a learned shield before it falls back to exceptions."""

    rounds: int = DEFAULT_REPAIR_ROUNDS
    """Fine-tuning rounds, each followed by an exhaustive verification (0: no fine-tuning,
    straight to the exception table)."""
    steps_per_round: int = DEFAULT_REPAIR_STEPS
    """Full-batch Adam steps per round (every state of the layout in each step)."""
    lr: float = 3e-4
    """Adam learning rate of the fine-tuning."""
    margin: float = 0.1
    """Targets sit this far from the threshold: F_i >= t + margin for an allowed action,
    F_i <= t - margin for a blocked one (decisions on the threshold can flip elsewhere)."""
    min_margin: float = MIN_MARGIN
    """The repaired shield's networks decide every entry they decide at least this far from
    t (and farther than its float error bound, ``verify.numerics``): fine-tuning counts as
    certified only then, and the states where the networks stay closer get exception-table
    entries, which decide exactly (``shieldkit.contract.MIN_MARGIN``; 0: only the bound)."""
    batch_states: int = 8192
    """States per fine-tuning step: every state whose sets must change, then a random draw of
    the others as retention (all of them when the layout has at most this many: ISR K = 2)."""
    seed: int = 0
    """Seed of torch and of the retention draws during fine-tuning."""
    permissive: bool = True
    """After making the sets certified, give back the blocked safe actions: every state's
    target is a largest safe box (``permissive_targets``), so the result blocks the bound of
    ``verify.permissive.most_permissive_blocked`` wherever liveness allows it (False: only
    remove actions, the nearest certified sets of ``certified_targets``)."""

    def __post_init__(self) -> None:
        if self.rounds < 0 or self.steps_per_round <= 0 or self.lr <= 0:
            raise ShieldkitError("repair needs rounds >= 0, steps per round > 0 and lr > 0")
        if self.batch_states <= 0:
            raise ShieldkitError("repair needs batch_states > 0")
        if not 0.0 <= self.margin < 0.5:
            raise ShieldkitError("repair margin must be in [0, 0.5)")
        if not 0.0 <= self.min_margin < 0.5:
            raise ShieldkitError(f"repair min_margin must be in [0, 0.5), got {self.min_margin}")


@dataclass(frozen=True)
class _Sets:
    """Allowed sets on every state, in the form the liveness search reads."""

    layout: Layout
    agents: int
    states: np.ndarray
    allowed: np.ndarray
    freeze_on_goal: bool


def _boxes(
    bad: np.ndarray,
    within: np.ndarray | None = None,
    contain: np.ndarray | None = None,
    prefer: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``verify.permissive.best_boxes`` in chunks that bound its memory."""
    from shieldkit.verify.permissive import MAX_BOXES_PER_CHUNK, SUBSETS, best_boxes

    n, k = bad.shape[:2]
    step = max(1, MAX_BOXES_PER_CHUNK // len(SUBSETS) ** k)
    masks = np.zeros((n, k, NUM_ACTIONS), dtype=bool)
    size = np.zeros(n, dtype=np.int64)
    for lo in range(0, n, step):
        sl = slice(lo, lo + step)
        masks[sl], size[sl] = best_boxes(
            bad[sl],
            None if within is None else within[sl],
            None if contain is None else contain[sl],
            prefer=None if prefer is None else prefer[sl],
        )
    return masks, size


def _conflicts(layout: Layout, states: np.ndarray, freeze_on_goal: bool) -> np.ndarray:
    """bool ``[N, K, K, A, A]``: which action pairs of which agent pairs collide, per state."""
    same, swap = pair_unsafe_tables(layout, states, freeze_on_goal)
    return np.asarray(same | swap)


def _make_live(
    layout: Layout,
    states: np.ndarray,
    target: np.ndarray,
    bad: np.ndarray,
    freeze_on_goal: bool,
    prefer: np.ndarray | None = None,
) -> bool:
    """Give each deadlocked state of ``target`` (changed in place) the largest safe box that
    keeps a joint action towards the goal, until no state is deadlocked or N rounds have
    run; whether every state is live."""
    from shieldkit.verify.liveness import check_liveness, progress_joint_actions

    n, k = states.shape[:2]
    for _ in range(n):
        sets = _Sets(layout, k, states, target, freeze_on_goal)
        dead, joint = progress_joint_actions(sets, check_liveness(sets))
        if not len(dead):
            return True
        target[dead], _ = _boxes(
            bad[dead], contain=joint, prefer=None if prefer is None else prefer[dead]
        )
    return False


def certified_targets(
    layout: Layout,
    states: np.ndarray,
    allowed: np.ndarray,
    freeze_on_goal: bool = True,
    bad: np.ndarray | None = None,
) -> np.ndarray:
    """The nearest allowed sets that satisfy (1), (2) and (3): bool ``[N, K, A]``.

    ``states`` int ``[N, K, 2]`` (every state of the layout), ``allowed`` bool ``[N, K, A]``
    (the shield's sets); ``bad``: their ``_conflicts``, when the caller has them. See the
    module docstring for the rule.
    """
    n = states.shape[0]
    bad = _conflicts(layout, states, freeze_on_goal) if bad is None else bad
    target = allowed.copy()
    empty = np.logical_not(np.any(allowed, axis=-1))  # [N, K]
    both = allowed[:, :, None, :, None] & allowed[:, None, :, None, :]
    violating = (bad & both).reshape(n, -1).any(axis=1) & ~empty.any(axis=1)
    fix = np.flatnonzero(violating | empty.any(axis=1))
    if len(fix):
        # Inside the shield's own sets (an empty set may take any action).
        within = np.where(empty[fix][:, :, None], True, allowed[fix])
        masks, size = _boxes(bad[fix], within=within)
        fallback = size == 0
        if fallback.any():
            masks[fallback], _ = _boxes(bad[fix][fallback])
        target[fix] = masks
    _make_live(layout, states, target, bad, freeze_on_goal)
    return target


def permissive_targets(
    layout: Layout,
    states: np.ndarray,
    allowed: np.ndarray,
    certified: np.ndarray,
    freeze_on_goal: bool = True,
    bad: np.ndarray | None = None,
) -> np.ndarray:
    """The most permissive certified sets near the shield's: bool ``[N, K, A]``.

    ``states`` int ``[N, K, 2]`` (every state of the layout), ``allowed`` bool ``[N, K, A]``
    (the shield's sets), ``certified`` (their ``certified_targets``). Every state gets a
    largest safe box (every action where no pair can collide); of several, the one that keeps
    the most joint actions of ``allowed`` (the least change), then the first in subset-code
    order (``verify.permissive.best_boxes``). While some state is deadlocked, it gets the
    largest safe box that keeps a joint action towards the goal (as in ``certified_targets``);
    if that does not make every state live, ``certified`` is returned. ``bad``: the states'
    ``_conflicts``, when the caller has them.
    """
    bad = _conflicts(layout, states, freeze_on_goal) if bad is None else bad
    target = np.ones_like(allowed, dtype=bool)
    conflicted = np.flatnonzero(bad.any(axis=(1, 2, 3, 4)))
    target[conflicted], _ = _boxes(bad[conflicted], prefer=allowed[conflicted])
    if _make_live(layout, states, target, bad, freeze_on_goal, prefer=allowed):
        return target
    return certified


def repair_targets(
    layout: Layout,
    states: np.ndarray,
    allowed: np.ndarray,
    freeze_on_goal: bool = True,
    permissive: bool = True,
) -> np.ndarray:
    """What ``repair`` trains towards: ``certified_targets``, then (``permissive``) the
    ``permissive_targets`` built on them."""
    bad = _conflicts(layout, states, freeze_on_goal)  # once, for both
    targets = certified_targets(layout, states, allowed, freeze_on_goal, bad)
    if permissive:
        targets = permissive_targets(layout, states, allowed, targets, freeze_on_goal, bad)
    return targets


@dataclass(frozen=True)
class RepairOutcome:
    """What ``repair`` did, before and after."""

    shield: Any
    """The repaired shield (an ExceptionShield, or the fine-tuned networks alone, or a
    TableShield for a table input)."""
    before: Any
    """VerificationResult of the input."""
    after: Any
    """VerificationResult of the repaired shield (``after_method``)."""
    rounds: int
    """Fine-tuning rounds run."""
    finetune_certified: bool
    """Whether the fine-tuned networks alone were certified (no exception table needed)."""
    weight_change: float | None
    """||theta' - theta|| / ||theta|| of the F_i networks (None: not fine-tuned)."""
    exception_states: int
    """States the exception table overrides."""
    seconds: float
    """Wall-clock time of the repair, verification included."""

    @property
    def certified(self) -> bool:
        """The repaired shield is certified."""
        return bool(self.after.certified)

    def to_json(self) -> dict[str, Any]:
        """The ``--json`` form: before/after numbers and what changed."""

        def numbers(r: Any) -> dict[str, Any]:
            live = r.liveness
            return {
                "certified": r.certified,
                "violations": r.violations_total,
                "violating_states": r.violating_states,
                "empty_sets": r.empty_total,
                "deadlocked_states": None if live is None else live.deadlocked_total,
                "safe_joint_actions_blocked": r.conservativeness_count,
                "most_permissive_blocked": r.most_permissive_count,
                "safe_joint_actions": r.safe_joint_actions,
                "agreement": None if r.agreement is None else r.agreement.agree,
                "margin": r.margin,
                "float_error_bound": None if r.numerics is None else r.numerics.float_error_bound,
            }

        return {
            "certified": self.certified,
            "before": numbers(self.before),
            "after": numbers(self.after),
            "finetune_rounds": self.rounds,
            "finetune_certified": self.finetune_certified,
            "weight_change": self.weight_change,
            "exception_states": self.exception_states,
            "seconds": round(self.seconds, 3),
        }


def _individual_params(shield: Any) -> list[Any]:
    return [p for p in shield.individual.parameters()]


def finetune(
    shield: Any,
    layout: Layout,
    states: np.ndarray,
    targets: np.ndarray,
    config: RepairConfig,
    steps: int,
) -> None:
    """Train ``shield``'s F_i networks in place towards ``targets`` bool ``[N, K, A]``:
    (max(0, F - (t - m)))^2 on blocked and (max(0, (t + m) - F))^2 on allowed actions, so the
    loss is zero exactly when every decision has the margin m. Each step sees every state
    whose current sets differ from the targets and a random draw of the others (retention),
    ``config.batch_states`` in all (every state when there are no more)."""
    import torch

    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    obs_all = torch.from_numpy(encode_obs(layout, states).astype(np.float32))
    want_all = torch.from_numpy(targets)
    t, m = shield.threshold, max(config.margin, config.min_margin)
    params = _individual_params(shield)
    optim = torch.optim.Adam(params, lr=config.lr)
    full = len(states) <= config.batch_states
    if not full:
        with torch.no_grad():
            now = shield.individual_safety(obs_all) > t
        changed = np.flatnonzero((now != want_all).any(dim=2).any(dim=1).numpy())
        others = np.setdiff1d(np.arange(len(states)), changed)
    shield.train()
    for _ in range(steps):
        if full:
            obs, want = obs_all, want_all
        else:
            fix = changed
            if len(fix) > config.batch_states // 2:
                fix = rng.choice(changed, config.batch_states // 2, replace=False)
            keep = rng.choice(others, min(len(others), config.batch_states - len(fix)), False)
            rows = torch.from_numpy(np.concatenate([fix, keep]))
            obs, want = obs_all[rows], want_all[rows]
        f = shield.individual_safety(obs)
        over = torch.relu(f - (t - m)) * ~want
        under = torch.relu((t + m) - f) * want
        loss = (over.square() + under.square()).sum() / len(obs)
        if float(loss.detach()) == 0.0:
            break
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
    shield.eval()


def finetune_until_certified(
    shield: Any,
    layout: Layout,
    states: np.ndarray,
    targets: np.ndarray,
    config: RepairConfig,
    reach_targets: bool = False,
) -> tuple[Any, int, bool, float]:
    """Fine-tune a copy of the learned ``shield`` towards ``targets`` bool ``[N, K, A]`` on
    ``states`` (``finetune``), ``config.rounds`` rounds at most, each followed by an exhaustive
    verification, until one certifies (``reach_targets``: and its sets are the targets, as a
    certified shield may still block more than they do). Returns (the copy, rounds run,
    certified, the weight change ||theta' - theta|| / ||theta|| of its F_i networks);
    ``shield`` is not modified."""
    from shieldkit.verify.command import verify_shield

    tuned = copy.deepcopy(shield)
    start_params = [p.detach().clone() for p in _individual_params(tuned)]
    rounds, certified = 0, False
    while rounds < config.rounds and not certified:
        rounds += 1
        finetune(tuned, layout, states, targets, config, config.steps_per_round)
        result = verify_shield(tuned, "exhaustive")
        certified = wide_enough(result, config.min_margin)
        if reach_targets and certified:
            certified = not len(_changed(result.extra["evaluation"].allowed, targets))
    change = _weight_change(start_params, [p.detach() for p in _individual_params(tuned)])
    return tuned, rounds, certified, change


def wide_enough(result: Any, min_margin: float) -> bool:
    """A verification result is certified (every decision also beyond its float error bound)
    and its margin is at least ``min_margin``."""
    margin = result.margin
    return bool(result.certified) and (margin is None or margin >= min_margin)


def thin_states(ev: Any, min_margin: float) -> np.ndarray:
    """Indices of the states of an evaluation where some entry lies closer to t than
    ``min_margin`` or than its float error bound (``ShieldEvaluation.error_bound``)."""
    gap = np.abs(ev.safety.astype(np.float64) - ev.threshold)
    bound = 0.0 if ev.error_bound is None else ev.error_bound
    close = (gap < min_margin) | ((gap <= bound) & (np.asarray(bound) > 0))
    out: np.ndarray = np.flatnonzero(close.any(axis=(1, 2)))
    return out


def _weight_change(before: list[Any], after: list[Any]) -> float:
    import torch

    num = sum(float((b - a).square().sum()) for b, a in zip(before, after))
    den = sum(float(b.square().sum()) for b in before)
    return float(torch.tensor(num / den).sqrt()) if den else 0.0


def check_repairable(shield: Shield) -> None:
    """ShieldkitError (one line) unless the shield is a gridworld shield whose states fit in
    memory (repair holds every state's sets; ``verify.streaming.KEEP_EVALUATION_UP_TO``)."""
    if shield.meta.env_id != "gridworld":
        raise ShieldkitError(
            f"shieldkit repair needs a finite gridworld shield; this one is for "
            f"{shield.meta.env_id!r}, whose states cannot be enumerated to repair exhaustively"
        )
    from shieldkit.verify.streaming import KEEP_EVALUATION_UP_TO

    states = state_count(shield)
    if states > KEEP_EVALUATION_UP_TO:
        raise ShieldkitError(
            f"shieldkit repair holds every state in memory and supports up to "
            f"{KEEP_EVALUATION_UP_TO:,} states; this shield's layout has {states:,} with "
            f"K={shield.meta.agents} (verify it with streaming; a streaming repair is not built)"
        )


def after_method(shield: Shield, method: str = "auto") -> str:
    """How a repaired shield is verified: ``auto`` is ``both`` (exhaustive and z3) where z3's
    whole-space query applies (ISR K = 2: seconds), else ``exhaustive`` (z3's per-state
    queries are too slow for a command's default: docs/measurements.md)."""
    if method != "auto":
        return method
    from shieldkit.verify.smt import WHOLE_SPACE_MAX_ENTRIES

    entries = state_count(shield) * shield.meta.agents
    return "both" if entries <= WHOLE_SPACE_MAX_ENTRIES else "exhaustive"


def state_count(shield: Shield) -> int:
    """The states of a gridworld shield's layout with its K agents."""
    from shieldkit.verify.evaluation import shield_layout
    from shieldkit.verify.statespace import StateSpace

    return StateSpace.of(shield_layout(shield), shield.meta.agents).count


def repair(
    shield: Shield, config: RepairConfig | None = None, method: str = "auto"
) -> RepairOutcome:
    """Repair a gridworld shield (see the module docstring); the input is not modified.

    ``method``: how the result is verified (``after_method``)."""
    from shieldkit.verify.command import verify_shield
    from shieldkit.verify.evaluation import evaluate_shield, shield_layout

    cfg = config or RepairConfig()
    start = time.perf_counter()
    check_repairable(shield)
    layout = shield_layout(shield)
    before = verify_shield(shield, "exhaustive")
    ev = before.extra["evaluation"]
    targets = repair_targets(layout, ev.states, ev.allowed, ev.freeze_on_goal, cfg.permissive)
    # A certified input is done, unless it blocks safe actions the targets give back.
    done = wide_enough(before, cfg.min_margin) and not (
        cfg.permissive and len(_changed(ev.allowed, targets))
    )
    candidate: Any = shield
    rounds, tuned_ok = 0, False
    change: float | None = None
    learned = hasattr(shield, "individual") and hasattr(shield, "individual_safety")
    if learned and not done and cfg.rounds > 0:
        tuned, rounds, tuned_ok, change = finetune_until_certified(
            shield, layout, ev.states, targets, cfg, reach_targets=cfg.permissive
        )
        # Keep the fine-tuned networks only if they need no larger a table than the input.
        tuned_sets = evaluate_shield(tuned).allowed
        if tuned_ok or len(_changed(tuned_sets, targets)) <= len(_changed(ev.allowed, targets)):
            candidate = tuned
        else:
            change = None
    exceptions = 0
    if isinstance(shield, TableShield):
        candidate = TableShield(
            layout,
            shield.agents,
            ev.states,
            targets,
            shield.default,
            layout_ref=shield.meta.layout,
            env_config=shield.meta.env_config,
        )
    elif not tuned_ok and not done:
        # The table replaces any table of the input, so it is built against the networks
        # alone: exact overrides where their sets must change and where they decide too close
        # to t (there the table keeps the target sets, decided without floating point).
        base = candidate.base if isinstance(candidate, ExceptionShield) else candidate
        now = evaluate_shield(base)
        rows = np.union1d(_changed(now.allowed, targets), thin_states(now, cfg.min_margin))
        exceptions = len(rows)
        if exceptions:
            candidate = ExceptionShield(base, layout, ev.states[rows], targets[rows])
    after = verify_shield(candidate, after_method(shield, method))
    return RepairOutcome(
        shield=candidate,
        before=before,
        after=after,
        rounds=rounds,
        finetune_certified=tuned_ok,
        weight_change=change,
        exception_states=exceptions,
        seconds=time.perf_counter() - start,
    )


def _changed(allowed: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Indices of the states whose sets (bool ``[N, K, A]``) differ from the targets."""
    out: np.ndarray = np.flatnonzero((allowed != targets).any(axis=(1, 2)))
    return out


def repair_lines(outcome: RepairOutcome, out: Path | None) -> list[str]:
    """What ``shieldkit repair`` prints: before and after, what changed, the verdict."""

    def row(label: str, before: Any, after: Any) -> str:
        return f"{label:<34}{before!s:>12}{after!s:>12}"

    b, a = outcome.before, outcome.after

    def dead(r: Any) -> str:
        return "n/a" if r.liveness is None else f"{r.liveness.deadlocked_total:,}"

    lines = [
        row("", "before", "after"),
        row(
            "(1) allowed unsafe joint actions", f"{b.violations_total:,}", f"{a.violations_total:,}"
        ),
        row("    in states", f"{b.violating_states:,}", f"{a.violating_states:,}"),
        row("(2) empty allowed sets", f"{b.empty_total:,}", f"{a.empty_total:,}"),
        row("(3) deadlocked states", dead(b), dead(a)),
        row(
            "safe joint actions blocked",
            f"{b.conservativeness_count:,}",
            f"{a.conservativeness_count:,}",
        ),
    ]
    if a.most_permissive_count is not None:
        lines.append(
            row(
                "  most permissive possible",
                f"{b.most_permissive_count:,}",
                f"{a.most_permissive_count:,}",
            )
        )

    def num(value: float | None) -> str:
        return "n/a" if value is None else f"{value:.3g}"

    lines.append(row("margin min |F_i - t|", num(b.margin), num(a.margin)))
    lines.append(
        row(
            "  float error bound",
            num(None if b.numerics is None else b.numerics.float_error_bound),
            num(None if a.numerics is None else a.numerics.float_error_bound),
        )
    )
    agree = "n/a" if a.agreement is None else ("agree" if a.agreement.agree else "DISAGREE")
    lines.append(f"exhaustive vs z3 (after)          {agree}")
    if outcome.weight_change is not None:
        lines.append(
            f"fine-tuning                       {outcome.rounds} round(s), weight change "
            f"{outcome.weight_change:.2%}, networks alone "
            f"{'certified' if outcome.finetune_certified else 'not certified'}"
        )
    lines.append(f"exception table                   {outcome.exception_states:,} states")
    lines.append(f"took                              {outcome.seconds:.1f} s")
    if outcome.certified:
        lines.append(f"verdict     CERTIFIED: (1), (2) and (3) hold in every state -> {out}")
    else:
        lines.append("verdict     NOT CERTIFIED: nothing written (see the after column)")
    return lines


def remove_certificate(shield_path: Path) -> None:
    """Delete the certificate beside ``shield_path`` (the file a symlink there points to; a
    symlink stays) and fsync its folder, so that no certificate of an earlier shield survives
    a crash once the new shield is in place. A missing one is fine."""
    from shieldkit.verify import certificate as cert_mod

    real = Path(os.path.realpath(cert_mod.default_certificate_path(shield_path)))
    if real.is_file():
        real.unlink()
        fsync_dir(real.parent)


def save_certified(
    outcome: RepairOutcome, out: Path, method: str
) -> tuple[RepairOutcome, Path | None]:
    """Write the repaired shield to ``out`` (a table as JSON, else safetensors) under the
    lock of its folder, read the file back and verify it with ``method``; when that is
    certified, write its certificate beside it. Returns the outcome with ``after`` the file's
    verification, and the certificate's path (None: the file does not verify; it is left).

    Shield and certificate are written as a pair: the old certificate is removed (and its
    folder fsynced) before the new shield is moved into place, and the new certificate is
    written last, so a crash at any point leaves no certificate or one of the shield on disk.
    """
    from shieldkit.shield_io import save_shield
    from shieldkit.verify import certificate as cert_mod
    from shieldkit.verify.command import load_for_verify, verify_shield

    def save(path: Path) -> None:
        if isinstance(outcome.shield, TableShield):
            outcome.shield.save(path)
        else:
            save_shield(outcome.shield, path)

    def recheck(path: Path) -> tuple[Any, dict[str, Any] | None]:
        reloaded = load_for_verify(path)
        final = verify_shield(reloaded, method)
        cert = cert_mod.build_certificate(final, reloaded, path) if final.certified else None
        return final, cert

    final, cert_path = write_certified_pair(out, save, recheck)
    return dataclasses.replace(outcome, after=final), cert_path


def write_certified_pair(
    out: Path,
    save: Callable[[Path], Any],
    recheck: Callable[[Path], tuple[Any, dict[str, Any] | None]],
) -> tuple[Any, Path | None]:
    """The repaired-shield + certificate pair, for the joint and the local repair alike: under
    the lock of ``out``'s folder, remove the old certificate (and fsync its folder), ``save``
    the shield to ``out``, ``recheck`` the file as written (read back and verified once more:
    its result and certificate, None when it does not certify) and write that certificate
    beside it last. Returns (the result, the certificate's path or None)."""
    from shieldkit.verify import certificate as cert_mod

    # One writer at a time in the output's folder (a run directory, say).
    with run_dir_lock(resolve_path(out).parent):
        remove_certificate(out)
        save(out)
        # The certificate is of the file as written and read back, verified once more.
        final, cert = recheck(out)
        if cert is None:
            return final, None
        return final, cert_mod.write_certificate(cert, cert_mod.default_certificate_path(out))


# -- local-view shields ------------------------------------------------------------------------
@dataclass(frozen=True)
class LocalRepairOutcome:
    """What ``repair_local`` did to a local-view shield, before and after."""

    shield: Any
    """The repaired ``LocalShield`` (the input's kind, with its exception table)."""
    before: Any
    """``CompositionalResult`` of the input on the map."""
    after: Any
    """``CompositionalResult`` of the repaired shield on the map."""
    iterations: int
    """Rounds of blocking that changed the table (``local_learning.repair_exceptions``)."""
    exception_views: int
    """Views the repaired shield's exception table lists (the input's entries included)."""
    views: int
    """Views that can occur on the map (every view of every window class)."""
    allowed_before: int
    """Allowed (view, action) pairs of the input over those views."""
    allowed_after: int
    """Allowed (view, action) pairs of the repaired shield over those views."""
    seconds: float
    """Wall-clock time of the repair, both checks included."""

    @property
    def certified(self) -> bool:
        """The repaired shield passes the compositional check: (1) and (2) for every K."""
        return bool(self.after.certified)

    def to_json(self) -> dict[str, Any]:
        """The ``--json`` form: before/after numbers and what changed."""

        def numbers(r: Any) -> dict[str, Any]:
            return {
                "certified": r.certified,
                "violations": len(r.patterns),
                "violating_pairs": r.violating_pairs,
                "empty_views": r.empty_total,
            }

        return {
            "certified": self.certified,
            "scope": self.after.to_json()["scope"],
            "layout": self.after.layout.name,
            "before": numbers(self.before) | {"allowed_view_actions": self.allowed_before},
            "after": numbers(self.after) | {"allowed_view_actions": self.allowed_after},
            "views": self.views,
            "iterations": self.iterations,
            "exception_views": self.exception_views,
            "seconds": round(self.seconds, 3),
        }


def repair_local(shield: Any, layout: Layout) -> LocalRepairOutcome:
    """Repair a local-view shield (learned or rule table) for every K on ``layout``; the
    input is not modified.

    The compositional check's violations become an exception table keyed by view code
    (``local_learning.repair_exceptions``): in each view that takes part in a violation, only
    the moves the join needs blocked are removed (one side of each violating pair, the mover;
    of two movers, the one whose block removes fewer (view, action) pairs), an emptied set
    keeps {stay}, and a table's
    empty sets get {stay}; every other view keeps its set. A certified input is returned as it
    is. The result is checked again (``verify_compositional``)."""
    from shieldkit.local_learning import repair_exceptions
    from shieldkit.verify.compositional import build_plan, verify_compositional

    start = time.perf_counter()
    before = verify_compositional(shield, layout, max_listed=10)
    repaired = shield
    iterations = 0
    if not before.holds:
        repaired = copy.deepcopy(shield)
        iterations = repair_exceptions(repaired, [layout], blame="fewer")
    after = verify_compositional(repaired, layout, max_listed=10)
    plan = build_plan(shield, layout)
    codes = np.concatenate(plan.codes) if plan.codes else np.zeros(0, dtype=np.int64)

    def allowed(s: Any) -> int:
        return int(np.asarray(s.allowed_for_views(codes)).sum())

    return LocalRepairOutcome(
        shield=repaired,
        before=before,
        after=after,
        iterations=iterations,
        exception_views=len(repaired.exceptions),
        views=len(codes),
        allowed_before=allowed(shield),
        allowed_after=allowed(repaired),
        seconds=time.perf_counter() - start,
    )


def local_repair_lines(outcome: LocalRepairOutcome, out: Path | None) -> list[str]:
    """What ``shieldkit repair LOCAL_SHIELD`` prints: before and after, the verdict."""
    b, a = outcome.before, outcome.after

    def row(label: str, before: Any, after: Any) -> str:
        return f"{label:<40}{before!s:>12}{after!s:>12}"

    lines = [
        f"local-view shield on {a.layout.name}: {outcome.views:,} views can occur there",
        row("", "before", "after"),
        row("(1') allowed unsafe action pairs", f"{len(b.patterns):,}", f"{len(a.patterns):,}"),
        row("     at cell pairs", f"{b.violating_pairs:,}", f"{a.violating_pairs:,}"),
        row("(2') empty views", f"{b.empty_total:,}", f"{a.empty_total:,}"),
        row(
            "allowed (view, action) pairs",
            f"{outcome.allowed_before:,}",
            f"{outcome.allowed_after:,}",
        ),
        f"exception table                         {outcome.exception_views:,} views "
        f"({outcome.iterations} round(s) of blocking)",
        f"took                                    {outcome.seconds:.1f} s",
    ]
    if outcome.certified:
        lines.append(
            f"verdict     CERTIFIED: (1) and (2) hold for any number of agents on "
            f"{a.layout.name} -> {out} (liveness is not part of it: verify --agents K)"
        )
    else:
        lines.append("verdict     NOT CERTIFIED: nothing written (see the after column)")
    return lines


def run_local_repair(args: argparse.Namespace, shield: Any, source: Path, out: Path) -> int:
    """``shieldkit repair LOCAL_SHIELD --out FILE [--layout L] [--json FILE]``: the exception
    table of ``repair_local``, written with its certificate of scope "any K on this map"
    (``write_certified_pair``)."""
    from shieldkit.local_shield import LocalShield
    from shieldkit.verify import certificate as cert_mod
    from shieldkit.verify.command import load_for_verify
    from shieldkit.verify.compositional import layout_for, verify_compositional

    for flag, value, default in (
        ("--rounds", getattr(args, "rounds", None), None),
        ("--steps", getattr(args, "steps", None), None),
        ("--min-margin", getattr(args, "min_margin", None), None),
        ("--method", getattr(args, "method", "auto"), "auto"),
    ):
        if value != default:
            raise ShieldkitError(
                f"{flag} is for shields of K agents: a local-view shield is repaired with an "
                "exception table and checked compositionally"
            )
    layout = layout_for(shield, getattr(args, "layout", None))
    outcome = repair_local(shield, layout)
    written: Path | None = None
    cert_path: Path | None = None
    if outcome.certified:

        def recheck(path: Path) -> tuple[Any, dict[str, Any] | None]:
            reloaded = load_for_verify(path)
            if not isinstance(reloaded, LocalShield):
                raise ShieldkitError(f"{path} does not read back as a local-view shield")
            final = verify_compositional(reloaded, layout, max_listed=10)
            cert = cert_mod.build_certificate(final, reloaded, path) if final.certified else None
            return final, cert

        final, cert_path = write_certified_pair(out, outcome.shield.save, recheck)
        outcome = dataclasses.replace(outcome, after=final)
        if cert_path is None:
            out.unlink()
            raise ShieldkitError(f"the repaired shield read back from {out} does not verify")
        written = out
    lines = local_repair_lines(outcome, written)
    return _report_repair(lines, cert_path, outcome, source, written, args.json)


def set_torch_threads(threads: int) -> None:
    """torch's intra-op threads for the rest of the process (``--threads``; 0: leave torch's
    default). The command's default is one, as in training (``TrainConfig.torch_threads``):
    on a shared 2-core machine torch's two threads wait for each other and a fine-tuning step
    is slower (docs/measurements.md); one thread also makes the fine-tuning reproducible."""
    if threads < 0:
        raise ShieldkitError(f"--threads must be >= 0, got {threads}")
    if threads:
        import torch

        torch.set_num_threads(threads)


def run_repair_command(args: argparse.Namespace) -> int:
    """CLI handler of ``shieldkit repair``."""
    from shieldkit.verify import certificate as cert_mod
    from shieldkit.verify.command import input_run_dirs, load_for_verify

    set_torch_threads(args.threads)
    source = Path(args.path)
    out = Path(args.out)
    shield = load_for_verify(source)
    check_outputs(
        outputs=[
            ("--out", out),
            ("--json", args.json),
            ("the certificate of --out", cert_mod.default_certificate_path(out)),
        ],
        inputs=[
            ("the input shield", cert_mod.shield_file(source)),
            ("the certificate of the input shield", cert_mod.default_certificate_path(source)),
        ],
        input_dirs=input_run_dirs(source),
    )
    if out.is_dir():
        raise ShieldkitError(f"--out {out} is a directory: give a file name")
    from shieldkit.local_shield import LocalShield

    if isinstance(shield, LocalShield):
        return run_local_repair(args, shield, source, out)
    if getattr(args, "layout", None) is not None:
        raise ShieldkitError(
            "--layout is for local-view shields; this shield records its own map and K"
        )
    thin = getattr(args, "min_margin", None)
    defaults = RepairConfig()
    rounds, steps = getattr(args, "rounds", None), getattr(args, "steps", None)
    cfg = RepairConfig(
        rounds=defaults.rounds if rounds is None else rounds,
        steps_per_round=defaults.steps_per_round if steps is None else steps,
        seed=args.seed,
        min_margin=MIN_MARGIN if thin is None else float(thin),
        permissive=getattr(args, "permissive", True),
    )
    check_repairable(shield)
    method = after_method(shield, args.method)
    outcome = repair(shield, cfg, method="exhaustive")
    written = None
    if outcome.certified:
        outcome, cert_path = save_certified(outcome, out, method)
        if cert_path is None:
            out.unlink()
            raise ShieldkitError(f"the repaired shield read back from {out} does not verify")
        written = out
    lines = repair_lines(outcome, written)
    return _report_repair(
        lines, cert_path if written else None, outcome, source, written, args.json
    )


def _report_repair(
    lines: list[str],
    cert_path: Path | None,
    outcome: Any,
    source: Path,
    written: Path | None,
    json_path: str | None,
) -> int:
    """Print a repair's summary and certificate path, write its ``--json``, and give the
    exit code: 0 when the repaired shield is certified, 1 when not."""
    print("\n".join(lines))
    if cert_path is not None:
        print(f"certificate {cert_path}")
    if json_path:
        data = outcome.to_json() | {
            "input": str(source),
            "output": str(written) if written else None,
        }
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(json_path, json.dumps(data, indent=2) + "\n")
    return EXIT_OK if outcome.certified else EXIT_VIOLATION
