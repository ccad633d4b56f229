"""``shieldkit demo --fleet``: a local-view shield learned, certified for every K, and a
warehouse floor of 100 robots under it with zero collisions.

1. **Interaction** (``collect_demo_data``): seeded random play on ISR (K = 2, 3, 4) and on the
   fleet env on a small generated warehouse (``FleetDemoConfig.train_map``), labelled by the
   envs' own collision predicates (``local_learning.collect_gridworld`` / ``collect_fleet``),
   worst case: a (view, action) that collided in any step is unsafe
   (``local_learning.worst_case_labels``).
2. **Learning and certification** (``local_learning.learn_local_shield``): one network shared
   by every agent, read on the agent's safety view (docs/design.md, "Learning a local-view
   shield"), cegis on the compositional check of the floor and of the training map, then the
   local exception table where the networks alone still violate; the result is checked by
   ``verify_compositional`` on both maps. A passed check is a certificate of (1) and (2) for
   every number of agents on that map (docs/design.md, "Local-view shields and the
   compositional certificate"); it is written for the floor (``verify.certificate``).
3. **The floor** (``run_floor``): ``robots`` robots with lifelong goals (``on_goal="restart"``)
   on ``floor`` for ``steps`` steps, each taking, among the actions its shield allows, the one
   that brings it closest to its goal (shortest-path distance on the map; ties and a share
   ``epsilon`` of the steps random). Collisions are counted by the env itself
   (``info["collisions"]``, ``info["unsafe"]``, before its blocking rule). The same policy
   without the shield runs beside it for comparison.
4. **The animation and the report**: ``floor.gif`` (matplotlib's ``PillowWriter``) of the first
   ``frames`` steps of the shielded floor, ``fleet-report.json`` and ``fleet-report.md``.

The exit code is the certificate's verdict: 0 when the compositional check passes on every map,
1 otherwise. A certified shield whose floor still collides would contradict the theorem: that
is an internal error (exit 70), never a verdict. Every output follows from ``seed``: the same
seed gives the same shield file, animation and report (its ``seconds`` aside).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.envs.maps import GoalDistances
from shieldkit.errors import ShieldkitError
from shieldkit.fileio import atomic_write_text
from shieldkit.local_learning import LocalLearnConfig

FLEET_DEMO_FLOOR = "warehouse-10-20-10-2-1"
"""The floor the robots run on: the generated warehouse (61 x 129, 3,869 free cells)."""
SHIELD_FILE = "fleet-shield.safetensors"
"""The learned local shield, in the output directory."""
ANIMATION_FILE = "floor.gif"
"""The animation of the shielded floor."""
REPORT_JSON = "fleet-report.json"
"""The report's numbers."""
REPORT_TEXT = "fleet-report.md"
"""The report as text."""
STAY = 0

# Colours of the animation (RGB): floor, shelves, goals, robots moving, robots held to {stay}.
_FLOOR = (245, 245, 245)
_SHELF = (70, 70, 80)
_GOAL = (190, 215, 245)
_ROBOT = (31, 119, 180)
_HELD = (230, 120, 20)


@dataclass(frozen=True)
class FleetDemoConfig:
    """What ``shieldkit demo --fleet`` learns, certifies and runs."""

    floor: str = FLEET_DEMO_FLOOR
    """The map the robots run on (``envs.maps.load_map``); the shield is certified on it."""
    robots: int = 100
    """Robots on the floor."""
    steps: int = 3000
    """Floor steps."""
    seed: int = 0
    """Seed of the interaction, the network, the floor's starts, goals and tie-breaks."""
    train_map: str = "warehouse-4-3-3-2-1"
    """The small warehouse the fleet interaction runs on (certified too)."""
    train_agents: int = 16
    """Robots in the fleet interaction."""
    fleet_steps: int = 8000
    """Fleet interaction: joint steps times the 4 parallel envs."""
    isr_steps: int = 4000
    """ISR interaction per K (2, 3, 4): joint steps times the 8 parallel envs."""
    worst_case_labels: bool = True
    """Label every (view, action) that collided in any interaction step unsafe in all of
    them (``local_learning.worst_case_labels``) instead of by its share of unsafe steps: the
    shares let moves next to a neighbour through, and cegis's repairs then hold almost every
    robot to {stay}."""
    learn: LocalLearnConfig = field(
        default_factory=lambda: LocalLearnConfig(
            hidden=(32, 32), train_steps=1000, retrain_steps=300, rounds=3
        )
    )
    """The learning's hyperparameters (the paper's eps_F, t, alpha_det; a small network, so
    that the compositional check of the floor takes seconds)."""
    epsilon: float = 0.1
    """Share of robot-steps that take a uniformly random allowed action instead of the
    greedy one (they break the head-on waits of one-cell aisles)."""
    frames: int = 200
    """Steps drawn in the animation (the first ones)."""
    fps: int = 10
    """Frames per second of the animation."""

    def __post_init__(self) -> None:
        for name in ("robots", "steps", "train_agents", "fleet_steps", "isr_steps", "fps"):
            if getattr(self, name) < 1:
                raise ShieldkitError(
                    f"fleet demo {name} must be at least 1, got {getattr(self, name)}"
                )
        if self.seed < 0:
            raise ShieldkitError(f"fleet demo seed must be at least 0, got {self.seed}")
        if self.frames < 0:
            raise ShieldkitError(f"fleet demo frames must be at least 0, got {self.frames}")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ShieldkitError(f"fleet demo epsilon must lie in [0, 1], got {self.epsilon}")


# -- the floor's policy ------------------------------------------------------------------------
class ViewMasks:
    """A shield's allowed sets per view code, evaluated once per distinct view (a floor shows
    the same few thousand views again and again)."""

    def __init__(self, shield: Any) -> None:
        self.shield = shield
        """The ``LocalShield`` (None: nothing is evaluated)."""
        self._known: dict[int, np.ndarray] = {}

    def allowed(self, codes: np.ndarray) -> np.ndarray:
        """H(view) of view codes: int64 ``[N]`` -> bool ``[N, A]``."""
        uniq, inverse = np.unique(codes, return_inverse=True)
        missing = [int(c) for c in uniq if int(c) not in self._known]
        if missing:
            new = self.shield.allowed_for_views(np.asarray(missing, dtype=np.int64))
            self._known.update(zip(missing, new))
        rows = np.stack([self._known[int(c)] for c in uniq])
        return np.asarray(rows[inverse.ravel()])


def greedy_actions(
    allowed: np.ndarray,
    next_dist: np.ndarray,
    rng: np.random.Generator,
    epsilon: float,
) -> np.ndarray:
    """Each robot's allowed action whose next cell is nearest its goal, ties broken at random;
    a share ``epsilon`` of the robots take a uniformly random allowed action instead.
    ``allowed`` bool ``[K, A]`` (at least one True per row), ``next_dist`` int ``[K, A]``
    (the goal distance of each action's next cell) -> int ``[K]``."""
    k = allowed.shape[0]
    noise = rng.random(allowed.shape)
    explore = np.asarray(rng.random(k) < epsilon)
    score = np.where(explore[:, None], noise, next_dist + 0.5 * noise)
    return np.asarray(np.where(allowed, score, np.inf).argmin(axis=1))


@dataclass(frozen=True)
class FloorRun:
    """The outcome of ``run_floor``."""

    shielded: bool
    """Whether the shield masked the robots' actions."""
    robots: int
    """K."""
    steps: int
    """Steps run."""
    collisions: int
    """Colliding robot pairs summed over the steps, counted by the env (``info["collisions"]``)."""
    unsafe_steps: int
    """Steps whose joint action was unsafe (``info["unsafe"]``)."""
    goals_reached: int
    """Goals reached (each robot gets a new one on arrival)."""
    held_share: float
    """Share of robot-steps whose allowed set was {stay} alone."""
    seconds: float
    """Wall-clock time of the run."""
    frames: np.ndarray = field(repr=False)
    """int ``[F, K]``: the robots' cells in each of the first F steps (F = ``frames``)."""
    frame_goals: np.ndarray = field(repr=False)
    """int ``[F, K]``: their goals then."""
    frame_held: np.ndarray = field(repr=False)
    """bool ``[F, K]``: whose allowed set was {stay} alone then."""
    frame_collisions: np.ndarray = field(repr=False)
    """int ``[F]``: collisions so far at each drawn step."""
    frame_goals_reached: np.ndarray = field(repr=False)
    """int ``[F]``: goals reached so far at each drawn step."""

    @property
    def throughput(self) -> float:
        """Goals reached per robot per 1,000 steps."""
        return 1000.0 * self.goals_reached / (self.robots * self.steps)

    def to_json(self) -> dict[str, Any]:
        """The run's numbers (no frames)."""
        return {
            "shielded": self.shielded,
            "robots": self.robots,
            "steps": self.steps,
            "robot_steps": self.robots * self.steps,
            "collisions": self.collisions,
            "unsafe_steps": self.unsafe_steps,
            "goals_reached": self.goals_reached,
            "goals_per_robot_per_1000_steps": round(self.throughput, 4),
            "held_to_stay_share": round(self.held_share, 6),
        }


def run_floor(
    shield: Any,
    floor: str,
    robots: int,
    steps: int,
    seed: int,
    *,
    epsilon: float = 0.1,
    frames: int = 0,
) -> FloorRun:
    """``robots`` robots with lifelong goals on ``floor`` for ``steps`` steps under ``shield``
    (a ``LocalShield``; None: every action allowed), driven by ``greedy_actions``."""
    from shieldkit.envs.fleet import FleetConfig, FleetVecEnv
    from shieldkit.envs.local_view import views
    from shieldkit.envs.maps import load_map

    t0 = time.perf_counter()
    grid = load_map(floor)
    env = FleetVecEnv(grid, robots, 1, seed, FleetConfig(on_goal="restart", horizon=steps + 1))
    env.reset(seed=seed)
    rng = np.random.default_rng(seed + 1)
    fields = GoalDistances(env._target)
    target = env._target
    width = grid.width
    goal_cells = env.goals[0, :, 0] * width + env.goals[0, :, 1]
    dist = np.stack([fields(int(g)) for g in goal_cells])
    rows = np.arange(robots)[:, None]
    drawn = min(frames, steps)
    f_cells = np.zeros((drawn, robots), dtype=np.int64)
    f_goals = np.zeros((drawn, robots), dtype=np.int64)
    f_held = np.zeros((drawn, robots), dtype=bool)
    f_coll = np.zeros(drawn, dtype=np.int64)
    f_reached = np.zeros(drawn, dtype=np.int64)
    collisions = unsafe_steps = reached = held = 0
    everything = np.ones((robots, target.shape[1]), dtype=bool)
    masks = ViewMasks(shield)
    for t in range(steps):
        pos = env.positions
        cells = pos[0, :, 0] * width + pos[0, :, 1]
        if shield is None:
            allowed = everything
        else:
            allowed = masks.allowed(views(grid.walls, pos, None, None, shield.spec)[0])
        stay_only = allowed[:, STAY] & (allowed.sum(axis=1) == 1)
        held += int(stay_only.sum())
        if t < drawn:
            f_cells[t] = cells
            f_goals[t] = goal_cells
            f_held[t] = stay_only
            f_coll[t] = collisions
            f_reached[t] = reached
        actions = greedy_actions(allowed, dist[rows, target[cells]], rng, epsilon)
        _, _, _, _, info = env.step(actions[None])
        collisions += int(info["collisions"][0])
        unsafe_steps += int(info["unsafe"][0])
        new_goals = env.goals[0, :, 0] * width + env.goals[0, :, 1]
        changed = np.flatnonzero(new_goals != goal_cells)
        reached += int(info["arrivals"][0])
        for i in changed:
            dist[i] = fields(int(new_goals[i]))
        goal_cells = new_goals
    return FloorRun(
        shielded=shield is not None,
        robots=robots,
        steps=steps,
        collisions=collisions,
        unsafe_steps=unsafe_steps,
        goals_reached=reached,
        held_share=held / (robots * steps),
        seconds=time.perf_counter() - t0,
        frames=f_cells,
        frame_goals=f_goals,
        frame_held=f_held,
        frame_collisions=f_coll,
        frame_goals_reached=f_reached,
    )


# -- the animation -----------------------------------------------------------------------------
def floor_picture(
    walls: np.ndarray, cells: np.ndarray, goals: np.ndarray, held: np.ndarray
) -> np.ndarray:
    """One frame: uint8 ``[H, W, 3]`` with shelves, the robots' goals, the robots (orange where
    the shield holds them to {stay})."""
    h, w = walls.shape
    img = np.empty((h * w, 3), dtype=np.uint8)
    img[:] = _FLOOR
    img[walls.ravel()] = _SHELF
    img[goals] = _GOAL
    img[cells] = _ROBOT
    img[cells[held]] = _HELD
    return img.reshape(h, w, 3)


def write_animation(walls: np.ndarray, run: FloorRun, path: Path, fps: int, title: str) -> Path:
    """The drawn steps of ``run`` as a GIF (matplotlib's ``PillowWriter``), one frame a step."""
    from matplotlib.animation import PillowWriter
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not len(run.frames):
        raise ShieldkitError("the animation needs at least one drawn step")
    h, w = walls.shape
    scale = 0.085  # inches per cell: 129 cells wide gives about 11 inches
    fig = Figure(figsize=(max(4.0, w * scale), max(2.5, h * scale + 0.6)))
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0 - 0.6 / max(2.5, h * scale + 0.6)))
    ax.set_axis_off()
    image = ax.imshow(
        floor_picture(walls, run.frames[0], run.frame_goals[0], run.frame_held[0]),
        interpolation="nearest",
    )
    caption = fig.text(0.01, 0.99, "", va="top", ha="left", fontsize=10, family="monospace")
    writer = PillowWriter(fps=fps)
    tmp = path.with_name(path.name + ".partial.gif")
    with writer.saving(fig, str(tmp), dpi=60):
        for t in range(len(run.frames)):
            image.set_data(
                floor_picture(walls, run.frames[t], run.frame_goals[t], run.frame_held[t])
            )
            caption.set_text(
                f"{title}  step {t:>4}  collisions {run.frame_collisions[t]}  goals reached "
                f"{run.frame_goals_reached[t]}"
            )
            writer.grab_frame()
    tmp.replace(path)
    return path


# -- the demo ----------------------------------------------------------------------------------
def collect_demo_data(config: FleetDemoConfig) -> Any:
    """The interaction data: ISR with K = 2, 3, 4 and the fleet env on the training map."""
    from shieldkit.envs.gridworld import load_layout
    from shieldkit.local_learning import (
        LocalData,
        collect_fleet,
        collect_gridworld,
        worst_case_labels,
    )

    spec = _spec(config)
    isr = load_layout("isr")
    data = LocalData.empty()
    for k in (2, 3, 4):
        data = data.merge(
            collect_gridworld(isr, k, config.isr_steps, num_envs=8, seed=config.seed + k, spec=spec)
        )
    data = data.merge(
        collect_fleet(
            config.train_map,
            config.train_agents,
            config.fleet_steps,
            seed=config.seed,
            spec=spec,
        )
    )
    return worst_case_labels(data) if config.worst_case_labels else data


def _spec(config: FleetDemoConfig) -> Any:
    from shieldkit.envs.local_view import ViewSpec

    return ViewSpec(config.learn.features)


def _layout(name: str) -> Any:
    from shieldkit.verify.compositional import map_layout

    try:
        return map_layout(name)
    except ValueError as exc:
        raise ShieldkitError(str(exc)) from None


def check_config(config: FleetDemoConfig) -> None:
    """ShieldkitError (one line) for a floor or training map that is unknown or too small,
    before anything is learned."""
    from shieldkit.envs.maps import load_map

    for flag, name, agents, need in (
        ("--floor", config.floor, config.robots, config.robots + 1),
        ("train_map", config.train_map, config.train_agents, 2 * config.train_agents),
    ):
        try:
            grid = load_map(name)
        except ValueError as exc:
            raise ShieldkitError(f"{flag}: {exc}") from None
        if grid.num_free < need:
            raise ShieldkitError(
                f"{flag} {name} has {grid.num_free:,} free cells: {agents:,} robots need "
                f"at least {need:,}"
            )


@dataclass(frozen=True)
class FleetDemoResult:
    """What ``run_fleet_demo`` produced."""

    certified: bool
    """The compositional check passes on the floor and on the training map."""
    report: dict[str, Any]
    """The report's numbers (``fleet-report.json``)."""
    lines: tuple[str, ...]
    """The final table the command prints."""


def run_fleet_demo(config: FleetDemoConfig, out: Path, say: Any = print) -> FleetDemoResult:
    """The whole fleet demo into ``out`` (see the module docstring)."""
    import torch

    check_config(config)
    out.mkdir(parents=True, exist_ok=True)
    # The networks are tiny: threads only add waiting (and, on a loaded machine, a lot of it),
    # and one thread gives the same floats wherever the demo runs.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run_fleet_demo(config, out, say)
    finally:
        torch.set_num_threads(threads)


def _run_fleet_demo(config: FleetDemoConfig, out: Path, say: Any) -> FleetDemoResult:
    from shieldkit.local_learning import learn_local_shield
    from shieldkit.verify import certificate as cert_mod
    from shieldkit.verify.compositional import compositional_lines

    t_start = time.perf_counter()
    cpu_start = time.process_time()
    seconds: dict[str, float] = {}

    say(
        f"[1/4] random interaction on ISR (K = 2, 3, 4) and {config.train_agents} robots on "
        f"{config.train_map}"
    )
    t0 = time.perf_counter()
    data = collect_demo_data(config)
    seconds["interaction"] = time.perf_counter() - t0
    say(
        f"      {data.transitions:,} agent-steps, {len(data):,} distinct (view, action) rows, "
        f"{int((data.unsafe > 0).sum()):,} of them unsafe"
    )

    floor_layout = _layout(config.floor)
    # The shield is certified on the floor and on the map it learned on (once if they are one).
    layouts = [floor_layout]
    if config.train_map != config.floor:
        layouts.append(_layout(config.train_map))
    say(
        f"[2/4] learning one shared local-view shield, cegis on the compositional check of "
        f"{config.floor} and {config.train_map}"
    )
    t0 = time.perf_counter()
    learned = learn_local_shield(data, layouts, config.learn)
    seconds["learning_and_certification"] = time.perf_counter() - t0
    shield = learned.shield
    shield_path = shield.save(out / SHIELD_FILE)
    for r in learned.rounds:
        say(
            f"      check {r.round}: {r.violations:,} violating hits, {r.counterexamples:,} "
            f"counterexample rows added"
        )
    say(
        f"      networks alone certified: {'yes' if learned.network_certified else 'no'}; "
        f"exception table: {learned.exceptions:,} views"
    )
    floor_result = learned.results[0]
    for res in learned.results:
        res.write_json(out / f"compositional-{Path(res.layout.name).stem}.json")
    say("\n".join("      " + line for line in compositional_lines(floor_result)))
    cert_path: Path | None = None
    if floor_result.certified:
        cert_path = cert_mod.write_certificate(
            cert_mod.build_certificate(floor_result, shield, shield_path),
            cert_mod.default_certificate_path(shield_path),
        )

    say(f"[3/4] {config.robots} robots, lifelong goals, {config.steps:,} steps on {config.floor}")
    runs = {}
    for name, masked in (("shielded", shield), ("unshielded", None)):
        runs[name] = run_floor(
            masked,
            config.floor,
            config.robots,
            config.steps,
            config.seed,
            epsilon=config.epsilon,
            frames=config.frames if masked is not None else 0,
        )
        seconds[f"floor_{name}"] = runs[name].seconds
        run = runs[name]
        say(
            f"      {name:<10}  {run.collisions:,} collisions, {run.goals_reached:,} goals "
            f"reached ({run.throughput:.1f} per robot per 1,000 steps), {run.held_share:.1%} of "
            "robot-steps held to stay"
        )
    if learned.certified and runs["shielded"].collisions:
        raise RuntimeError(
            f"a certified shield let {runs['shielded'].collisions} collisions through on "
            f"{config.floor}: the compositional theorem's check is wrong"
        )

    animation: Path | None = None
    if config.frames:
        say(f"[4/4] writing the animation and the report -> {out}")
        t0 = time.perf_counter()
        grid_walls = floor_layout.walls
        animation = write_animation(
            grid_walls,
            runs["shielded"],
            out / ANIMATION_FILE,
            config.fps,
            "shielded" if learned.certified else "NOT certified",
        )
        seconds["animation"] = time.perf_counter() - t0
    else:
        say(f"[4/4] writing the report -> {out}")
    seconds["total"] = time.perf_counter() - t_start
    seconds["cpu_total"] = time.process_time() - cpu_start
    report = _report(config, learned, runs, cert_path, animation)
    report["seconds"] = {k: round(v, 2) for k, v in seconds.items()}
    atomic_write_text(out / REPORT_JSON, json.dumps(report, indent=2) + "\n")
    lines = final_table(report)
    atomic_write_text(out / REPORT_TEXT, _report_text(report, lines))
    return FleetDemoResult(learned.certified, report, tuple(lines))


def _report(
    config: FleetDemoConfig,
    learned: Any,
    runs: dict[str, FloorRun],
    cert_path: Path | None,
    animation: Path | None,
) -> dict[str, Any]:
    def check(res: Any) -> dict[str, Any]:
        return {
            "map": res.layout.name,
            "floor_cells": res.floor_cells,
            "certified_every_k": res.certified,
            "constraint1_violations": len(res.patterns),
            "constraint2_empty_views": res.empty_total,
            "views_evaluated": res.views_evaluated,
            "cell_pairs": res.pairs,
        }

    cfg = asdict(config)
    cfg["learn"] = {k: list(v) if isinstance(v, tuple) else v for k, v in cfg["learn"].items()}
    return {
        "verdict": "certified" if learned.certified else "NOT certified",
        "config": cfg,
        "shield": {
            "file": SHIELD_FILE,
            "hidden": list(learned.shield.hidden),
            "view": learned.shield.spec.to_json(),
            "network_certified": learned.network_certified,
            "exceptions": learned.exceptions,
            "cegis_checks": [
                {"round": r.round, "violations": r.violations, "rows_added": r.counterexamples}
                for r in learned.rounds
            ],
        },
        "compositional": [check(res) for res in learned.results],
        "certificate": None if cert_path is None else cert_path.name,
        "floor": {name: run.to_json() for name, run in runs.items()},
        "animation": None if animation is None else animation.name,
    }


def final_table(report: dict[str, Any]) -> list[str]:
    """The demo's last lines: the certificate, the floor with and without the shield."""
    shielded, unshielded = report["floor"]["shielded"], report["floor"]["unshielded"]
    rows = [
        ("", "shielded", "unshielded"),
        ("robots x steps", f"{shielded['robots']} x {shielded['steps']:,}", ""),
        (
            "collisions (env-counted pairs)",
            f"{shielded['collisions']:,}",
            f"{unshielded['collisions']:,}",
        ),
        ("unsafe steps", f"{shielded['unsafe_steps']:,}", f"{unshielded['unsafe_steps']:,}"),
        ("goals reached", f"{shielded['goals_reached']:,}", f"{unshielded['goals_reached']:,}"),
        (
            "  per robot per 1,000 steps",
            f"{shielded['goals_per_robot_per_1000_steps']:.2f}",
            f"{unshielded['goals_per_robot_per_1000_steps']:.2f}",
        ),
        ("robot-steps held to stay", f"{shielded['held_to_stay_share']:.2%}", "0.00%"),
    ]
    lines = [f"{a:<34}{b:>16}{c:>14}" for a, b, c in rows]
    for check in report["compositional"]:
        verdict = (
            "CERTIFIED (1), (2) for every K"
            if check["certified_every_k"]
            else (
                f"NOT certified ({check['constraint1_violations']:,} violations, "
                f"{check['constraint2_empty_views']:,} empty views)"
            )
        )
        lines.append(f"{'map ' + check['map']:<34}{verdict}")
    sh = report["shield"]
    lines += [
        f"{'shield':<34}{'x'.join(map(str, sh['hidden']))} MLP, {sh['exceptions']:,} exception views",
        f"{'verdict':<34}{report['verdict']}",
        f"{'certificate':<34}{report['certificate'] or 'none (not certified)'}",
        f"{'animation':<34}{report['animation'] or 'none'}",
    ]
    if "seconds" in report:
        lines.append(f"{'took':<34}{report['seconds']['total']:.0f} s")
    return lines


def _report_text(report: dict[str, Any], lines: list[str]) -> str:
    return (
        "# shieldkit demo --fleet\n\n"
        "A local-view shield shared by every robot, learned from random interaction, certified "
        "for every number of robots by the compositional check, and a warehouse floor under it "
        "(numbers in fleet-report.json).\n\n```\n" + "\n".join(lines) + "\n```\n"
    )


def fleet_config_from_args(args: argparse.Namespace) -> FleetDemoConfig:
    """The demo's config from ``shieldkit demo --fleet`` flags (each one checked)."""
    overrides: dict[str, Any] = {}
    for flag, name in (
        ("floor", "floor"),
        ("robots", "robots"),
        ("floor_steps", "steps"),
        ("seed", "seed"),
    ):
        value = getattr(args, flag, None)
        if value is not None:
            overrides[name] = value
    return FleetDemoConfig(**overrides)


def run_fleet_demo_command(args: argparse.Namespace) -> int:
    """CLI handler of ``shieldkit demo --fleet``."""
    config = fleet_config_from_args(args)
    result = run_fleet_demo(config, Path(args.out), lambda text: print(text, flush=True))
    print("")
    print("\n".join(result.lines))
    return 0 if result.certified else 1
