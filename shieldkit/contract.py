"""The command line's exit codes and the defaults that its flags share with the library
(docs/design.md, "Command line"). Only constants: the CLI reads them to build ``--help``
without loading torch or z3, and every command returns them, so each value is written once.
"""

from __future__ import annotations

EXIT_OK = 0
"""Success: every checked property holds (``repair``: the repaired shield is certified)."""

EXIT_VIOLATION = 1
"""A verification found a violation (``repair``: the repaired shield is not certified); no
other outcome exits 1."""

EXIT_BAD_INPUT = 2
"""Bad input or usage (and a run stopped by a non-finite value)."""

EXIT_INTERNAL = 70
"""An unexpected exception: a bug in shieldkit (sysexits' EX_SOFTWARE)."""

EXIT_SIGNAL_BASE = 128
"""A training run stopped by SIGTERM or SIGINT exits with this + the signal number (143, 130)
after writing a checkpoint, as shells report a process stopped by that signal."""

EXIT_INTERRUPTED = EXIT_SIGNAL_BASE + 2
"""A command stopped by Ctrl-C (SIGINT, 2) outside a training run's own handler."""

DEFAULT_MAX_VIOLATIONS = 1000
"""``--max-violations`` of ``verify`` and ``report``: entries listed per list of the
verification JSON and report (the counts stay exact)."""

DEFAULT_MAX_STATES = 50_000_000
"""``--max-states`` of ``verify``: the largest checks run today fit below it (ISR K = 4, 2.96
million states; a SUNY-sized 74-cell map with K = 4, 27.6 million states, 7 minutes)."""

DEFAULT_CHUNK_SIZE = 131_072
"""``--chunk-size`` of ``verify``: states per chunk of the streaming exhaustive check."""

DEFAULT_EPISODES = 20
"""``--episodes`` of ``verify``: rollout episodes of the Overcooked audits."""

DEFAULT_CONFIGURATIONS = 64
"""``--configurations`` of ``verify --method position``: object configurations per chef
placement."""

DEFAULT_REPAIR_ROUNDS = 5
"""``--rounds`` of ``repair``: fine-tuning rounds before the exception table
(``RepairConfig.rounds``)."""

DEFAULT_REPAIR_STEPS = 100
"""``--steps`` of ``repair``: Adam steps per fine-tuning round
(``RepairConfig.steps_per_round``)."""

MIN_MARGIN = 1e-3
"""``--min-margin`` of ``repair``: the smallest |F_i - t| that ``shieldkit repair`` and the
``cegis`` method's final repair aim for (``RepairConfig.min_margin``,
``CounterexampleConfig.min_margin``): 15-20x the float error bound of the ci and quick shields
on ISR (``verify.numerics``: 4.5e-5 to 6.5e-5), so a decision that passes it is also robust to
arithmetic somewhat sloppier than binary32's."""

DEFAULT_PRESET = "quick"
"""``--preset`` of ``train`` and ``experiment`` (and the demo's): the one default preset
(docs/presets.md says why; ``TrainConfig()`` itself holds the paper's values, the ``paper``
preset)."""
