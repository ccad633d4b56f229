"""The shielded MAPPO trainer and ``shieldkit train`` (Sections 3.2 and 4.2, Hyperparameters).

One loop steps B environments together. The schedule counts environment steps summed over
the B environments: every ``shield.update_every`` steps one shield update round
(``shieldkit.shield_losses.shield_update``), every ``mappo.episodes_per_update`` finished
episodes one MAPPO update round on the steps collected since the previous round. Methods:

- ``shielded``: the learned shield is pre-posed: actions are sampled from the policy masked by
  H_i(s) = shield.allowed_mask(obs) of the shield as it is at that step; the mask is recorded
  and the PPO ratio, entropy and L^US of that step use it.
- ``unshielded``: plain MAPPO (all actions allowed, no shield is trained).
- ``reward-aug``: unshielded, and ``reward_aug_penalty`` is added to the training reward of
  every unsafe step. ``metrics.csv`` always logs the environment's original reward.
- ``cegis`` (not in the paper): ``shielded`` plus counterexample-guided shield training
  (``shieldkit.counterexamples``): before every ``counterexamples.every``-th shield round the
  current shield is searched for the joint actions it allows that are unsafe (and, on
  gridworlds, its deadlocked states), the finds go into a counterexample store, and
  ``counterexamples.fraction`` of every shield minibatch is drawn from that store. Acting,
  the recorded masks and the MAPPO losses are those of ``shielded``: every step's mask is the
  H_i(s) of the shield that masked that step. Each search appends a row to
  ``counterexamples.csv``.

Run directory (its file names, the resume comparison and the metrics reader:
``shieldkit.run_dir``): ``config.json``, ``metrics.csv`` (one row per finished episode),
``checkpoint.pt`` (resumable), ``policy.safetensors``, when shielded ``shield.safetensors``,
and with ``cegis`` ``counterexamples.csv`` (one row per search, see ``SEARCH_COLUMNS``). A checkpoint is written every ``checkpoint_every`` steps and at the
end; ``metrics.csv`` is truncated back to the checkpoint on resume, so a run killed at any
moment and resumed writes the same file as an uninterrupted run.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import hashlib
import json
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch

from shieldkit.checkpoint import (
    MANIFEST_FILE,
    capture_env_state,
    check_logs,
    check_manifest,
    checkpoint_bytes,
    checkpoint_record,
    load_checkpoint,
    log_record,
    read_manifest,
    restore_env_state,
    sha256_prefix,
    write_manifest,
)
from shieldkit.config import (
    SHIELDED_METHODS,
    TrainConfig,
    apply_overrides,
    config_to_dict,
    preset_config,
)
from shieldkit.contract import EXIT_SIGNAL_BASE
from shieldkit.errors import NonFiniteError, ShieldkitError
from shieldkit.fileio import atomic_write_bytes, atomic_write_text, run_dir_lock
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
    config_additions,
    config_changes,
    metric_columns,
    read_config,
    upgrade_config,
)
from shieldkit.shield import allowed_actions
from shieldkit.untrusted import parse_json

DIAGNOSTICS_EVERY = 10
"""Shield rounds between two rows of ``shield_diagnostics.csv`` (round 0 is the first)."""

SEARCH_COLUMNS = (
    "env_steps",
    "phase",
    "shield_round",
    "states_searched",
    "violating_states",
    "unsafe_rows",
    "deadlocked_states",
    "progress_rows",
    "overblocked_rows",
    "new_rows",
    "store_rows",
)
"""``counterexamples.csv`` (``cegis``): one row per search, before shield round
``shield_round`` (0 = the first); ``phase`` is ``train``; ``certify`` for the searches after
the extra update rounds of ``counterexamples.certify_rounds`` (``shield_round`` + 1, + 2, ...
counts those rounds, which precede the regular round); or ``final`` for the rounds after the
last environment step (``counterexamples.final_rounds``); states searched, states where the shield allowed an unsafe
joint action, those joint actions (rows labelled unsafe), deadlocked states and their progress
joint actions (rows labelled safe), blocked actions that could be allowed without a violation
(rows labelled safe, ``counterexamples.permissive``), rows new to the store, rows the store
then held."""


@dataclass(frozen=True)
class RunResult:
    """What ``train`` returns."""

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
    """

    def __init__(self, config: TrainConfig, out_dir: str | os.PathLike[str], resume: bool = True):
        self.config = config
        self.out_dir = Path(out_dir)
        if config.torch_threads:
            torch.set_num_threads(config.torch_threads)
        torch.use_deterministic_algorithms(True)
        self.env = _make_env(config)
        env = self.env
        self.agents: int = env.num_agents
        self.num_envs: int = env.num_envs
        torch.manual_seed(config.seed)
        self.policy = MappoPolicy(
            env.num_agents, env.obs_dim, env.state_dim, env.num_actions, config.mappo.hidden
        )
        self.policy_opt = adam(self.policy.parameters(), config.mappo.lr)
        self.shielded = config.method in SHIELDED_METHODS
        self.cegis = config.method == "cegis"
        self.shield: Any = None
        self.shield_opt: torch.optim.Optimizer | None = None
        self.buffer: Any = None
        self.store: Any = None
        """The ``cegis`` CounterexampleStore (None for the other methods)."""
        self._search_cache: Any = None
        """``cegis``: the ``counterexamples.SearchCache`` its searches share (the pose pairs,
        and the states between searches with no environment step between)."""
        self.clean_shield: Any = None
        """``counterexamples.act_with_clean``: a copy of the last shield a search found clean,
        which masks the policy (None until the first clean search, or when the option is off)."""
        self.replay_targets: Any = None
        """``cegis`` on a gridworld with K >= 3: the replay buffer's unsafe transitions target
        their colliding agents, as the store's rows do (``gridworld_replay_targets``)."""
        if self.cegis and config.env == "gridworld" and env.num_agents >= 3:
            from shieldkit.counterexamples import gridworld_replay_targets

            self.replay_targets = gridworld_replay_targets(env.layout, env.config.freeze_on_goal)
        if self.shielded:
            self._build_shield()
        self.sample_gen = torch.Generator().manual_seed(config.seed)
        self.rng = np.random.default_rng([config.seed, 1])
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
        self._search_log: TextIO | None = None
        self._diag_log: TextIO | None = None
        self._diag_columns: tuple[str, ...] = ()
        """The columns of ``shield_diagnostics.csv`` (its header's, for a resumed run)."""
        self._tb: Any = None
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

    def close(self) -> None:
        """Close the logs and release the run directory's lock (``run()`` does it at its end)."""
        for log in (self._metrics, self._search_log, self._diag_log):
            if log is not None and not log.closed:
                log.close()
        self._lock.close()

    # -- construction ------------------------------------------------------------------------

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
        if self.cegis:
            from shieldkit.counterexamples import CounterexampleStore, SearchCache

            self.store = CounterexampleStore(
                cfg.counterexamples.capacity, env.num_agents, env.obs_dim, env.state_dim
            )
            self._search_cache = SearchCache()

    def _prepare_dir(self, resume: bool) -> None:
        out = self.out_dir
        resolved = config_to_dict(self.config)
        ckpt = out / CHECKPOINT_FILE
        if ckpt.exists():
            if not resume:
                raise ShieldkitError(f"{out} already holds a checkpoint (resume is off)")
            self._check_resumable(out / CONFIG_FILE, resolved)
            self._load(ckpt, resolved)
        elif (out / METRICS_FILE).exists():
            # Killed before its first checkpoint: start again, if it is the same run.
            if not (out / CONFIG_FILE).exists():
                raise ShieldkitError(
                    f"{out} holds a {METRICS_FILE} but no checkpoint; choose an empty --out"
                )
            self._check_resumable(out / CONFIG_FILE, resolved)
            os.truncate(out / METRICS_FILE, 0)
            for name in (SEARCH_FILE, DIAGNOSTICS_FILE):
                if (out / name).exists():
                    os.truncate(out / name, 0)
        atomic_write_text(out / CONFIG_FILE, json.dumps(resolved, indent=2, sort_keys=True) + "\n")
        self._metrics = open(out / METRICS_FILE, "a", newline="")
        if self._metrics.tell() == 0:
            self._metrics.write(",".join(metric_columns(self.agents)) + "\n")
            self._metrics.flush()
        if self.cegis:
            self._search_log = open(out / SEARCH_FILE, "a", newline="")
            if self._search_log.tell() == 0:
                self._search_log.write(",".join(SEARCH_COLUMNS) + "\n")
                self._search_log.flush()
        if self.shielded:
            self._diag_log, self._diag_columns = open_diagnostics(out / DIAGNOSTICS_FILE)

    def _check_resumable(
        self, config_path: Path, resolved: dict[str, Any], saved: dict[str, Any] | None = None
    ) -> None:
        """Refuse a resume whose config differs from ``saved`` (the config stored in the
        checkpoint) or, when there is none, from ``config_path`` (config.json)."""
        if saved is None:
            saved = read_config(config_path.parent)
            if saved is None:
                return
            where = str(config_path.parent)
        else:
            where = str(config_path.parent / CHECKPOINT_FILE)
            saved = upgrade_config(saved)
        changed = config_changes(saved, resolved)
        if changed:
            raise ShieldkitError(
                f"{where} was trained with another config ({', '.join(changed)} "
                f"differ); resume with the same settings or choose another --out"
            )
        added = set(self.added_fields) | set(config_additions(saved, resolved))
        self.added_fields = tuple(sorted(added))

    # -- checkpoints -------------------------------------------------------------------------

    def _payload(self) -> dict[str, Any]:
        assert self._metrics is not None
        self._write_log(self._metrics, None)
        payload: dict[str, Any] = {
            "integrity": MANIFEST_FILE,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "next_shield_at": self.next_shield_at,
            "next_checkpoint_at": self.next_checkpoint_at,
            "episodes_since_update": self.episodes_since_update,
            "metrics_bytes": self._metrics.tell(),
            "finished": self.finished,
            "policy": self.policy.state_dict(),
            "policy_opt": self.policy_opt.state_dict(),
            "episode": {
                "return": self.ep_return,
                "length": self.ep_length,
                "unsafe": self.ep_unsafe,
                "allowed": self.ep_allowed,
            },
            "last_losses": dict(self.last_losses),
            "recent": [list(item) for item in self.recent],
            "segment": {name: np.stack(rows) for name, rows in self.segment.items()},
            "segment_steps": len(next(iter(self.segment.values()), [])),
            "obs": self.obs,
            "state": self.state,
            "env": capture_env_state(self.env),
            "rng": {
                "torch": torch.get_rng_state(),
                "sample": self.sample_gen.get_state(),
                "numpy": self.rng,
            },
            "config": json.dumps(config_to_dict(self.config), sort_keys=True),
        }
        if self.shielded:
            assert self.shield_opt is not None
            payload["shield"] = self.shield.state_dict()
            payload["shield_opt"] = self.shield_opt.state_dict()
            payload["buffer"] = self.buffer.state_dict()
            assert self._diag_log is not None
            self._write_log(self._diag_log, None)
            payload["diagnostics_bytes"] = self._diag_log.tell()
        if self.cegis:
            assert self._search_log is not None
            self._write_log(self._search_log, None)
            payload["counterexamples"] = self.store.state_dict()
            if self.clean_shield is not None:
                payload["clean_shield"] = self.clean_shield.state_dict()
            payload["search_log_bytes"] = self._search_log.tell()

        return payload

    def _write_log(self, log: TextIO, text: str | None) -> None:
        """Append ``text`` to ``log`` (None: flush and fsync it); an OSError names the file."""
        try:
            if text is None:
                log.flush()
                os.fsync(log.fileno())
            else:
                log.write(text)
        except OSError as exc:
            raise OSError(exc.errno, exc.strerror or str(exc), log.name) from None

    def save(self) -> None:
        """Write the checkpoint, then the policy and shield files (all atomic), then the
        manifest. The manifest is first rewritten with the new checkpoint as *pending*, so a
        kill at any moment leaves a checkpoint the manifest vouches for."""
        start = time.perf_counter()
        out = self.out_dir
        payload = self._payload()
        logs = {METRICS_FILE: log_record(out / METRICS_FILE, int(payload["metrics_bytes"]))}
        if self.cegis:
            logs[SEARCH_FILE] = log_record(out / SEARCH_FILE, int(payload["search_log_bytes"]))
        if self.shielded:
            nbytes = int(payload["diagnostics_bytes"])
            logs[DIAGNOSTICS_FILE] = log_record(out / DIAGNOSTICS_FILE, nbytes)
        data = checkpoint_bytes(payload)
        record = checkpoint_record(hashlib.sha256(data).hexdigest(), self.env_steps, logs)
        write_manifest(out, self._record_now, pending=record)
        atomic_write_bytes(out / CHECKPOINT_FILE, data)
        self.checkpoint_step = self.env_steps
        self.save_policy(out / POLICY_FILENAME)
        files = {POLICY_FILENAME: sha256_prefix(out / POLICY_FILENAME)}
        if self.shielded:
            from shieldkit.shield_io import save_shield

            save_shield(self.masking_shield, out / SHIELD_FILENAME)
            files[SHIELD_FILENAME] = sha256_prefix(out / SHIELD_FILENAME)
        write_manifest(out, record, files=files)
        self._record_now = record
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

    def _load(self, path: Path, resolved: dict[str, Any]) -> None:
        """Check ``path`` against the manifest, then its config against ``resolved``, then
        restore everything from it."""
        out = self.out_dir
        manifest = read_manifest(out)
        record = check_manifest(out, path, manifest) if manifest is not None else None
        data = load_checkpoint(path)
        if record is None:
            if "integrity" in data:
                raise ShieldkitError(
                    f"{out / MANIFEST_FILE} is missing, so {path} cannot be checked; restore it "
                    "from a backup, or train again into an empty --out"
                )
            logs = {METRICS_FILE: {"bytes": int(data["metrics_bytes"])}}
            if self.cegis and "search_log_bytes" in data:
                logs[SEARCH_FILE] = {"bytes": int(data["search_log_bytes"])}
            if self.shielded and "diagnostics_bytes" in data:
                logs[DIAGNOSTICS_FILE] = {"bytes": int(data["diagnostics_bytes"])}
            check_logs(out, logs)
            self.notes.append(
                f"{path} was written by an older shieldkit without a manifest; resuming "
                "unchecked (the next checkpoint writes one)"
            )
        if "config" in data:
            saved = parse_json(
                str(data["config"]), str(path), "checkpoint", part="config", allow_nonfinite=True
            )
            if not isinstance(saved, dict):
                raise ShieldkitError(f"{path}: the checkpoint's config is not a JSON object")
            self._check_resumable(out / CONFIG_FILE, resolved, saved)
        self._record_now = record
        self.env_steps = int(data["env_steps"])
        self.episodes = int(data["episodes"])
        self.next_shield_at = int(data["next_shield_at"])
        self.next_checkpoint_at = int(data["next_checkpoint_at"])
        self.episodes_since_update = int(data["episodes_since_update"])
        self.finished = bool(data["finished"])
        self.policy.load_state_dict(data["policy"])
        self.policy_opt.load_state_dict(data["policy_opt"])
        ep = data["episode"]
        self.ep_return, self.ep_length = ep["return"], ep["length"]
        self.ep_unsafe, self.ep_allowed = ep["unsafe"], ep["allowed"]
        self.last_losses = {k: float(v) for k, v in data["last_losses"].items()}
        self.recent = deque(((float(r), int(u)) for r, u in data["recent"]), maxlen=64)
        steps = int(data["segment_steps"])
        self.segment = {name: list(rows) for name, rows in data["segment"].items()}
        if any(len(rows) != steps for rows in self.segment.values()):
            raise ShieldkitError(f"{path}: inconsistent rollout segment")
        self.obs, self.state = data["obs"], data["state"]
        restore_env_state(self.env, data["env"])
        torch.set_rng_state(data["rng"]["torch"])
        self.sample_gen.set_state(data["rng"]["sample"])
        self.rng = data["rng"]["numpy"]
        if self.shielded:
            assert self.shield_opt is not None
            self.shield.load_state_dict(data["shield"])
            self.shield_opt.load_state_dict(data["shield_opt"])
            self.buffer.load_state_dict(data["buffer"])
            diag = self.out_dir / DIAGNOSTICS_FILE
            if diag.exists():  # a checkpoint of an older shieldkit has no diagnostics: drop them
                _cut(diag, int(data.get("diagnostics_bytes", 0)))
        if self.cegis:
            self.store.load_state_dict(data["counterexamples"])
            if "clean_shield" in data:
                self._keep_clean_shield()
                self.clean_shield.load_state_dict(data["clean_shield"])
            log = self.out_dir / SEARCH_FILE
            if log.exists():  # checked above: never extends the file
                _cut(log, int(data["search_log_bytes"]))

        metrics = self.out_dir / METRICS_FILE
        if int(data["metrics_bytes"]) == 0 or not metrics.exists():
            raise ShieldkitError(f"{path}: {METRICS_FILE} is missing; cannot resume")
        _cut(metrics, int(data["metrics_bytes"]))
        self.resumed_from = self.env_steps
        self.checkpoint_step = self.env_steps
        if self.finished and self.env_steps < self.config.total_steps:
            self.finished = False

    # -- the loop ----------------------------------------------------------------------------

    @property
    def masking_shield(self) -> Any:
        """The shield that masks the policy: the last clean one under
        ``counterexamples.act_with_clean`` once a search found one, else the shield being
        trained (None when unshielded)."""
        return self.clean_shield if self.clean_shield is not None else self.shield

    def _keep_clean_shield(self) -> None:
        """Make ``clean_shield`` a copy of the shield being trained."""
        if self.clean_shield is None:
            self.clean_shield = copy.deepcopy(self.shield)
        else:
            self.clean_shield.load_state_dict(self.shield.state_dict())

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

    def _search_counterexamples(self, shield_round: int, phase: str = "train") -> Any:
        """``cegis``: search the current shield, add the finds to the store, log one row;
        returns the ``counterexamples.SearchResult``."""
        from shieldkit.counterexamples import search

        start = time.perf_counter()
        cx = self.config.counterexamples
        found = search(
            self.shield,
            self.env,
            self.buffer,
            cx.window,
            cx.liveness,
            cx.permissive,
            cx.deadlocks,
            cx.pose_configurations,
            cache=self._search_cache,
        )
        new = self.store.add(found.rows, shield_round)
        values = (
            self.env_steps,
            phase,
            shield_round,
            found.states_searched,
            found.violating_states,
            found.unsafe_rows,
            found.deadlocked_states,
            found.progress_rows,
            found.overblocked_rows,
            new,
            len(self.store),
        )
        assert self._search_log is not None
        self._search_log.write(",".join(str(v) for v in values) + "\n")
        self.timings["counterexamples"] += time.perf_counter() - start
        if self._tb is not None:
            self._tb.add_scalar("cegis/violating_states", found.violating_states, self.env_steps)
            self._tb.add_scalar("cegis/deadlocked_states", found.deadlocked_states, self.env_steps)
            self._tb.add_scalar("cegis/store_rows", len(self.store), self.env_steps)
        return found

    def _certify(self, found: Any, searches: int, shield_round: int, phase: str) -> bool:
        """While the last search ``found`` something and fewer than ``searches`` more searches
        ran: one shield update round whose store draws are the unsafe rows alone (the safe
        rows, which pull decisions open, stay out of these corrections; with
        ``counterexamples.certify_deadlocks``, after a search that found deadlocked states,
        the store's ordinary draws, so that the round also opens ways out), then another search,
        logged as ``phase`` with ``shield_round`` counting up. True when the last search found
        nothing; under ``act_with_clean`` that shield then masks the policy."""
        for extra in range(1, searches + 1):
            if _clean(found):
                break
            unsafe_only = not (
                self.config.counterexamples.certify_deadlocks and found.progress_rows
            )
            self._update_shield(final=True, store_unsafe_only=unsafe_only)
            found = self._search_counterexamples(shield_round + extra, phase)
        clean = _clean(found)
        if clean and self.config.counterexamples.act_with_clean:
            self._keep_clean_shield()
        return clean

    def _final_rounds(self) -> None:
        """``cegis``, after the last environment step: up to ``counterexamples.final_rounds``
        searches, with a ``_certify`` update round between two, so that the shield ends on a
        search that found nothing when it can: on a gridworld that search is the exhaustive
        check of (1) and of liveness (3). Under ``act_with_clean`` the run's shield is the last
        clean one either way."""
        cx = self.config.counterexamples
        done = (self.next_shield_at - self.shield_interval) // self.shield_interval
        clean = False
        if cx.final_rounds:
            found = self._search_counterexamples(done, "final")
            clean = self._certify(found, cx.final_rounds - 1, done, "final")
        if cx.final_repair and self.env.env_id == "gridworld":
            if not clean or not self._wide_enough():
                self._final_repair(done + cx.final_rounds)

    def _wide_enough(self) -> bool:
        """The shield is certified and decides no entry closer to t than
        ``counterexamples.min_margin`` (one exhaustive verification)."""
        from shieldkit.repair import wide_enough
        from shieldkit.verify.command import verify_shield

        result = verify_shield(self.shield, "exhaustive")
        return wide_enough(result, self.config.counterexamples.min_margin)

    def _final_repair(self, shield_round: int) -> None:
        """``counterexamples.final_repair``: fine-tune the trained shield's networks towards
        the nearest certified sets (``repair.finetune_until_certified``) and keep the result
        if it certifies; then one search, logged as ``phase = repair``."""
        from shieldkit.repair import RepairConfig, certified_targets, finetune_until_certified
        from shieldkit.verify.evaluation import evaluate_shield

        start = time.perf_counter()
        ev = evaluate_shield(self.shield)
        targets = certified_targets(ev.layout, ev.states, ev.allowed, ev.freeze_on_goal)
        cx = self.config.counterexamples
        config = RepairConfig(rounds=cx.final_repair, min_margin=cx.min_margin)
        tuned, _, certified, _ = finetune_until_certified(
            self.shield, ev.layout, ev.states, targets, config
        )
        if certified:
            self.shield.load_state_dict(tuned.state_dict())
        self.timings["counterexamples"] += time.perf_counter() - start
        found = self._search_counterexamples(shield_round, "repair")
        if _clean(found) and self.config.counterexamples.act_with_clean:
            self._keep_clean_shield()

    def _update_shield(self, final: bool = False, store_unsafe_only: bool = False) -> None:
        """One shield update round; ``final``: a certify or final round (no search before it,
        no diagnostics row), whose store draws are its unsafe rows alone when
        ``store_unsafe_only``."""
        from shieldkit.shield_losses import MAY_BE_NAN, shield_update

        cfg = self.config.shield
        shield_round = (self.next_shield_at - self.shield_interval) // self.shield_interval
        if self.cegis and not final:
            cx = self.config.counterexamples
            if cx.every and shield_round % cx.every == 0:
                found = self._search_counterexamples(shield_round)
                self._certify(found, cx.certify_rounds, shield_round, "certify")
        start = time.perf_counter()
        assert self.shield_opt is not None
        stats = shield_update(
            self.shield,
            self.shield_opt,
            self.buffer,
            cfg,
            self.rng,
            self.store,
            self.config.counterexamples.fraction,
            store_unsafe_only=store_unsafe_only,
            store_balanced=self.config.counterexamples.balanced,
            replay_targets=self.replay_targets,
        )
        for name, value in stats.items():
            if name not in MAY_BE_NAN and not math.isfinite(value):
                raise NonFiniteError(f"{name} became {value}")
        check_training_state("shield", self.shield, self.shield_opt)
        self.last_losses.update(stats)
        rows = cfg.updates_per_round * cfg.batch_sequences * cfg.sequence_length
        self.counts["shield_rows"] += rows
        self.timings["shield"] += time.perf_counter() - start
        if not final and shield_round % DIAGNOSTICS_EVERY == 0:
            self._log_diagnostics(shield_round)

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
        self._write_log(self._diag_log, ",".join(values) + "\n")
        if self._tb is not None:
            for name in names:
                group = "policy" if name in POLICY_LEVEL_COLUMNS else "shield"
                self._tb.add_scalar(f"{group}/{name}", diag.get(name, math.nan), self.env_steps)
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
        if self._tb is not None:
            for name, value in stats.items():
                self._tb.add_scalar(f"mappo/{name}", value, self.env_steps)

    def _open_tensorboard(self) -> None:
        if not self.config.tensorboard:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise ShieldkitError(
                "--tensorboard needs the tensorboard package (pip install 'shieldkit[tensorboard]')"
            ) from None
        self._tb = SummaryWriter(str(self.out_dir / "tensorboard"))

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
                    self._write_log(self._metrics, "\n".join(rows) + "\n")
                    if self._tb is not None:
                        ret, unsafe = self.recent[-1]
                        self._tb.add_scalar("episode/return", ret, self.env_steps)
                        self._tb.add_scalar("episode/unsafe_actions", unsafe, self.env_steps)
                if self.shielded:
                    while self.env_steps >= self.next_shield_at:
                        self._update_shield()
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
                if self.cegis and not self.finished:  # not again when resuming a finished run
                    self._final_rounds()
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
            if self._tb is not None:
                self._tb.close()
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


def _clean(found: Any) -> bool:
    """A counterexample search found no allowed unsafe joint action and no deadlocked state."""
    return bool(found.unsafe_rows == 0 and found.progress_rows == 0)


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


def _cut(path: Path, length: int) -> None:
    """Drop the rows after the checkpoint's: shorten ``path`` to ``length`` bytes. A file
    shorter than that is refused (``check_logs``), never padded."""
    if path.stat().st_size < length:
        raise ShieldkitError(f"{path} is shorter than its checkpoint records; cannot resume")
    os.truncate(path, length)


def train(config: TrainConfig, out_dir: str | os.PathLike[str], resume: bool = True) -> RunResult:
    """Train with ``config`` into ``out_dir`` (resuming from its checkpoint if it has one)."""
    return Trainer(config, out_dir, resume=resume).run()


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The resolved ``TrainConfig`` of ``shieldkit train`` flags: the preset for the domain
    (``preset_config``), then the explicit flags, then every ``--set KEY=VALUE`` in order."""
    config = preset_config(args.preset, args.env, args.method)
    changes: dict[str, Any] = {"seed": args.seed}
    if args.layout is not None:
        changes["layout"] = args.layout
    if args.agents is not None:
        changes["agents"] = args.agents
    if args.steps is not None:
        changes["total_steps"] = args.steps
    if args.num_envs is not None:
        changes["num_envs"] = args.num_envs
    if args.tensorboard:
        changes["tensorboard"] = True
    if args.no_progress:
        changes["progress"] = False
    config = dataclasses.replace(config, **changes)
    return apply_overrides(config, list(args.set))


def default_run_dir(config: TrainConfig) -> Path:
    """``runs/<env>-<layout>-k<K>-<method>-seed<S>`` (layout files by their stem)."""
    layout = Path(config.resolved_layout).stem
    return (
        Path("runs") / f"{config.env}-{layout}-k{config.agents}-{config.method}-seed{config.seed}"
    )


def run_train_command(args: argparse.Namespace) -> int:
    """``shieldkit train``: returns the exit code. A NonFiniteError propagates to
    ``shieldkit.cli.main``, which prints it as one line and exits 2, as for every command."""
    config = config_from_args(args)
    return run_training(config, Path(args.out) if args.out is not None else None)


def run_training(config: TrainConfig, out: Path | None = None) -> int:
    """Train (or resume) into ``out`` (None: ``default_run_dir``) as ``shieldkit train`` does:
    its notes on stderr, its last line on stdout; returns its exit code (0, or
    ``EXIT_SIGNAL_BASE`` + the signal that stopped it after a checkpoint)."""
    out = default_run_dir(config) if out is None else out
    trainer = Trainer(config, out)
    if trainer.added_fields:
        print(
            f"note: {out / CONFIG_FILE} predates the fields {', '.join(trainer.added_fields)}; "
            "the run continues with these values (--set chooses others)",
            file=sys.stderr,
        )
    for note in trainer.notes:
        print(f"note: {note}", file=sys.stderr)
    result = trainer.run()
    if result.signal is not None:
        name = signal.Signals(result.signal).name
        print(
            f"shieldkit: {name} received: checkpoint written at step {result.env_steps} in "
            f"{out}; run the same command to resume",
            file=sys.stderr,
        )
        return EXIT_SIGNAL_BASE + result.signal
    state = "finished" if result.finished else "stopped"
    resumed = f", resumed from {result.resumed_from}" if result.resumed_from is not None else ""
    print(
        f"{state}: {result.env_steps} steps, {result.episodes} episodes in "
        f"{result.seconds:.1f} s{resumed} -> {out}"
    )
    return 0
