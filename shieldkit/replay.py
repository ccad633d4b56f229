"""Replay buffer of every transition the shield learns from (Section 4.1, Hyperparameters).

Transitions arrive in lockstep from B environments. Each environment keeps its own stream of
consecutive steps, so a sampled sequence is T consecutive steps of one environment (sequences
may run across an episode boundary: the shield's networks are feed-forward, each transition is
a sample on its own). Observations and states are stored as uint8 (one-hot and lossless
encodings are small integers): 2e6 Overcooked transitions (2 x 520 + 520 bytes each) take
about 3.1 GB. Memory is allocated in blocks as the buffer fills, never all up front.

When full, each environment's stream is a ring that overwrites its oldest step, so the buffer
keeps the newest ``capacity`` transitions (rounded down to a multiple of B).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from shieldkit.errors import ShieldkitError

_BLOCK_STEPS = 4096
"""Steps per environment in one storage block."""

_FIELDS = ("obs", "state", "joint_actions", "unsafe", "done")


@dataclass(frozen=True)
class ReplayBatch:
    """A minibatch of N = sequences x T transitions, sequence-major (rows s*T .. s*T+T-1)."""

    obs: torch.Tensor
    """float32 [N, K, obs_dim]: each agent's observation."""

    state: torch.Tensor
    """float32 [N, S]: the global state (input of D)."""

    joint_actions: torch.Tensor
    """long [N, K]: the joint action taken."""

    unsafe: torch.Tensor
    """bool [N]: the environment's unsafe label of (state, joint action)."""

    allow: torch.Tensor | None = None
    """bool [N] or None (every transition of the replay buffer): rows whose safe target is
    put on the allowed decision min_i F_i(s, a_i) itself rather than on F(s, a), so that the
    shield learns to *allow* that joint action (the ``cegis`` progress rows of deadlocked
    states; ``shield_losses.shield_loss``)."""

    target_agents: torch.Tensor | None = None
    """bool [N, K] or None (all agents, every transition of the replay buffer): the agents
    whose F_i(s, a_i) the row's L^F target is put on, through the min over them alone. A
    ``cegis`` row of an unsafe agent pair with K >= 3 names that pair: the other agents only
    complete the joint action and did not cause the collision (``shield_losses.shield_loss``)."""

    def to(self, device: torch.device | str) -> ReplayBatch:
        """The same batch on ``device``."""
        return ReplayBatch(
            obs=self.obs.to(device),
            state=self.state.to(device),
            joint_actions=self.joint_actions.to(device),
            unsafe=self.unsafe.to(device),
            allow=None if self.allow is None else self.allow.to(device),
            target_agents=None if self.target_agents is None else self.target_agents.to(device),
        )

    def __len__(self) -> int:
        return int(self.unsafe.shape[0])

    @staticmethod
    def concat(batches: list[ReplayBatch]) -> ReplayBatch:
        """The rows of ``batches`` one after the other (at least one batch); ``allow`` is
        None when no batch has one, else False for the rows of the batches without;
        ``target_agents`` likewise None or all agents for the rows of the batches without."""
        allow = None
        if any(b.allow is not None for b in batches):
            allow = torch.cat(
                [
                    b.allow if b.allow is not None else torch.zeros(len(b), dtype=torch.bool)
                    for b in batches
                ]
            )
        target_agents = None
        if any(b.target_agents is not None for b in batches):
            target_agents = torch.cat(
                [
                    b.target_agents
                    if b.target_agents is not None
                    else torch.ones(b.joint_actions.shape, dtype=torch.bool)
                    for b in batches
                ]
            )
        return ReplayBatch(
            obs=torch.cat([b.obs for b in batches]),
            state=torch.cat([b.state for b in batches]),
            joint_actions=torch.cat([b.joint_actions for b in batches]),
            unsafe=torch.cat([b.unsafe for b in batches]),
            allow=allow,
            target_agents=target_agents,
        )


def _as_uint8(name: str, array: np.ndarray) -> np.ndarray:
    """``array`` as uint8, refusing values that uint8 cannot hold exactly."""
    if array.dtype == np.uint8:
        return array
    if array.dtype == np.bool_:
        return array.astype(np.uint8)
    if not np.issubdtype(array.dtype, np.number):
        raise ShieldkitError(f"replay buffer: {name} must be numeric, got {array.dtype}")
    converted = array.astype(np.uint8)
    if not np.array_equal(converted, array):
        raise ShieldkitError(f"replay buffer: {name} must hold integers in [0, 255]")
    return converted


def _probabilities(weights: np.ndarray, size: int) -> np.ndarray:
    """Sampling probabilities from non-negative ``weights`` [size] (float64, summing to 1)."""
    w = np.asarray(weights, np.float64)
    if w.shape != (size,) or not np.all(np.isfinite(w)) or w.min() < 0 or w.sum() <= 0:
        raise ShieldkitError(
            f"replay buffer: unsafe_weights must be {size} finite non-negative numbers, not all 0"
        )
    return w / w.sum()


class ReplayBuffer:
    """Every transition (obs, state, joint action, unsafe, done) of B environments.

    ``capacity``: total transitions kept (the newest when full); ``num_envs`` B;
    ``num_agents`` K; ``obs_dim`` per agent; ``state_dim`` S.
    """

    def __init__(
        self, capacity: int, num_envs: int, num_agents: int, obs_dim: int, state_dim: int
    ) -> None:
        if min(capacity, num_envs, num_agents, obs_dim) <= 0 or state_dim < 0:
            raise ShieldkitError("replay buffer sizes must be positive")
        if capacity < num_envs:
            raise ShieldkitError(
                f"replay buffer capacity {capacity} is smaller than the {num_envs} environments"
            )
        self.capacity = capacity
        self.num_envs = num_envs
        self.num_agents = num_agents
        self.obs_dim = obs_dim
        self.state_dim = state_dim
        self.steps_per_env = capacity // num_envs
        """Ring length of each environment's stream."""
        self._block_steps = min(_BLOCK_STEPS, self.steps_per_env)
        self._blocks: list[dict[str, np.ndarray]] = []
        self._added = 0  # steps added per environment since creation
        self._start = 0  # ring slot of each stream's oldest step
        self._unsafe_cache: tuple[int, np.ndarray, np.ndarray] | None = None

    def _specs(self) -> dict[str, tuple[tuple[int, ...], type[np.generic]]]:
        """Per-step shape and dtype of every stored field."""
        k = self.num_agents
        return {
            "obs": ((k, self.obs_dim), np.uint8),
            "state": ((self.state_dim,), np.uint8),
            "joint_actions": ((k,), np.uint8),
            "unsafe": ((), np.bool_),
            "done": ((), np.bool_),
        }

    def _new_block(self) -> dict[str, np.ndarray]:
        b, t = self.num_envs, self._block_steps
        return {
            name: np.zeros((b, t, *shape), dtype) for name, (shape, dtype) in self._specs().items()
        }

    def __len__(self) -> int:
        """Transitions held (all environments together)."""
        return self.steps_held * self.num_envs

    @property
    def steps_held(self) -> int:
        """Steps held per environment."""
        return min(self._added, self.steps_per_env)

    @property
    def steps_added(self) -> int:
        """Steps added per environment since creation (or since the loaded checkpoint's
        creation): it changes exactly when the held transitions do."""
        return self._added

    @property
    def nbytes(self) -> int:
        """Bytes of storage allocated so far."""
        return sum(a.nbytes for block in self._blocks for a in block.values())

    def add(
        self,
        obs: np.ndarray,
        state: np.ndarray,
        joint_actions: np.ndarray,
        unsafe: np.ndarray,
        done: np.ndarray,
    ) -> None:
        """Append one step of every environment.

        ``obs`` [B, K, obs_dim] and ``state`` [B, S] (uint8, or integers in [0, 255]),
        ``joint_actions`` [B, K] in [0, 255], ``unsafe`` bool [B], ``done`` bool [B] (the step
        ended the episode, so the next step of that environment starts a new one).
        """
        b, k = self.num_envs, self.num_agents
        arrays = {
            "obs": (np.asarray(obs), (b, k, self.obs_dim)),
            "state": (np.asarray(state), (b, self.state_dim)),
            "joint_actions": (np.asarray(joint_actions), (b, k)),
            "unsafe": (np.asarray(unsafe), (b,)),
            "done": (np.asarray(done), (b,)),
        }
        for name, (array, shape) in arrays.items():
            if array.shape != shape:
                raise ShieldkitError(
                    f"replay buffer: {name} has shape {list(array.shape)}, expected {list(shape)}"
                )
        values = {
            "obs": _as_uint8("obs", arrays["obs"][0]),
            "state": _as_uint8("state", arrays["state"][0]),
            "joint_actions": _as_uint8("joint_actions", arrays["joint_actions"][0]),
            "unsafe": arrays["unsafe"][0].astype(np.bool_),
            "done": arrays["done"][0].astype(np.bool_),
        }
        if self._added < self.steps_per_env:
            slot = self._added
        else:  # full: overwrite each stream's oldest step
            slot = self._start
            self._start = (self._start + 1) % self.steps_per_env
        block_index, offset = divmod(slot, self._block_steps)
        while len(self._blocks) <= block_index:
            self._blocks.append(self._new_block())
        block = self._blocks[block_index]
        for name, value in values.items():
            block[name][:, offset] = value
        self._added += 1

    def _gather(self, name: str, envs: np.ndarray, slots: np.ndarray) -> np.ndarray:
        """Rows ``(envs[n], slots[n])`` of one field, across blocks."""
        first = self._blocks[0][name]
        out = np.empty((envs.shape[0], *first.shape[2:]), first.dtype)
        blocks, offsets = np.divmod(slots, self._block_steps)
        for index in np.unique(blocks):
            rows = blocks == index
            out[rows] = self._blocks[int(index)][name][envs[rows], offsets[rows]]
        return out

    def unsafe_steps(self) -> tuple[np.ndarray, np.ndarray]:
        """Where the held unsafe transitions are: (env [U], step [U], 0 = oldest held step).

        Read-only arrays, computed once per buffer content: a shield update round samples
        dozens of minibatches between two ``add`` calls, and the scan of every held step
        was most of the cost of each ``sample``.
        """
        if self._unsafe_cache is None or self._unsafe_cache[0] != self._added:
            envs, steps = self._scan_unsafe()
            envs.flags.writeable = False
            steps.flags.writeable = False
            self._unsafe_cache = (self._added, envs, steps)
        return self._unsafe_cache[1], self._unsafe_cache[2]

    def _scan_unsafe(self) -> tuple[np.ndarray, np.ndarray]:
        held = self.steps_held
        envs, steps = [], []
        for index, block in enumerate(self._blocks):
            env, offset = np.nonzero(block["unsafe"])
            logical = (index * self._block_steps + offset - self._start) % self.steps_per_env
            keep = (index * self._block_steps + offset < self.steps_per_env) & (logical < held)
            envs.append(env[keep])
            steps.append(logical[keep])
        if not envs:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return np.concatenate(envs).astype(np.int64), np.concatenate(steps).astype(np.int64)

    def sample(
        self,
        num_sequences: int,
        sequence_length: int,
        rng: np.random.Generator,
        unsafe_fraction: float = 0.0,
        unsafe_weights: np.ndarray | None = None,
    ) -> ReplayBatch:
        """``num_sequences`` runs of ``sequence_length`` consecutive steps of one environment.

        Environments and start steps are drawn uniformly with ``rng`` (the paper's sampling);
        a sequence never wraps from the newest step to the oldest. With ``unsafe_fraction`` > 0,
        that fraction of the sequences (rounded) is instead placed around an unsafe transition
        drawn uniformly from those held (none if there are none), at a uniform position in the
        sequence; ``unsafe_weights`` [U] (aligned with ``unsafe_steps()``, non-negative, not
        all 0) draws them with probability proportional to it instead. While fewer than
        ``sequence_length`` steps are held per environment the sequences are as long as the
        steps held. Returns N = sequences x length rows, sequence-major.
        """
        held = self.steps_held
        if held == 0:
            raise ShieldkitError("replay buffer is empty")
        if num_sequences <= 0 or sequence_length <= 0:
            raise ShieldkitError("replay buffer: sample sizes must be positive")
        if not 0.0 <= unsafe_fraction <= 1.0:
            raise ShieldkitError(f"replay buffer: unsafe_fraction {unsafe_fraction} not in [0, 1]")
        length = min(sequence_length, held)
        envs = rng.integers(0, self.num_envs, size=num_sequences)
        starts = rng.integers(0, held - length + 1, size=num_sequences)
        wanted = round(num_sequences * unsafe_fraction)
        if wanted:
            unsafe_envs, unsafe_steps = self.unsafe_steps()
            if unsafe_envs.size:
                if unsafe_weights is None:
                    pick = rng.integers(0, unsafe_envs.size, size=wanted)
                else:
                    p = _probabilities(unsafe_weights, unsafe_envs.size)
                    pick = rng.choice(unsafe_envs.size, size=wanted, p=p)
                position = rng.integers(0, length, size=wanted)
                envs[:wanted] = unsafe_envs[pick]
                starts[:wanted] = np.clip(unsafe_steps[pick] - position, 0, held - length)
        logical = starts[:, None] + np.arange(length)[None, :]
        return self.gather(np.repeat(envs, length), logical.reshape(-1))

    def gather_raw(
        self, envs: np.ndarray, steps: np.ndarray, names: tuple[str, ...]
    ) -> list[np.ndarray]:
        """Stored fields (uint8 / bool, as held) of the transitions at (``envs[n]``, ``steps[n]``).

        ``names`` from obs, state, joint_actions, unsafe, done; ``envs``, ``steps`` int [N]
        -> one array [N, ...] per name, without the float32 conversion of ``gather``.
        """
        slots = self._slots(envs, steps)
        return [self._gather(name, envs, slots) for name in names]

    def _slots(self, envs: np.ndarray, steps: np.ndarray) -> np.ndarray:
        held = self.steps_held
        if envs.shape != steps.shape or envs.ndim != 1:
            raise ShieldkitError("replay buffer: gather needs two index arrays of one shape [N]")
        if envs.size and (
            envs.min() < 0 or envs.max() >= self.num_envs or steps.min() < 0 or steps.max() >= held
        ):
            raise ShieldkitError("replay buffer: gather index out of the held range")
        slots: np.ndarray = (self._start + steps) % self.steps_per_env
        return slots

    def gather(self, envs: np.ndarray, steps: np.ndarray) -> ReplayBatch:
        """The transitions at (``envs[n]``, ``steps[n]``), steps counted from the oldest held.

        ``envs``, ``steps`` int [N] -> a ReplayBatch of N rows (e.g. ``unsafe_steps()``'s).
        """
        slots = self._slots(envs, steps)
        return ReplayBatch(
            obs=torch.from_numpy(self._gather("obs", envs, slots).astype(np.float32)),
            state=torch.from_numpy(self._gather("state", envs, slots).astype(np.float32)),
            joint_actions=torch.from_numpy(
                self._gather("joint_actions", envs, slots).astype(np.int64)
            ),
            unsafe=torch.from_numpy(self._gather("unsafe", envs, slots)),
        )

    def state_dict(self) -> dict[str, np.ndarray]:
        """The buffer's contents, oldest step first: [B, steps held, ...] per field, plus sizes."""
        held = self.steps_held
        env_rows = np.repeat(np.arange(self.num_envs), held)
        slots = np.tile((self._start + np.arange(held)) % self.steps_per_env, self.num_envs)
        out: dict[str, np.ndarray] = {}
        for name, (step_shape, dtype) in self._specs().items():
            shape = (self.num_envs, held, *step_shape)
            if held:
                out[name] = self._gather(name, env_rows, slots).reshape(shape)
            else:
                out[name] = np.zeros(shape, dtype)
        sizes = (self.capacity, self.num_envs, self.num_agents, self.obs_dim, self.state_dim)
        out["sizes"] = np.array(sizes, np.int64)
        out["added"] = np.array(self._added, np.int64)
        return out

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore ``state_dict()`` output into a buffer of the same sizes."""
        missing = [name for name in (*_FIELDS, "sizes", "added") if name not in state]
        if missing:
            raise ShieldkitError(f"replay buffer state lacks {', '.join(missing)}")
        sizes = (self.capacity, self.num_envs, self.num_agents, self.obs_dim, self.state_dim)
        if tuple(int(v) for v in np.asarray(state["sizes"]).reshape(-1)) != sizes:
            raise ShieldkitError(
                f"replay buffer state has sizes {np.asarray(state['sizes']).tolist()}, "
                f"expected {list(sizes)}"
            )
        added = int(state["added"])
        held = min(added, self.steps_per_env)
        for name, (step_shape, dtype) in self._specs().items():
            expected = (self.num_envs, held, *step_shape)
            array = np.asarray(state[name])
            if array.shape != expected or array.dtype != dtype:
                raise ShieldkitError(
                    f"replay buffer state field {name} has shape {list(array.shape)} and dtype "
                    f"{array.dtype}, expected {list(expected)} {np.dtype(dtype)}"
                )
        self._blocks = []
        self._start = 0
        self._unsafe_cache = None
        for step in range(0, held, self._block_steps):
            block = self._new_block()
            stop = min(step + self._block_steps, held)
            for name in _FIELDS:
                block[name][:, : stop - step] = state[name][:, step:stop]
            self._blocks.append(block)
        self._added = added
