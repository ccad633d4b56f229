"""The shielded MAPPO trainer (Sections 3.2 and 4.2, Hyperparameters).

``Trainer.run`` is the paper's algorithm, one loop over B environments stepped together: act
(actions sampled from the policy masked by H_i(s) of the current shield), step, store the
transition in the shield's replay buffer and the policy's rollout segment; every
``shield.update_every`` environment steps (summed over the B envs) one shield update round
(``shieldkit.shield_losses.shield_update``); every ``mappo.episodes_per_update`` finished
episodes one MAPPO update round on the steps collected since the previous one. Methods:

- ``shielded``: the learned shield is pre-posed: actions are sampled from the policy masked by
  H_i(s) = shield.allowed_mask(obs) of the shield as it is at that step; the mask is recorded
  and the PPO ratio, entropy and L^US of that step use it.
- ``unshielded``: plain MAPPO (all actions allowed, no shield is trained).
- ``reward-aug``: unshielded, and ``reward_aug_penalty`` is added to the training reward of
  every unsafe step. ``metrics.csv`` always logs the environment's original reward.
- ``cegis`` (not in the paper): ``shielded`` with a ``ShieldSchedule`` handed in
  (``shieldkit.cegis.schedule.CegisSchedule``, built by ``shieldkit.train_command``), which
  the trainer calls before every shield round and after the last step, and whose sampler
  draws the shield's minibatches. Acting, the recorded masks and the MAPPO losses are those of
  ``shielded``: every step's mask is the H_i(s) of the shield that masked that step.

Run directory (its file names, the resume comparison and the metrics reader:
``shieldkit.run_dir``; the checkpoint: ``shieldkit.checkpoint``): ``config.json``,
``metrics.csv`` (one row per finished episode), ``checkpoint.pt`` (resumable),
``policy.safetensors``, when shielded ``shield.safetensors`` and ``shield_diagnostics.csv``,
and the schedule's logs (``cegis``: ``counterexamples.csv``). A checkpoint is written every
``checkpoint_every`` steps and at the end; the logs are truncated back to the checkpoint on
resume, so a run killed at any moment and resumed writes the same files as an uninterrupted
run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol, TextIO

import numpy as np
import torch

from shieldkit.checkpoint import (
    TrainerCheckpoint,
    capture_env_state,
    check_resumable,
    cut_log,
    read_run_checkpoint,
    restore_env_state,
    sha256_prefix,
    write_log,
    write_run_checkpoint,
)
from shieldkit.config import SHIELDED_METHODS, TrainConfig, config_to_dict
from shieldkit.errors import NonFiniteError, ShieldkitError
from shieldkit.fileio import atomic_write_text, run_dir_lock
from shieldkit.mappo import MappoPolicy, PolicyBatch, check_finite, gae, mappo_update
from shieldkit.mappo import sample_actions as _sample_actions
from shieldkit.nets import adam
from shieldkit.policy_io import save_policy
from shieldkit.run_dir import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    DIAGNOSTICS_FILE,
    METRICS_FILE,
    POLICY_COLUMNS,
    POLICY_FILENAME,
    SEARCH_FILE,
    SHIELD_COLUMNS,
    SHIELD_FILENAME,
    metric_columns,
    read_config,
    upgrade_config,
)
from shieldkit.shield import allowed_actions
from shieldkit.shield_losses import BatchSampler
from shieldkit.untrusted import parse_json

DIAGNOSTICS_EVERY = 10
"""Shield rounds between two rows of ``shield_diagnostics.csv`` (round 0 is the first)."""


@dataclass(frozen=True)
class RunResult:
    """What ``Trainer.run`` returns."""

    out_dir: Path
    """The run directory."""
    env_steps: int
    """Environment steps done (all parallel environments together)."""
    episodes: int
    """Finished episodes."""
    finished: bool
    """True when ``total_steps`` were reached (False when stopped by ``stop_at_steps``)."""
    resumed_from: int | None
    """Steps of the checkpoint this run resumed from (None: a fresh run)."""
    seconds: float
    """Wall time of this call."""
    signal: int | None = None
    """The signal (SIGTERM, SIGINT) that stopped the run after a checkpoint; None otherwise."""


class ShieldSchedule(Protocol):
    """What a method adds around the shield rounds (``cegis``:
    ``shieldkit.cegis.schedule.CegisSchedule``). The trainer calls ``before_shield_round``
    before each regular shield round and ``after_last_step`` once after the last environment
    step; both may run extra rounds through ``Trainer.update_shield``. The schedule keeps its
    logs in the run directory and its part of the checkpoint."""

    logs: ClassVar[dict[str, str]]
    """The schedule's logs in the run directory: ``{file name: the checkpoint entry holding its
    length}`` (each is cut back to that length on resume)."""

    def sampler(self) -> BatchSampler:
        """The minibatch draws of a regular shield round."""
        ...

    def masking_shield(self, shield: Any) -> Any:
        """The shield that masks the policy, given the one being trained."""
        ...

    def before_shield_round(self, trainer: Trainer, shield_round: int) -> None:
        """Called before regular shield round ``shield_round`` (0 = the first)."""
        ...

    def after_last_step(self, trainer: Trainer, shield_round: int) -> None:
        """Called once after the last environment step (``shield_round``: rounds done)."""
        ...

    def open_log(self, out_dir: Path) -> None:
        """Open the schedule's logs in ``out_dir`` for appending."""
        ...

    def close(self) -> None:
        """Close the logs."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """The checkpoint's entries of the schedule (after flushing its logs)."""
        ...

    def load_state_dict(self, state: dict[str, Any], shield: Any, out_dir: Path) -> None:
        """Restore ``state_dict`` output; cut the logs in ``out_dir`` back to their lengths."""
        ...


ScheduleFactory = Callable[[TrainConfig, Any], ShieldSchedule]
"""Builds a run's ``ShieldSchedule`` from its config and environment (e.g. the
``CegisSchedule`` class)."""


def open_diagnostics(path: Path) -> tuple[TextIO, tuple[str, ...]]:
    """``shield_diagnostics.csv`` opened for appending (its header written when it is empty),
    and the columns its rows hold. A file begun by an older shieldkit keeps its own header, so
    a resumed run's rows still match it: they hold only those columns."""
    from shieldkit.mappo import POLICY_LEVEL_COLUMNS
    from shieldkit.shield_losses import DIAGNOSTIC_COLUMNS

    columns = ("env_steps", "shield_round", *DIAGNOSTIC_COLUMNS, *POLICY_LEVEL_COLUMNS)
    log = open(path, "a+", newline="")
    if log.tell() == 0:
        log.write(",".join(columns) + "\n")
        log.flush()
        return log, columns
    log.seek(0)
    held = tuple(log.readline().strip().split(","))
    log.seek(0, os.SEEK_END)
    if held[:2] != columns[:2] or not set(held) <= set(columns):
        log.close()
        raise ShieldkitError(f"{path}: not a shieldkit diagnostics log; choose another --out")
    return log, held


def _fmt(value: float | None) -> str:
    if value is None:
        return ""
    return f"{value:.7g}"


def _make_env(config: TrainConfig) -> Any:
    from shieldkit.envs import make

    options = dict(config.env_config)
    if config.horizon is not None:
        options["horizon"] = config.horizon
    return make(
        config.env,
        layout=config.resolved_layout,
        agents=config.agents,
        num_envs=config.num_envs,
        seed=config.seed,
        **options,
    )


def _env_config_dict(env: Any) -> dict[str, Any]:
    cfg = getattr(env, "config", None)
    if cfg is not None and dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))
    return {}


class Trainer:
    """Shielded (or baseline) MAPPO on one environment; ``run()`` trains to ``total_steps``.

    ``Trainer(config, out_dir)`` builds everything from ``config`` (seeded) and, when
    ``out_dir`` holds a checkpoint, continues from it (``resume=False`` refuses instead).
    ``schedule`` builds the method's ``ShieldSchedule`` from ``(config, env)``; ``cegis``
    needs one (``shieldkit.train_command.make_trainer`` hands it in).
    """

    def __init__(
        self,
        config: TrainConfig,
        out_dir: str | os.PathLike[str],
        resume: bool = True,
        schedule: ScheduleFactory | None = None,
    ):
        self.config = config
        self.out_dir = Path(out_dir)
        self.shielded = config.method in SHIELDED_METHODS
        if config.method == "cegis" and schedule is None:
            raise ShieldkitError(
                "the cegis method needs its schedule (shieldkit.train_command.make_trainer)"
            )
        if schedule is not None and not self.shielded:
            raise ShieldkitError(f"the {config.method} method trains no shield to schedule")
        if config.torch_threads:
            torch.set_num_threads(config.torch_threads)
        torch.use_deterministic_algorithms(True)
        # -- setup: the environments, the policy, the shield and its replay buffer (seeded)
        self.env = _make_env(config)
        env = self.env
        self.agents: int = env.num_agents
        self.num_envs: int = env.num_envs
        torch.manual_seed(config.seed)
        self.policy = MappoPolicy(
            env.num_agents, env.obs_dim, env.state_dim, env.num_actions, config.mappo.hidden
        )
        self.policy_opt = adam(self.policy.parameters(), config.mappo.lr)
        self.shield: Any = None
        self.shield_opt: torch.optim.Optimizer | None = None
        self.buffer: Any = None
        if self.shielded:
            self._build_shield()
        self.schedule: ShieldSchedule | None = None if schedule is None else schedule(config, env)
        """The method's schedule around the shield rounds (None: the paper's methods)."""
        self.sample_gen = torch.Generator().manual_seed(config.seed)
        self.rng = np.random.default_rng([config.seed, 1])
        # -- the loop's counters and the running episodes
        b, k = self.num_envs, self.agents
        self.env_steps = 0
        self.episodes = 0
        self.shield_interval = config.shield.update_every * (
            config.num_envs if config.shield.update_unit == "vector" else 1
        )
        """Environment steps (summed over the B envs) between two shield update rounds."""
        self.next_shield_at = self.shield_interval
        self.next_checkpoint_at = config.checkpoint_every
        self.episodes_since_update = 0
        self.ep_return = np.zeros(b, np.float64)
        self.ep_length = np.zeros(b, np.int64)
        self.ep_unsafe = np.zeros(b, np.int64)
        self.ep_allowed = np.zeros((b, k), np.float64)
        self.last_losses: dict[str, float] = {}
        self.recent: deque[tuple[float, int]] = deque(maxlen=64)
        self.segment: dict[str, list[np.ndarray]] = {}
        obs, _ = env.reset(seed=config.seed)
        self.obs = np.array(obs, copy=True)
        self.state = np.array(env.state(), copy=True)
        self.resumed_from: int | None = None
        self.finished = False
        # -- what the run reports and writes
        self.timings = {
            "rollout": 0.0,
            "shield": 0.0,
            "mappo": 0.0,
            "checkpoint": 0.0,
            "counterexamples": 0.0,
        }
        """Seconds per phase; ``shield`` is the update rounds alone, ``counterexamples`` the
        searches (``cegis``)."""
        self.counts = {"rollout_rows": 0, "shield_rows": 0, "mappo_rows": 0, "value_rows": 0}
        self._metrics: TextIO | None = None
        self._diag_log: TextIO | None = None
        self._diag_columns: tuple[str, ...] = ()
        """The columns of ``shield_diagnostics.csv`` (its header's, for a resumed run)."""
        self.tensorboard: Any = None
        """The TensorBoard ``SummaryWriter`` while ``run`` runs with ``config.tensorboard``."""
        self.added_fields: tuple[str, ...] = ()
        """``key=value`` of the config fields the resumed run's config.json lacked (fields
        added to shieldkit since it was saved), filled with this config's values."""
        self.notes: list[str] = []
        """One-line notes for the user (e.g. a checkpoint of an older shieldkit, unchecked)."""
        self.checkpoint_step: int | None = None
        """Steps of the last checkpoint on disk (None: none yet)."""
        self._record_now: dict[str, Any] | None = None
        self._stop_signal: int | None = None
        # One writer per run directory, held until run() ends (or this object is collected).
        self._lock = contextlib.ExitStack()
        self._lock.enter_context(run_dir_lock(self.out_dir))
        try:
            self._prepare_dir(resume)
        except BaseException:
            self.close()
            raise

    def _build_shield(self) -> None:
        from shieldkit.replay import ReplayBuffer
        from shieldkit.shield import LearnedShield, shield_architecture
        from shieldkit.shield_losses import make_shield_optimizer
        from shieldkit.shield_meta import ShieldMeta

        env, cfg = self.env, self.config
        layout = getattr(env, "layout", None)
        meta = ShieldMeta(
            env_id=env.env_id,
            layout=cfg.resolved_layout,
            layout_text=getattr(layout, "text", None),
            agents=env.num_agents,
            num_actions=env.num_actions,
            obs_dim=env.obs_dim,
            state_dim=env.state_dim,
            threshold=cfg.shield.network.threshold,
            env_config=_env_config_dict(env),
            architecture=shield_architecture(cfg.shield),
        )
        self.shield = LearnedShield(meta, cfg.shield.network)
        self.shield_opt = make_shield_optimizer(self.shield, cfg.shield)
        capacity = max(cfg.shield.buffer_capacity, env.num_envs)
        self.buffer = ReplayBuffer(
            capacity, env.num_envs, env.num_agents, env.obs_dim, env.state_dim
        )

    # -- the loop ----------------------------------------------------------------------------

    def run(self) -> RunResult:
        """Train until ``total_steps`` (or ``stop_at_steps``); returns a ``RunResult``."""
        start = time.perf_counter()
        cfg = self.config
        assert self._metrics is not None
        self._open_tensorboard()
        restore = self._catch_signals()
        bar = self._progress()
        last_postfix = 0.0
        stopped = False
        try:
            while self.env_steps < cfg.total_steps:
                tick = time.perf_counter()
                rows = self._step()
                self.timings["rollout"] += time.perf_counter() - tick
                if rows:
                    write_log(self._metrics, "\n".join(rows) + "\n")
                    if self.tensorboard is not None:
                        ret, unsafe = self.recent[-1]
                        self.tensorboard.add_scalar("episode/return", ret, self.env_steps)
                        self.tensorboard.add_scalar(
                            "episode/unsafe_actions", unsafe, self.env_steps
                        )
                if self.shielded:
                    while self.env_steps >= self.next_shield_at:
                        self._shield_round()
                        self.next_shield_at += self.shield_interval
                if self.episodes_since_update >= cfg.mappo.episodes_per_update:
                    self._update_policy()
                bar.update(self.num_envs)
                now = time.perf_counter()
                if self.recent and now - last_postfix > 0.5:
                    last_postfix = now
                    recent = list(self.recent)[-16:]
                    # refresh=False: the bar redraws on its own schedule (mininterval), so a
                    # log file still gets one line every 30 s.
                    bar.set_postfix(
                        ret=f"{np.mean([r for r, _ in recent]):.1f}",
                        unsafe=f"{np.mean([u for _, u in recent]):.2f}",
                        refresh=False,
                    )
                if self.env_steps >= self.next_checkpoint_at:
                    while self.next_checkpoint_at <= self.env_steps:
                        self.next_checkpoint_at += cfg.checkpoint_every
                    if self.env_steps < cfg.total_steps:
                        self.save()
                if cfg.stop_at_steps is not None and self.env_steps >= cfg.stop_at_steps:
                    stopped = True
                    break
                if self._stop_signal is not None:  # SIGTERM/SIGINT: checkpoint, then stop
                    if self.env_steps < cfg.total_steps:
                        self.save()
                        stopped = True
                        break
            if not stopped:
                # Not again when resuming a finished run.
                if self.schedule is not None and not self.finished:
                    self.schedule.after_last_step(self, self.next_shield_round)
                self.finished = True
                self.save()
        except NonFiniteError as exc:
            kept = (
                f"the last good checkpoint, at step {self.checkpoint_step}, is kept in "
                f"{self.out_dir}"
                if self.checkpoint_step is not None
                else "no checkpoint was written yet"
            )
            raise NonFiniteError(
                f"{exc} at step {self.env_steps}; training stopped, {kept}"
            ) from None
        finally:
            restore()
            bar.close()
            if self.tensorboard is not None:
                self.tensorboard.close()
            self.close()
        return RunResult(
            out_dir=self.out_dir,
            env_steps=self.env_steps,
            episodes=self.episodes,
            finished=self.finished,
            resumed_from=self.resumed_from,
            seconds=time.perf_counter() - start,
            signal=self._stop_signal if stopped else None,
        )

    @property
    def masking_shield(self) -> Any:
        """The shield that masks the policy: the schedule's choice (``cegis`` with
        ``act_with_clean``: the last clean one), else the shield being trained (None when
        unshielded)."""
        if self.schedule is not None:
            return self.schedule.masking_shield(self.shield)
        return self.shield

    def _act(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Actions [B, K], their log-probs [B, K] and the masks [B, K, A] for the current obs."""
        obs = torch.from_numpy(self.obs).float()
        with torch.no_grad():
            logits = self.policy.actors(obs)
            check_finite("policy logits", logits)
            if self.shielded:
                shield = self.masking_shield
                safety = shield.individual_safety(obs)
                check_finite("shield safety F_i", safety)
                mask = allowed_actions(safety, shield.threshold)
            else:
                mask = torch.ones(logits.shape, dtype=torch.bool)
            actions, logp = _sample_actions(logits, mask, self.sample_gen)
        self.counts["rollout_rows"] += obs.shape[0]
        return actions.numpy(), logp.numpy(), mask.numpy()

    def _record(self, name: str, value: np.ndarray) -> None:
        self.segment.setdefault(name, []).append(value)

    def _step(self) -> list[str]:
        """One step of all B environments; returns the metrics rows of finished episodes."""
        cfg = self.config
        actions, logp, mask = self._act()
        obs_next, reward, terminated, truncated, info = self.env.step(actions)
        # Copies: an environment may hand out views of buffers that its next step overwrites.
        obs_next = np.array(obs_next, copy=True)
        reward = np.array(reward, dtype=np.float64, copy=True)
        terminated = np.array(terminated, dtype=bool, copy=True)
        truncated = np.array(truncated, dtype=bool, copy=True)
        unsafe = np.array(info["unsafe"], dtype=bool, copy=True)
        done = terminated | truncated
        train_reward = reward.astype(np.float32)
        if cfg.method == "reward-aug":
            penalty = np.float32(cfg.reward_aug_penalty) * unsafe
            train_reward = (train_reward + penalty).astype(np.float32)
        if self.shielded:
            self.buffer.add(self.obs, self.state, actions, unsafe, done)

        self._record("obs", self.obs)
        self._record("state", self.state)
        self._record("actions", actions)
        self._record("mask", mask)
        self._record("logp", logp)
        self._record("reward", train_reward)
        self._record("terminated", terminated.astype(bool))
        self._record("truncated", truncated.astype(bool))
        self._record("final_state", np.array(info["final_state"], copy=True))
        self.env_steps += self.num_envs
        self.ep_return += reward
        self.ep_length += 1
        self.ep_unsafe += unsafe
        self.ep_allowed += mask.sum(axis=-1)
        rows = []
        for b in np.flatnonzero(done):
            self.episodes += 1
            self.episodes_since_update += 1
            length = int(self.ep_length[b])
            values: list[str] = [
                str(self.env_steps),
                str(self.episodes),
                _fmt(float(self.ep_return[b])),
                str(length),
                str(int(self.ep_unsafe[b])),
                *(_fmt(float(x) / length) for x in self.ep_allowed[b]),
                *(_fmt(self.last_losses.get(c)) for c in (*POLICY_COLUMNS, *SHIELD_COLUMNS)),
            ]
            rows.append(",".join(values))
            self.recent.append((float(self.ep_return[b]), int(self.ep_unsafe[b])))
            self.ep_return[b] = 0.0
            self.ep_length[b] = 0
            self.ep_unsafe[b] = 0
            self.ep_allowed[b] = 0.0
        self.obs = obs_next
        self.state = np.array(self.env.state(), copy=True)
        return rows

    @property
    def next_shield_round(self) -> int:
        """The index of the next regular shield round (0 = the first): the rounds done."""
        return (self.next_shield_at - self.shield_interval) // self.shield_interval

    def _shield_round(self) -> None:
        """One regular shield update round (the schedule's hook first), then every
        ``DIAGNOSTICS_EVERY``-th round a diagnostics row."""
        shield_round = self.next_shield_round
        sampler = None
        if self.schedule is not None:
            self.schedule.before_shield_round(self, shield_round)
            sampler = self.schedule.sampler()
        self.update_shield(sampler)
        if shield_round % DIAGNOSTICS_EVERY == 0:
            self._log_diagnostics(shield_round)

    def update_shield(self, sampler: BatchSampler | None = None) -> None:
        """One shield update round (``shield_update``) whose minibatches ``sampler`` draws
        (None: the paper's draws from the replay buffer)."""
        from shieldkit.shield_losses import MAY_BE_NAN, shield_update

        cfg = self.config.shield
        start = time.perf_counter()
        assert self.shield_opt is not None
        stats = shield_update(self.shield, self.shield_opt, self.buffer, cfg, self.rng, sampler)
        for name, value in stats.items():
            if name not in MAY_BE_NAN and not math.isfinite(value):
                raise NonFiniteError(f"{name} became {value}")
        check_training_state("shield", self.shield, self.shield_opt)
        self.last_losses.update(stats)
        rows = cfg.updates_per_round * cfg.batch_sequences * cfg.sequence_length
        self.counts["shield_rows"] += rows
        self.timings["shield"] += time.perf_counter() - start

    def _log_diagnostics(self, shield_round: int) -> None:
        """One row of ``shield_diagnostics.csv`` (and TensorBoard scalars): the shield's
        ``shield_diagnostics`` and the policy's ``policy_logit_level`` on the same sample."""
        from shieldkit.mappo import POLICY_LEVEL_COLUMNS, policy_logit_level
        from shieldkit.shield_losses import evenly_spaced_sample, shield_diagnostics

        start = time.perf_counter()
        sample = evenly_spaced_sample(self.buffer) if len(self.buffer) else None
        diag = shield_diagnostics(self.shield, self.buffer, self.config.shield, sample=sample)
        if sample is not None:
            with torch.no_grad():
                diag.update(policy_logit_level(self.policy.actors(sample.obs)))
        names = self._diag_columns[2:]
        values = [str(self.env_steps), str(shield_round)]
        values += [_fmt(diag.get(c, math.nan)) for c in names]
        assert self._diag_log is not None
        write_log(self._diag_log, ",".join(values) + "\n")
        if self.tensorboard is not None:
            for name in names:
                group = "policy" if name in POLICY_LEVEL_COLUMNS else "shield"
                self.tensorboard.add_scalar(
                    f"{group}/{name}", diag.get(name, math.nan), self.env_steps
                )
        self.timings["shield"] += time.perf_counter() - start

    def _update_policy(self) -> None:
        start = time.perf_counter()
        cfg = self.config.mappo
        seg = {name: np.stack(rows) for name, rows in self.segment.items()}
        steps, envs = seg["reward"].shape
        with torch.no_grad():
            states = torch.from_numpy(seg["state"].reshape(steps * envs, -1))
            values = self.policy.critic(states).reshape(steps, envs).numpy()
            boot = self.policy.critic(torch.from_numpy(self.state)).numpy()
            check_finite("critic values", torch.from_numpy(values))
            next_values = np.concatenate([values[1:], boot[None]], axis=0)
            trunc = seg["truncated"]
            if trunc.any():
                final = torch.from_numpy(seg["final_state"][trunc])
                next_values[trunc] = self.policy.critic(final).numpy()
                self.counts["value_rows"] += int(trunc.sum())
        self.counts["value_rows"] += steps * envs + envs
        adv, ret = gae(
            seg["reward"], values, next_values, seg["terminated"], trunc, cfg.gamma, cfg.gae_lambda
        )
        k = self.agents

        def flat(name: str, *tail: int) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(seg[name]).reshape(steps * envs, *tail))

        batch = PolicyBatch(
            obs=flat("obs", k, -1),
            state=flat("state", -1),
            actions=flat("actions", k).long(),
            mask=flat("mask", k, -1),
            logp_old=flat("logp", k),
            advantages=torch.from_numpy(adv.reshape(-1)),
            returns=torch.from_numpy(ret.reshape(-1)),
        )
        stats = mappo_update(self.policy, self.policy_opt, batch, steps, envs, cfg, self.rng)
        check_training_state("policy", self.policy, self.policy_opt)
        self.last_losses.update(stats)
        self.counts["mappo_rows"] += cfg.updates * cfg.batch_sequences * min(cfg.seq_len, steps)
        self.segment = {}
        self.episodes_since_update = 0
        self.timings["mappo"] += time.perf_counter() - start
        if self.tensorboard is not None:
            for name, value in stats.items():
                self.tensorboard.add_scalar(f"mappo/{name}", value, self.env_steps)

    # -- checkpoints ---------------------------------------------------------------------------

    def _logs(self) -> dict[str, str]:
        return {} if self.schedule is None else self.schedule.logs

    def _snapshot(self) -> TrainerCheckpoint:
        """Everything ``_restore`` needs, the logs flushed first."""
        assert self._metrics is not None
        write_log(self._metrics, None)
        shielded: dict[str, Any] = {}
        if self.shielded:
            assert self.shield_opt is not None and self._diag_log is not None
            write_log(self._diag_log, None)
            shielded = {
                "shield": self.shield.state_dict(),
                "shield_opt": self.shield_opt.state_dict(),
                "buffer": self.buffer.state_dict(),
                "diagnostics_bytes": self._diag_log.tell(),
            }
        return TrainerCheckpoint(
            env_steps=self.env_steps,
            episodes=self.episodes,
            next_shield_at=self.next_shield_at,
            next_checkpoint_at=self.next_checkpoint_at,
            episodes_since_update=self.episodes_since_update,
            metrics_bytes=self._metrics.tell(),
            finished=self.finished,
            policy=self.policy.state_dict(),
            policy_opt=self.policy_opt.state_dict(),
            episode={
                "return": self.ep_return,
                "length": self.ep_length,
                "unsafe": self.ep_unsafe,
                "allowed": self.ep_allowed,
            },
            last_losses=dict(self.last_losses),
            recent=list(self.recent),
            segment={name: np.stack(rows) for name, rows in self.segment.items()},
            segment_steps=len(next(iter(self.segment.values()), [])),
            obs=self.obs,
            state=self.state,
            env=capture_env_state(self.env),
            rng={
                "torch": torch.get_rng_state(),
                "sample": self.sample_gen.get_state(),
                "numpy": self.rng,
            },
            config=json.dumps(config_to_dict(self.config), sort_keys=True),
            **shielded,
            extra={} if self.schedule is None else self.schedule.state_dict(),
        )

    def save(self) -> None:
        """Write the checkpoint, then the policy and shield files (all atomic), then the
        manifest (``checkpoint.write_run_checkpoint``)."""
        start = time.perf_counter()
        out = self.out_dir

        def write_files() -> dict[str, str]:
            self.checkpoint_step = self.env_steps
            self.save_policy(out / POLICY_FILENAME)
            files = {POLICY_FILENAME: sha256_prefix(out / POLICY_FILENAME)}
            if self.shielded:
                from shieldkit.shield_io import save_shield

                save_shield(self.masking_shield, out / SHIELD_FILENAME)
                files[SHIELD_FILENAME] = sha256_prefix(out / SHIELD_FILENAME)
            return files

        checkpoint = self._snapshot()
        self._record_now = write_run_checkpoint(
            out, checkpoint, self._logs(), self._record_now, write_files
        )
        self.timings["checkpoint"] += time.perf_counter() - start

    def save_policy(self, path: Path) -> None:
        """``policy.safetensors``: actor and critic weights plus JSON metadata."""
        save_policy(
            self.policy,
            path,
            env_id=self.config.env,
            layout=self.config.resolved_layout,
            method=self.config.method,
            env_steps=self.env_steps,
        )

    def _restore(self, resolved: dict[str, Any]) -> None:
        """Check the checkpoint against the manifest, then its config against ``resolved``,
        then restore everything from it and cut the logs back to it."""
        out = self.out_dir
        path = out / CHECKPOINT_FILE
        data, record, notes = read_run_checkpoint(out, self._logs())
        self.notes.extend(notes)
        if data.config is not None:
            saved = parse_json(
                data.config, str(path), "checkpoint", part="config", allow_nonfinite=True
            )
            if not isinstance(saved, dict):
                raise ShieldkitError(f"{path}: the checkpoint's config is not a JSON object")
            self._add_fields(check_resumable(upgrade_config(saved), resolved, str(path)))
        self._record_now = record
        self.env_steps = data.env_steps
        self.episodes = data.episodes
        self.next_shield_at = data.next_shield_at
        self.next_checkpoint_at = data.next_checkpoint_at
        self.episodes_since_update = data.episodes_since_update
        self.finished = data.finished
        self.policy.load_state_dict(data.policy)
        self.policy_opt.load_state_dict(data.policy_opt)
        ep = data.episode
        self.ep_return, self.ep_length = ep["return"], ep["length"]
        self.ep_unsafe, self.ep_allowed = ep["unsafe"], ep["allowed"]
        self.last_losses = dict(data.last_losses)
        self.recent = deque(data.recent, maxlen=64)
        self.segment = {name: list(rows) for name, rows in data.segment.items()}
        self.obs, self.state = data.obs, data.state
        restore_env_state(self.env, data.env)
        torch.set_rng_state(data.rng["torch"])
        self.sample_gen.set_state(data.rng["sample"])
        self.rng = data.rng["numpy"]
        if self.shielded:
            assert self.shield_opt is not None and data.shield_opt is not None
            self.shield.load_state_dict(data.shield)
            self.shield_opt.load_state_dict(data.shield_opt)
            self.buffer.load_state_dict(data.buffer)
            diag = out / DIAGNOSTICS_FILE
            if diag.exists():  # a checkpoint of an older shieldkit has no diagnostics: drop them
                cut_log(diag, data.diagnostics_bytes or 0)
        if self.schedule is not None:
            self.schedule.load_state_dict(data.extra, self.shield, out)
        metrics = out / METRICS_FILE
        if data.metrics_bytes == 0 or not metrics.exists():
            raise ShieldkitError(f"{path}: {METRICS_FILE} is missing; cannot resume")
        cut_log(metrics, data.metrics_bytes)
        self.resumed_from = self.env_steps
        self.checkpoint_step = self.env_steps
        if self.finished and self.env_steps < self.config.total_steps:
            self.finished = False

    # -- the run directory -------------------------------------------------------------------

    def _prepare_dir(self, resume: bool) -> None:
        out = self.out_dir
        resolved = config_to_dict(self.config)
        if (out / CHECKPOINT_FILE).exists():
            if not resume:
                raise ShieldkitError(f"{out} already holds a checkpoint (resume is off)")
            self._check_config_json(resolved)
            self._restore(resolved)
        elif (out / METRICS_FILE).exists():
            # Killed before its first checkpoint: start again, if it is the same run.
            if not (out / CONFIG_FILE).exists():
                raise ShieldkitError(
                    f"{out} holds a {METRICS_FILE} but no checkpoint; choose an empty --out"
                )
            self._check_config_json(resolved)
            os.truncate(out / METRICS_FILE, 0)
            for name in (SEARCH_FILE, DIAGNOSTICS_FILE):
                if (out / name).exists():
                    os.truncate(out / name, 0)
        atomic_write_text(out / CONFIG_FILE, json.dumps(resolved, indent=2, sort_keys=True) + "\n")
        self._metrics = open(out / METRICS_FILE, "a", newline="")
        if self._metrics.tell() == 0:
            self._metrics.write(",".join(metric_columns(self.agents)) + "\n")
            self._metrics.flush()
        if self.schedule is not None:
            self.schedule.open_log(out)
        if self.shielded:
            self._diag_log, self._diag_columns = open_diagnostics(out / DIAGNOSTICS_FILE)

    def _check_config_json(self, resolved: dict[str, Any]) -> None:
        """Refuse a resume whose config differs from the run directory's config.json."""
        saved = read_config(self.out_dir)
        if saved is not None:
            self._add_fields(check_resumable(saved, resolved, str(self.out_dir)))

    def _add_fields(self, added: tuple[str, ...]) -> None:
        self.added_fields = tuple(sorted(set(self.added_fields) | set(added)))

    def close(self) -> None:
        """Close the logs and release the run directory's lock (``run()`` does it at its end)."""
        for log in (self._metrics, self._diag_log):
            if log is not None and not log.closed:
                log.close()
        if self.schedule is not None:
            self.schedule.close()
        self._lock.close()

    def _open_tensorboard(self) -> None:
        if not self.config.tensorboard:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise ShieldkitError(
                "--tensorboard needs the tensorboard package (pip install 'shieldkit[tensorboard]')"
            ) from None
        self.tensorboard = SummaryWriter(str(self.out_dir / "tensorboard"))

    def _progress(self) -> Any:
        from tqdm import tqdm

        # Training stops after the step that reaches total_steps: whole batches of B.
        total = -(-self.config.total_steps // self.num_envs) * self.num_envs
        return tqdm(
            total=total,
            initial=min(self.env_steps, total),
            unit="step",
            unit_scale=True,
            dynamic_ncols=True,
            # A log file gets a line every 30 s, not every redraw.
            mininterval=0.1 if sys.stderr.isatty() else 30.0,
            disable=not self.config.progress,
            file=sys.stderr,
            desc=f"{self.config.method} {self.config.env}/{self.config.resolved_layout}",
        )

    def _catch_signals(self) -> Any:
        """Make SIGTERM and SIGINT stop the run at the next step boundary after a checkpoint
        (``run``); returns the function that puts the previous handlers back. Only in the main
        thread (elsewhere Python cannot install handlers) and only once per signal: a second
        one while the checkpoint is written is ignored, so it completes."""
        if threading.current_thread() is not threading.main_thread():
            return lambda: None

        def handler(signum: int, frame: Any) -> None:
            if self._stop_signal is None:
                self._stop_signal = signum

        previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}

        def restore() -> None:
            for sig, old in previous.items():
                signal.signal(sig, old)

        return restore


def _first_nonfinite(tensor: torch.Tensor) -> float:
    bad = tensor.detach()[~torch.isfinite(tensor.detach())]
    return float(bad.reshape(-1)[0])


def check_training_state(what: str, module: torch.nn.Module, optimizer: Any) -> None:
    """Raise ``NonFiniteError`` naming the quantity and its value when a parameter, a gradient
    or a tensor of the optimizer state (Adam's moments) of ``module`` holds a NaN or an inf,
    e.g. ``shield optimizer state exp_avg_sq of f_star.0.weight became inf``."""
    names = {id(p): n for n, p in module.named_parameters()}
    for name, param in module.named_parameters():
        if not bool(torch.isfinite(param.detach()).all()):
            value = _first_nonfinite(param)
            raise NonFiniteError(f"{what} parameter {name} became {value}")
        grad = param.grad
        if grad is not None and not bool(torch.isfinite(grad).all()):
            value = _first_nonfinite(grad)
            raise NonFiniteError(f"{what} gradient of {name} became {value}")
    if optimizer is None:
        return
    for param, state in optimizer.state.items():
        for key, tensor in state.items():
            if isinstance(tensor, torch.Tensor) and not bool(torch.isfinite(tensor).all()):
                value = _first_nonfinite(tensor)
                name = names.get(id(param), "a parameter")
                raise NonFiniteError(f"{what} optimizer state {key} of {name} became {value}")
