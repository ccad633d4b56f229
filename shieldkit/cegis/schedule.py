"""The ``cegis`` schedule: when the trainer's shield is searched, corrected and repaired.

``CegisSchedule`` is the ``train.ShieldSchedule`` of the ``cegis`` method (not in the paper).
The trainer calls it at two points: before each regular shield round
(``before_shield_round``: every ``counterexamples.every``-th round, a search of the current
shield whose finds go into the store, then up to ``certify_rounds`` correction rounds each
followed by another search) and after the last environment step (``after_last_step``: up to
``final_rounds`` searches with a correction round between two, then on a gridworld the optional
``final_repair``). Every regular shield round draws ``counterexamples.fraction`` of its
minibatch from the store (``sampler``). The schedule owns the store, the search cache, the
last clean shield (``act_with_clean``) and ``counterexamples.csv`` (one row per search,
``SEARCH_COLUMNS``); its part of the checkpoint is ``state_dict``.
"""

from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import Any, ClassVar, TextIO

from shieldkit.cegis.gridworld import gridworld_replay_targets
from shieldkit.cegis.overcooked import SearchCache
from shieldkit.cegis.rows import SearchResult
from shieldkit.cegis.search import search
from shieldkit.cegis.store import CounterexampleStore, StoreSampler
from shieldkit.checkpoint import cut_log, write_log
from shieldkit.config import TrainConfig
from shieldkit.run_dir import SEARCH_FILE
from shieldkit.train import Trainer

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
counts those rounds, which precede the regular round); ``final`` for the rounds after the last
environment step (``counterexamples.final_rounds``); or ``repair`` for the search after the
final repair. Then: states searched, states where the shield allowed an unsafe joint action,
those joint actions (rows labelled unsafe), deadlocked states and their progress joint actions
(rows labelled safe), blocked actions that could be allowed without a violation (rows labelled
safe, ``counterexamples.permissive``), rows new to the store, rows the store then held."""

LOG_BYTES_KEY = "search_log_bytes"
"""The checkpoint's entry holding the length of ``counterexamples.csv`` at the checkpoint."""


def clean(found: SearchResult) -> bool:
    """A counterexample search found no allowed unsafe joint action and no deadlocked state."""
    return bool(found.unsafe_rows == 0 and found.progress_rows == 0)


class CegisSchedule:
    """The searches, correction rounds and final repair of one ``cegis`` run.

    ``CegisSchedule(config, env)`` builds the store for ``env``'s sizes; the trainer takes the
    class itself as its ``schedule`` factory (``shieldkit.train_command.make_trainer``).
    """

    logs: ClassVar[dict[str, str]] = {SEARCH_FILE: LOG_BYTES_KEY}
    """The schedule's log and the checkpoint entry recording its length."""

    def __init__(self, config: TrainConfig, env: Any) -> None:
        self.config = config.counterexamples
        self.store = CounterexampleStore(
            self.config.capacity, env.num_agents, env.obs_dim, env.state_dim
        )
        self.cache = SearchCache()
        """What the searches share (the pose pairs, and the states between searches with no
        environment step between)."""
        self.clean_shield: Any = None
        """``act_with_clean``: a copy of the last shield a search found clean, which masks the
        policy (None until the first clean search, or when the option is off)."""
        self.replay_targets: Any = None
        """On a gridworld with K >= 3: the replay buffer's unsafe transitions target their
        colliding agents, as the store's rows do (``gridworld_replay_targets``)."""
        if config.env == "gridworld" and env.num_agents >= 3:
            self.replay_targets = gridworld_replay_targets(env.layout, env.config.freeze_on_goal)
        self._log: TextIO | None = None

    # -- what the trainer reads ----------------------------------------------------------------

    def sampler(self, unsafe_only: bool = False) -> StoreSampler:
        """The draws of a shield round: ``fraction`` of each minibatch from the store
        (``unsafe_only``: its unsafe rows alone, the correction rounds' draws)."""
        return StoreSampler(
            self.store,
            self.config.fraction,
            unsafe_only=unsafe_only,
            balanced=self.config.balanced,
            replay_targets=self.replay_targets,
        )

    def masking_shield(self, shield: Any) -> Any:
        """The shield that masks the policy: the last clean one under ``act_with_clean`` once a
        search found one, else ``shield``, the one being trained."""
        return self.clean_shield if self.clean_shield is not None else shield

    # -- the two points the trainer calls ------------------------------------------------------

    def before_shield_round(self, trainer: Trainer, shield_round: int) -> None:
        """Before regular shield round ``shield_round``: every ``every``-th round, a search and
        the ``certify_rounds`` correction rounds after it."""
        every = self.config.every
        if every and shield_round % every == 0:
            found = self.search(trainer, shield_round)
            self.certify(trainer, found, self.config.certify_rounds, shield_round, "certify")

    def after_last_step(self, trainer: Trainer, shield_round: int) -> None:
        """After the last environment step (``shield_round``: regular rounds done): up to
        ``final_rounds`` searches, with a ``certify`` update round between two, so that the
        shield ends on a search that found nothing when it can: on a gridworld that search is
        the exhaustive check of (1) and of liveness (3). Then, with ``final_repair`` on a
        gridworld, the repair when the shield is not certified with ``min_margin`` to spare.
        Under ``act_with_clean`` the run's shield is the last clean one either way."""
        cx = self.config
        certified = False
        if cx.final_rounds:
            found = self.search(trainer, shield_round, "final")
            certified = self.certify(trainer, found, cx.final_rounds - 1, shield_round, "final")
        if cx.final_repair and trainer.env.env_id == "gridworld":
            if not certified or not self.wide_enough(trainer.shield):
                self.final_repair(trainer, shield_round + cx.final_rounds)

    # -- the steps ------------------------------------------------------------------------------

    def search(self, trainer: Trainer, shield_round: int, phase: str = "train") -> SearchResult:
        """Search the trainer's current shield, add the finds to the store, log one row."""
        start = time.perf_counter()
        cx = self.config
        found = search(
            trainer.shield,
            trainer.env,
            trainer.buffer,
            cx.window,
            cx.liveness,
            cx.permissive,
            cx.deadlocks,
            cx.pose_configurations,
            cache=self.cache,
        )
        new = self.store.add(found.rows, shield_round)
        values = (
            trainer.env_steps,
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
        assert self._log is not None
        self._log.write(",".join(str(v) for v in values) + "\n")
        trainer.timings["counterexamples"] += time.perf_counter() - start
        tb = trainer.tensorboard
        if tb is not None:
            tb.add_scalar("cegis/violating_states", found.violating_states, trainer.env_steps)
            tb.add_scalar("cegis/deadlocked_states", found.deadlocked_states, trainer.env_steps)
            tb.add_scalar("cegis/store_rows", len(self.store), trainer.env_steps)
        return found

    def certify(
        self, trainer: Trainer, found: SearchResult, searches: int, shield_round: int, phase: str
    ) -> bool:
        """While the last search ``found`` something and fewer than ``searches`` more searches
        ran: one shield update round whose store draws are the unsafe rows alone (the safe
        rows, which pull decisions open, stay out of these corrections; with
        ``certify_deadlocks``, after a search that found deadlocked states, the store's
        ordinary draws, so that the round also opens ways out), then another search, logged as
        ``phase`` with ``shield_round`` counting up. True when the last search found nothing;
        under ``act_with_clean`` that shield then masks the policy."""
        for extra in range(1, searches + 1):
            if clean(found):
                break
            unsafe_only = not (self.config.certify_deadlocks and found.progress_rows)
            trainer.update_shield(self.sampler(unsafe_only))
            found = self.search(trainer, shield_round + extra, phase)
        is_clean = clean(found)
        if is_clean and self.config.act_with_clean:
            self.keep_clean_shield(trainer.shield)
        return is_clean

    def wide_enough(self, shield: Any) -> bool:
        """``shield`` is certified and decides no entry closer to t than ``min_margin`` (one
        exhaustive verification)."""
        from shieldkit.repair import wide_enough
        from shieldkit.verify.command import verify_shield

        result = verify_shield(shield, "exhaustive")
        return wide_enough(result, self.config.min_margin)

    def final_repair(self, trainer: Trainer, shield_round: int) -> None:
        """``final_repair``: fine-tune the trained shield's networks towards the most
        permissive certified sets near its own (``repair.repair_targets`` with
        ``permissive``, the targets of ``shieldkit repair``'s default: a largest safe box in
        every state where liveness allows) by ``repair.finetune_until_certified``, and keep
        the result if it certifies; then one search, logged as ``phase = repair``."""
        from shieldkit.repair import RepairConfig, finetune_until_certified, repair_targets
        from shieldkit.verify.evaluation import evaluate_shield

        start = time.perf_counter()
        shield = trainer.shield
        ev = evaluate_shield(shield)
        targets = repair_targets(ev.layout, ev.states, ev.allowed, ev.freeze_on_goal, True)
        config = RepairConfig(rounds=self.config.final_repair, min_margin=self.config.min_margin)
        tuned, _, certified, _ = finetune_until_certified(
            shield, ev.layout, ev.states, targets, config
        )
        if certified:
            shield.load_state_dict(tuned.state_dict())
        trainer.timings["counterexamples"] += time.perf_counter() - start
        found = self.search(trainer, shield_round, "repair")
        if clean(found) and self.config.act_with_clean:
            self.keep_clean_shield(shield)

    def keep_clean_shield(self, shield: Any) -> None:
        """Make ``clean_shield`` a copy of ``shield``."""
        if self.clean_shield is None:
            self.clean_shield = copy.deepcopy(shield)
        else:
            self.clean_shield.load_state_dict(shield.state_dict())

    # -- the run directory and the checkpoint --------------------------------------------------

    def open_log(self, out_dir: Path) -> None:
        """Open ``counterexamples.csv`` for appending (its header written when it is empty)."""
        self._log = open(out_dir / SEARCH_FILE, "a", newline="")
        if self._log.tell() == 0:
            self._log.write(",".join(SEARCH_COLUMNS) + "\n")
            self._log.flush()

    def close(self) -> None:
        """Close ``counterexamples.csv``."""
        if self._log is not None and not self._log.closed:
            self._log.close()

    def state_dict(self) -> dict[str, Any]:
        """The schedule's entries of the checkpoint, in the order written: the store
        (``counterexamples``), the clean shield when there is one, and the length of
        ``counterexamples.csv`` (flushed and synced first)."""
        assert self._log is not None
        write_log(self._log, None)
        state: dict[str, Any] = {"counterexamples": self.store.state_dict()}
        if self.clean_shield is not None:
            state["clean_shield"] = self.clean_shield.state_dict()
        state[LOG_BYTES_KEY] = self._log.tell()
        return state

    def load_state_dict(self, state: dict[str, Any], shield: Any, out_dir: Path) -> None:
        """Restore ``state_dict`` output (``shield``: the restored trained shield, whose copy
        the clean shield starts as) and cut ``counterexamples.csv`` back to its length."""
        self.store.load_state_dict(state["counterexamples"])
        if "clean_shield" in state:
            self.keep_clean_shield(shield)
            self.clean_shield.load_state_dict(state["clean_shield"])
        log = out_dir / SEARCH_FILE
        if log.exists():  # checked against the manifest before: never extends the file
            cut_log(log, int(state[LOG_BYTES_KEY]))
