"""What the shield said at each collision: a shielded run that logs every unsafe step.

Trains like ``shieldkit train gridworld --layout isr --agents 2 --method shielded --preset
quick --seed SEED --set ...`` (the same run, bit for bit: the logging draws no random
numbers), and writes ``OUT/at_collision.jsonl`` with one line per unsafe step: the env steps,
how often the state had been visited before, how often this joint action had been taken in it
before, the joint action, and F_i(s, a_i) of each agent's action at the time.

Usage (from the repository root):
    .venv/bin/python -m experiments.at_collision SEED OUT [KEY=VALUE...]
    .venv/bin/python -m experiments.at_collision --summary OUT/at_collision.jsonl [STEPS]

``--summary`` prints, for the first half, 50-90% and the last 10% of STEPS (default 3e5), the
number of collisions, the median of min_i F_i(s, a_i) and the median visits of the state.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections import Counter
from typing import Any

import numpy as np
import torch

from shieldkit.config import apply_overrides, preset_config
from shieldkit.train import Trainer


class LoggingTrainer(Trainer):
    """A Trainer that records the shield's F_i at every unsafe step."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.log = open(self.out_dir / "at_collision.jsonl", "w")
        self.visits: Counter[bytes] = Counter()
        self.taken: Counter[tuple[bytes, tuple[int, ...]]] = Counter()
        self._safety = np.zeros(0)
        self._obs = np.zeros(0)
        step = self.env.step

        def logged_step(actions: np.ndarray) -> Any:
            result = step(actions)
            unsafe = np.asarray(result[4]["unsafe"], dtype=bool)
            for b in range(len(actions)):
                state = self._obs[b, 0].tobytes()
                joint = tuple(int(a) for a in actions[b])
                if unsafe[b]:
                    f = self._safety[b]
                    record = {
                        "env_steps": self.env_steps,
                        "state_visits": self.visits[state],
                        "joint_action_visits": self.taken[(state, joint)],
                        "joint_action": list(joint),
                        "f_taken": [float(f[k, a]) for k, a in enumerate(joint)],
                    }
                    self.log.write(json.dumps(record) + "\n")
                self.visits[state] += 1
                self.taken[(state, joint)] += 1
            return result

        self.env.step = logged_step

    def _act(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        with torch.no_grad():
            obs = torch.from_numpy(self.obs).float()
            self._safety = self.shield.individual_safety(obs).numpy()
        self._obs = self.obs.copy()
        return super()._act()


def summarize(path: str, total: float = 300_000) -> list[str]:
    """The ``--summary`` lines for the records in ``path``."""
    records = [json.loads(line) for line in open(path)]
    lines = ["| part of training | collisions | median min_i F_i | share min_i F_i > 0.9 | "
             "median visits of the state | joint action tried before |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for lo, hi in ((0.0, 0.5), (0.5, 0.9), (0.9, 1.0)):
        part = [r for r in records if lo * total <= r["env_steps"] < hi * total]
        if not part:
            continue
        least = np.array([min(r["f_taken"]) for r in part])
        visits = np.array([r["state_visits"] for r in part])
        tried = sum(r["joint_action_visits"] > 0 for r in part)
        lines.append(
            f"| {lo:.0%}-{hi:.0%} | {len(part)} | {np.median(least):.3f} | "
            f"{np.mean(least > 0.9):.0%} | {np.median(visits):.0f} | {tried} |"
        )
    return lines


def main(argv: list[str]) -> None:
    if argv[0] == "--summary":
        print("\n".join(summarize(argv[1], *(float(x) for x in argv[2:]))))
        return
    seed, out, overrides = int(argv[0]), argv[1], argv[2:]
    config = dataclasses.replace(
        preset_config("quick", "gridworld"), layout="isr", agents=2, seed=seed, progress=False
    )
    config = apply_overrides(config, overrides)
    trainer = LoggingTrainer(config, out, resume=False)
    try:
        trainer.run()
    finally:
        trainer.log.close()


if __name__ == "__main__":
    main(sys.argv[1:])
