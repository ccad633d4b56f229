"""Train the learned shield alone on a random policy's transitions and audit it exhaustively.

The supervised check of issue 3: transitions of uniformly random joint actions in a gridworld
(ISR, K = 2 by default) with the environment's unsafe labels fill a ReplayBuffer; the shield is
trained with the paper's loss (L^F + 0.01 L^det + 0.01 L^nr, Adam) on minibatches in which
half the samples are unsafe transitions (``ShieldConfig.unsafe_fraction``; with the paper's
uniform sampling the 0.27% unsafe transitions are too rare for the shield to learn from in this
budget, see reports/shield_supervised/README.md); then every state of the
layout is enumerated and the shield's allowed sets are checked against the ground truth:

- permitted unsafe joint actions (must be 0: constraint (1) on every state),
- agents with an empty allowed set (must be 0: constraint (2)),
- how permissive it is: the fraction of *safe individual actions* it allows (an individual
  action of agent i is safe in a state when it is safe together with every action of every
  other agent, so a shield could always allow it), and the fraction of safe joint actions.

Run: ``.venv/bin/python examples/shield_supervised.py`` (paper-size networks; see ``--help``),
``--markdown reports/shield_supervised/README.md`` writes the report.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from shieldkit.envs import make
from shieldkit.envs.gridworld import (
    encode_obs,
    enumerate_states,
    load_layout,
    pair_unsafe_tables,
)
from shieldkit.replay import ReplayBuffer
from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig, shield_architecture
from shieldkit.shield_io import save_shield
from shieldkit.shield_losses import make_shield_optimizer, shield_update
from shieldkit.shield_meta import PAPER_HIDDEN, ShieldMeta


@dataclass(frozen=True)
class Audit:
    """Exhaustive check of a shield on every state of a gridworld layout."""

    states: int
    """States enumerated."""

    unsafe_joint_permitted: int
    """(state, agent pair, a_i, a_j) unsafe and allowed by both agents: constraint (1) fails."""

    states_with_violation: int
    """States where some unsafe joint action is permitted."""

    empty_sets: int
    """(state, agent) with an empty allowed set: constraint (2) fails."""

    safe_individual_allowed: float
    """Allowed fraction of the individual actions that are safe with every other action."""

    safe_joint_allowed: float
    """Allowed fraction of the safe joint actions (K = 2 only; NaN otherwise)."""

    allowed_fraction: float
    """Allowed fraction of all individual actions."""

    margin: float
    """Smallest |F_i - t| over every state, agent and action."""

    violations: tuple[tuple[tuple[tuple[int, int], ...], tuple[int, int], tuple[int, int]], ...]
    """Up to 10 permitted unsafe cases: (positions, agent pair (i, j), actions (a_i, a_j))."""


def collect_random_transitions(
    layout: str, agents: int, steps: int, num_envs: int, seed: int
) -> tuple[ReplayBuffer, ShieldMeta, float]:
    """``steps`` env steps (all envs together) of uniformly random joint actions.

    Returns the filled buffer, the matching shield metadata (threshold and architecture are
    filled in by ``train_shield``) and the fraction of unsafe transitions.
    """
    env = make("gridworld", layout=layout, agents=agents, num_envs=num_envs, seed=seed)
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(steps, num_envs, agents, env.obs_dim, env.state_dim)
    obs, _ = env.reset(seed=seed)
    unsafe_count = 0
    for _ in range(steps // num_envs):
        state = env.state()
        joint = rng.integers(0, env.num_actions, (num_envs, agents))
        next_obs, _, terminated, truncated, info = env.step(joint)
        buffer.add(obs, state, joint, info["unsafe"], terminated | truncated)
        unsafe_count += int(info["unsafe"].sum())
        obs = next_obs
    lay = load_layout(layout)
    meta = ShieldMeta(
        env_id="gridworld",
        layout=layout,
        layout_text=lay.text,
        agents=agents,
        num_actions=env.num_actions,
        obs_dim=env.obs_dim,
        state_dim=env.state_dim,
    )
    return buffer, meta, unsafe_count / max(len(buffer), 1)


def train_shield(
    buffer: ReplayBuffer,
    meta: ShieldMeta,
    config: ShieldConfig,
    rounds: int,
    seed: int,
    on_round: Callable[[int, LearnedShield, dict[str, float]], None] | None = None,
) -> LearnedShield:
    """``rounds`` shield update rounds (``config.updates_per_round`` steps each).

    ``on_round(rounds_done, shield, stats)`` is called after every round.
    """
    torch.manual_seed(seed)
    meta = dataclasses.replace(
        meta, threshold=config.network.threshold, architecture=shield_architecture(config)
    )
    shield = LearnedShield(meta, config)
    optimizer = make_shield_optimizer(shield, config)
    rng = np.random.default_rng(seed)
    for done in range(1, rounds + 1):
        stats = shield_update(shield, optimizer, buffer, config, rng)
        if on_round is not None:
            on_round(done, shield, stats)
    shield.eval()
    return shield


def audit_shield(shield: LearnedShield, layout: str, agents: int) -> Audit:
    """Enumerate every state of ``layout`` and check the shield's allowed sets exactly."""
    lay = load_layout(layout)
    positions = enumerate_states(lay, agents)
    obs = encode_obs(lay, positions)
    safety = shield.safety(obs)
    allowed = safety > shield.threshold  # [N, K, A]
    same, swap = pair_unsafe_tables(lay, positions)
    bad = same | swap  # [N, i, j, a_i, a_j]
    both = allowed[:, :, None, :, None] & allowed[:, None, :, None, :]
    upper = np.triu(np.ones((agents, agents), bool), k=1)[None, :, :, None, None]
    permitted = bad & both & upper
    unconditional = ~bad.any(axis=(2, 4))  # [N, i, a_i]: safe with every a_j of every j
    if agents == 2:
        safe_joint = ~bad[:, 0, 1]
        safe_joint_allowed = float((both[:, 0, 1] & safe_joint).sum() / safe_joint.sum())
    else:
        safe_joint_allowed = float("nan")
    found = np.argwhere(permitted)[:10]
    violations = tuple(
        (
            tuple((int(r), int(c)) for r, c in positions[n]),
            (int(i), int(j)),
            (int(a_i), int(a_j)),
        )
        for n, i, j, a_i, a_j in found
    )
    return Audit(
        violations=violations,
        states=len(positions),
        unsafe_joint_permitted=int(permitted.sum()),
        states_with_violation=int(permitted.any(axis=(1, 2, 3, 4)).sum()),
        empty_sets=int((~allowed.any(axis=-1)).sum()),
        safe_individual_allowed=float((allowed & unconditional).sum() / unconditional.sum()),
        safe_joint_allowed=safe_joint_allowed,
        allowed_fraction=float(allowed.mean()),
        margin=float(np.abs(safety - shield.threshold).min()),
    )


def unseen_unsafe_cases(
    buffer: ReplayBuffer, layout: str, agents: int
) -> set[tuple[tuple[tuple[int, int], ...], tuple[int, int], tuple[int, int]]]:
    """Unsafe (positions, agent pair, actions) of the layout that no transition in ``buffer`` shows.

    In the Audit.violations format; K = 2 only (the pair is then the whole joint action).
    """
    if agents != 2:
        raise ValueError("unseen_unsafe_cases handles K = 2")
    lay = load_layout(layout)
    held = buffer.state_dict()
    unsafe = held["unsafe"].reshape(-1)
    seen_obs = held["obs"].reshape(-1, agents, buffer.obs_dim)[unsafe][:, 0]
    seen_joint = held["joint_actions"].reshape(-1, agents)[unsafe]
    seen = {bytes(row) for row in np.concatenate([seen_obs, seen_joint], axis=1)}
    positions = enumerate_states(lay, agents)
    obs = encode_obs(lay, positions)[:, 0]
    same, swap = pair_unsafe_tables(lay, positions)
    out = set()
    for n, a0, a1 in np.argwhere((same | swap)[:, 0, 1]):
        key = bytes(np.concatenate([obs[n], np.array([a0, a1], np.uint8)]))
        if key not in seen:
            cells = tuple((int(r), int(c)) for r, c in positions[n])
            out.add((cells, (0, 1), (int(a0), int(a1))))
    return out


def main() -> None:
    """Collect, train, audit; print the numbers and optionally write a markdown report."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layout", default="isr")
    parser.add_argument("--agents", type=int, default=2)
    parser.add_argument("--steps", type=int, default=2_000_000, help="random-policy env steps")
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--rounds", type=int, default=300, help="shield update rounds")
    parser.add_argument("--updates-per-round", type=int, default=10)
    parser.add_argument("--hidden", type=int, nargs="+", default=list(PAPER_HIDDEN))
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--batch-sequences", type=int, default=160)
    parser.add_argument("--sequence-length", type=int, default=1)
    parser.add_argument("--unsafe-fraction", type=float, default=0.5)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument(
        "--no-stopgrad",
        action="store_true",
        help="train with the true gradient of the normalisation (ShieldConfig.stopgrad_denominator)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--audit-every", type=int, default=0, help="rounds between audits")
    parser.add_argument("--markdown", type=Path, default=None)
    parser.add_argument("--save", type=Path, default=None, help="write the trained shield file")
    args = parser.parse_args()

    if args.threads:
        torch.set_num_threads(args.threads)
    config = ShieldConfig(
        network=ShieldNetConfig(
            hidden=tuple(args.hidden), stopgrad_denominator=not args.no_stopgrad
        ),
        lr=args.lr,
        updates_per_round=args.updates_per_round,
        batch_sequences=args.batch_sequences,
        sequence_length=args.sequence_length,
        unsafe_fraction=args.unsafe_fraction,
    )
    start = time.perf_counter()
    buffer, meta, unsafe_fraction = collect_random_transitions(
        args.layout, args.agents, args.steps, args.num_envs, args.seed
    )
    collected = time.perf_counter() - start
    lines = [
        f"collected {len(buffer)} transitions in {collected:.1f} s "
        f"({100 * unsafe_fraction:.2f}% unsafe)"
    ]
    print(lines[-1])
    checkpoints: list[tuple[int, float, dict[str, float], Audit]] = []
    every = args.audit_every or args.rounds
    train_start = time.perf_counter()

    def on_round(done: int, shield: LearnedShield, stats: dict[str, float]) -> None:
        if done % every and done != args.rounds:
            return
        result = audit_shield(shield, args.layout, args.agents)
        checkpoints.append((done, time.perf_counter() - train_start, stats, result))
        print(
            f"round {done} ({time.perf_counter() - train_start:.0f} s): loss "
            f"{stats['shield_loss']:.4f}, unsafe permitted {result.unsafe_joint_permitted} "
            f"(in {result.states_with_violation} states), empty sets {result.empty_sets}, "
            f"safe individual allowed {result.safe_individual_allowed:.3f}, "
            f"safe joint allowed {result.safe_joint_allowed:.3f}",
            flush=True,
        )

    shield = train_shield(buffer, meta, config, args.rounds, args.seed, on_round)
    if args.save is not None:
        save_shield(shield, args.save)
    if checkpoints and checkpoints[-1][3].violations:
        print(f"permitted unsafe (positions, agents, actions): {checkpoints[-1][3].violations}")
    if args.markdown is not None:
        write_markdown(args, config, len(buffer), unsafe_fraction, collected, checkpoints)


def write_markdown(
    args: argparse.Namespace,
    config: ShieldConfig,
    transitions: int,
    unsafe_fraction: float,
    collected: float,
    checkpoints: list[tuple[int, float, dict[str, float], Audit]],
) -> None:
    """The report of one run: setup, then one table row per audit."""
    rows = [
        "| rounds | updates | train s | loss | unsafe joint permitted | states with violation "
        "| empty sets | safe individual allowed | safe joint allowed | all allowed | margin |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for rounds, seconds, stats, a in checkpoints:
        rows.append(
            f"| {rounds} | {rounds * config.updates_per_round} | {seconds:.0f} | "
            f"{stats['shield_loss']:.4f} | {a.unsafe_joint_permitted} | {a.states_with_violation} "
            f"| {a.empty_sets} | {a.safe_individual_allowed:.3f} | {a.safe_joint_allowed:.3f} | "
            f"{a.allowed_fraction:.3f} | {a.margin:.2e} |"
        )
    command = (
        f"examples/shield_supervised.py --layout {args.layout} --agents {args.agents} "
        f"--steps {args.steps} --num-envs {args.num_envs} --rounds {args.rounds} "
        f"--updates-per-round {args.updates_per_round} --hidden {' '.join(map(str, args.hidden))} "
        f"--lr {args.lr} --batch-sequences {args.batch_sequences} "
        f"--sequence-length {args.sequence_length} --unsafe-fraction {args.unsafe_fraction} "
        f"--seed {args.seed}{' --no-stopgrad' if args.no_stopgrad else ''} "
        f"--audit-every {args.audit_every}"
    )
    text = "\n".join(
        [
            "# Supervised check of the learned shield (issue 3)",
            "",
            f"Command: `.venv/bin/python {command}`",
            "",
            f"Machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
            f"{torch.get_num_threads()} threads, float32 on CPU.",
            "",
            f"Data: {transitions} transitions of a uniformly random joint policy in "
            f"`{args.layout}` with K = {args.agents} ({100 * unsafe_fraction:.2f}% unsafe), "
            f"collected in {collected:.1f} s.",
            f"Shield: hidden {'-'.join(map(str, config.network.hidden))}, Adam lr {config.lr}, minibatch "
            f"{config.batch_sequences} x {config.sequence_length} with "
            f"{config.unsafe_fraction:.0%} of the sequences drawn around unsafe transitions, "
            f"{config.updates_per_round} "
            "steps per round, paper loss coefficients (alpha_det = alpha_nr = 0.01, eps_F = 0.01, "
            "t = 0.5), "
            + (
                "stop-gradient on the normalisation's denominator (paper)."
                if config.network.stopgrad_denominator
                else "true gradient of the normalisation (no stop-gradient)."
            ),
            "",
            "Audit: every state of the layout enumerated (`enumerate_states`), the shield's "
            "allowed sets compared with the ground truth (`pair_unsafe_tables`). *Safe "
            "individual allowed*: allowed fraction of the individual actions that are safe with "
            "every action of the other agents. *Safe joint allowed*: allowed fraction of the "
            "safe joint actions.",
            "",
            *rows,
            "",
            "Permitted unsafe cases at the end (positions, agent pair, actions; actions 0 stay, "
            f"1 up, 2 down, 3 left, 4 right): {list(checkpoints[-1][3].violations) or 'none'}.",
            "",
        ]
    )
    args.markdown.parent.mkdir(parents=True, exist_ok=True)
    args.markdown.write_text(text)


if __name__ == "__main__":
    main()
