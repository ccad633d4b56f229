"""Generate Overcooked fidelity fixtures with the reference package ``overcooked-ai==1.1.0``.

Runs ONLY in a throw-away virtual environment outside the repository, for example::

    python3 -m venv /tmp/ocref
    /tmp/ocref/bin/pip install overcooked-ai==1.1.0 scipy "numpy<2"
    /tmp/ocref/bin/python tools/gen_overcooked_fixtures.py --out tests/fixtures/overcooked

It imports nothing but ``overcooked_ai_py`` and numpy; shieldkit never imports it.
``--old-dynamics`` (cooking starts automatically at three ingredients, shieldkit's default
``auto_cook=True``) needs the reference's development version, which 1.1.0 lacks: put the
``src`` folder of a checkout of github.com/HumanCompatibleAI/overcooked_ai on ``PYTHONPATH``
(its ``overcooked_ai_py/__init__.py`` only registers a gymnasium env and may be emptied). For each
layout it plays ``--trajectories`` episodes of ``--steps`` joint actions from the standard
start state with ``OvercookedGridworld.get_state_transition`` (interact-to-cook dynamics) and
writes one compressed ``.npz`` per layout. Actions come from segments of these kinds, so that
chefs pick up, cook, plate, deliver, use counters and bump into each other:

- ``scripted``: a noisy greedy chef (fetch onions, fill and start the pot, fetch a dish, plate,
  serve) walking shortest paths;
- ``counter``: the same chef, but it parks items on counters and picks them up again, and
  starts pots with fewer than three onions (soups that match no order pay 0);
- ``random``: uniform actions;
- ``bump``: both chefs walk towards each other (collisions, swaps, following);
- ``recipe`` (with ``--recipes`` or ``--reference-layouts`` only, so that the first fixtures
  stay reproducible): both chefs cook one soup of the layout's orders, chosen per segment
  (when three onions is the only order, also soups that pay 0), start it with empty hands,
  plate and serve it, handing items over through counters both reach where one chef cannot
  reach everything.

``--reference-layouts`` records every ``.layout`` file the installed package ships (those
without exactly two chefs are skipped: shieldkit refuses them) into
``tests/fixtures/overcooked/reference/``::

    /tmp/ocref/bin/python tools/gen_overcooked_fixtures.py --reference-layouts
    PYTHONPATH=<dev checkout>/src /tmp/ocref/bin/python tools/gen_overcooked_fixtures.py \
        --reference-layouts --old-dynamics --layouts forced_coordination_tomato \
        marshmallow_experiment marshmallow_experiment_coordination simple_o simple_o_t \
        simple_tomato tutorial_0

(the second: the layouts whose orders all have three ingredients, which the old dynamics
require, and whose cook times or values are not the default 20).

Rewards are stored as integers where they are whole numbers, else float32 (tutorial_3's bonus
order pays ``inf``). Object codes in the fixtures (independent of shieldkit's internals): 0
nothing, 1 onion, 2 tomato, 3 dish, 4 + onions + 4 * tomatoes a soup. Positions are reference ``(x, y)``.
Per step t (the state after joint action t): ``positions [N, T, 2, 2]``, ``orientations
[N, T, 2]`` (0 north, 1 south, 2 east, 3 west), ``held [N, T, 2]``, ``pot_onions``,
``pot_tomatoes``, ``pot_ticks [N, T, P]`` (cooking tick, -1 idle) in the order of
``pot_positions``, ``counters [N, T, C]`` in the order of ``counter_positions``, ``sparse`` and
``shaped [N, T, 2]`` per player, ``collision [N, T]`` (the reference's transition-collision test
on the wall-blocked intended positions), ``timestep [N, T]``, and the two players'
``lossless_state_encoding`` (horizon = steps) as ``obs [N, T_obs, 2, W, H, 26]`` at the steps
``obs_steps [T_obs]``, plus ``obs0 [2, W, H, 26]`` of the start state.
"""

from __future__ import annotations

import argparse
import ast
import collections
import itertools
from pathlib import Path

import numpy as np
from overcooked_ai_py.mdp.actions import Action, Direction
from overcooked_ai_py.mdp.overcooked_mdp import OvercookedGridworld

DIRS = [Direction.NORTH, Direction.SOUTH, Direction.EAST, Direction.WEST]
STAY, INTERACT = 4, 5


def object_code(obj: object) -> int:
    """Fixture code of a reference object (None, onion, tomato, dish, soup)."""
    if obj is None:
        return 0
    name = obj.name  # type: ignore[attr-defined]
    if name == "onion":
        return 1
    if name == "tomato":
        return 2
    if name == "dish":
        return 3
    ing = obj.ingredients  # type: ignore[attr-defined]
    return 4 + ing.count("onion") + 4 * ing.count("tomato")


class Planner:
    """Shortest paths on the floor cells of one layout."""

    def __init__(self, mdp: OvercookedGridworld) -> None:
        self.mdp = mdp
        self.floor = set(mdp.get_valid_player_positions())
        self.dist: dict[tuple[int, int], dict[tuple[int, int], int]] = {}
        for src in self.floor:
            d = {src: 0}
            queue = collections.deque([src])
            while queue:
                cur = queue.popleft()
                for dx, dy in DIRS:
                    nxt = (cur[0] + dx, cur[1] + dy)
                    if nxt in self.floor and nxt not in d:
                        d[nxt] = d[cur] + 1
                        queue.append(nxt)
            self.dist[src] = d

    def act_towards(self, pos: tuple, orient: tuple, tiles: list) -> int:
        """Action index that walks to a cell next to one of ``tiles``, faces it, interacts."""
        best = None
        for tile in tiles:
            for k, (dx, dy) in enumerate(DIRS):
                spot = (tile[0] - dx, tile[1] - dy)
                if spot in self.dist[pos]:
                    cand = (self.dist[pos][spot], spot, k)
                    if best is None or cand[0] < best[0]:
                        best = cand
        if best is None:
            return STAY
        steps, spot, k = best
        if steps == 0:
            return INTERACT if orient == DIRS[k] else k
        return self.step_to(pos, spot)

    def step_to(self, pos: tuple, goal: tuple) -> int:
        """Move index of a shortest-path step from ``pos`` towards floor cell ``goal``."""
        here = self.dist[goal].get(pos, 10**9)
        for k, (dx, dy) in enumerate(DIRS):
            nxt = (pos[0] + dx, pos[1] + dy)
            if nxt in self.floor and self.dist[goal].get(nxt, 10**9) < here:
                return k
        return STAY


def pot_summary(mdp: OvercookedGridworld, state: object) -> dict[str, list]:
    """Pot positions by status: idle_partial, idle_full, cooking, ready, empty."""
    out: dict[str, list] = collections.defaultdict(list)
    for pos in mdp.get_pot_locations():
        if not state.has_object(pos):  # type: ignore[attr-defined]
            out["empty"].append(pos)
            continue
        soup = state.get_object(pos)  # type: ignore[attr-defined]
        if soup.is_ready:
            out["ready"].append(pos)
        elif soup.is_cooking:
            out["cooking"].append(pos)
        elif len(soup.ingredients) >= 3:
            out["idle_full"].append(pos)
        else:
            out["idle_partial"].append(pos)
    return out


def chef_action(
    mdp: OvercookedGridworld,
    plan: Planner,
    state: object,
    i: int,
    rng: np.random.Generator,
    use_counters: bool,
) -> int:
    """A greedy chef's action for player ``i`` (see the module docstring)."""
    player = state.players[i]  # type: ignore[attr-defined]
    other = state.players[1 - i]  # type: ignore[attr-defined]
    pos, orient = player.position, player.orientation
    held = player.held_object.name if player.held_object is not None else None
    pots = pot_summary(mdp, state)
    counters_free = [p for p in mdp.get_counter_locations() if not state.has_object(p)]  # type: ignore[attr-defined]
    counters_full = [p for p in mdp.get_counter_locations() if state.has_object(p)]  # type: ignore[attr-defined]
    if use_counters and held is not None and counters_free and rng.random() < 0.08:
        return plan.act_towards(pos, orient, counters_free)
    if held == "soup":
        return plan.act_towards(pos, orient, mdp.get_serving_locations())
    if held == "dish":
        target = pots["ready"] or pots["cooking"] or pots["idle_full"] or pots["idle_partial"]
        return plan.act_towards(pos, orient, target or mdp.get_pot_locations())
    if held in ("onion", "tomato"):
        target = pots["idle_partial"] + pots["empty"]
        if target:
            return plan.act_towards(pos, orient, target)
        return plan.act_towards(pos, orient, counters_free or mdp.get_pot_locations())
    # Empty hands.
    if use_counters and counters_full and rng.random() < 0.5:
        return plan.act_towards(pos, orient, counters_full)
    if pots["idle_full"]:
        return plan.act_towards(pos, orient, pots["idle_full"])
    if use_counters and pots["idle_partial"] and rng.random() < 0.05:
        return plan.act_towards(pos, orient, pots["idle_partial"])
    tomato = mdp.get_tomato_dispenser_locations()
    other_busy = other.held_object is not None and other.held_object.name in ("dish", "soup")
    if (pots["ready"] or pots["cooking"]) and (not other_busy or rng.random() < 0.3):
        return plan.act_towards(pos, orient, mdp.get_dish_dispenser_locations())
    onion = mdp.get_onion_dispenser_locations()
    if tomato and (not onion or rng.random() < 0.2):
        return plan.act_towards(pos, orient, tomato)
    return plan.act_towards(pos, orient, onion)


def reachable(plan: Planner, pos: tuple, tiles: list) -> bool:
    """Whether a chef at ``pos`` can stand next to one of ``tiles``."""
    return any((t[0] - dx, t[1] - dy) in plan.dist[pos] for t in tiles for dx, dy in DIRS)


def pass_action(plan: Planner, state: object, i: int, held: bool, mdp: OvercookedGridworld) -> int:
    """Hand over through a counter both chefs reach: park the held item, or take one."""
    me = state.players[i].position  # type: ignore[attr-defined]
    them = state.players[1 - i].position  # type: ignore[attr-defined]
    shared = [
        c
        for c in mdp.get_counter_locations()
        if reachable(plan, me, [c]) and reachable(plan, them, [c])
    ]
    free = [c for c in shared if not state.has_object(c)]  # type: ignore[attr-defined]
    full = [c for c in shared if state.has_object(c)]  # type: ignore[attr-defined]
    orient = state.players[i].orientation  # type: ignore[attr-defined]
    if held and free:
        return plan.act_towards(me, orient, free)
    if not held and full:
        return plan.act_towards(me, orient, full)
    return STAY


def recipe_action(
    mdp: OvercookedGridworld, plan: Planner, state: object, i: int, target: tuple
) -> int:
    """A chef that cooks the soup ``target`` (sorted ingredient names) and serves it.

    It fills a pot whose ingredients are part of ``target``, starts it with empty hands when it
    holds exactly ``target``, plates and serves; what it cannot reach it hands over through a
    counter both chefs reach.
    """
    player = state.players[i]  # type: ignore[attr-defined]
    other = state.players[1 - i]  # type: ignore[attr-defined]
    pos, orient = player.position, player.orientation
    held = player.held_object.name if player.held_object is not None else None
    pots = pot_summary(mdp, state)
    want = collections.Counter(target)

    def contents(p: tuple) -> collections.Counter:
        return collections.Counter(state.get_object(p).ingredients)  # type: ignore[attr-defined]

    idle = pots["idle_partial"] + pots["idle_full"]
    complete = [p for p in idle if contents(p) == want]
    partial = [p for p in idle if not contents(p) - want and contents(p) != want]
    open_pots = partial + pots["empty"]

    def missing(p: tuple) -> collections.Counter:
        return want - contents(p) if p in idle else collections.Counter(want)

    def go(tiles: list) -> int | None:
        if not tiles or not reachable(plan, pos, tiles):
            return None
        return plan.act_towards(pos, orient, tiles)

    if held == "soup":
        a = go(mdp.get_serving_locations())
    elif held == "dish":
        a = go(pots["ready"] or pots["cooking"] or complete or pots["idle_full"])
    elif held in ("onion", "tomato"):
        a = go([p for p in open_pots if missing(p)[held] > 0])
    else:
        soups = [
            c
            for c in mdp.get_counter_locations()
            if state.has_object(c) and state.get_object(c).name == "soup"  # type: ignore[attr-defined]
        ]
        a = go(soups)  # a soup handed over comes first
        if a is None:
            a = go(complete)
        if a is None and (pots["ready"] or pots["cooking"]):
            other_busy = other.held_object is not None and other.held_object.name in (
                "dish",
                "soup",
            )
            if not other_busy:
                a = go(mdp.get_dish_dispenser_locations())
        if a is None:
            need: collections.Counter = collections.Counter()
            for p in open_pots:
                need |= missing(p)
            # Do not fetch what the partner already carries for the pot.
            if other.held_object is not None and need[other.held_object.name] > 0:
                need[other.held_object.name] -= 1
            for name in sorted(need, key=lambda n: -need[n]):
                if need[name] <= 0:
                    continue
                where = (
                    mdp.get_onion_dispenser_locations()
                    if name == "onion"
                    else mdp.get_tomato_dispenser_locations()
                )
                counters = [
                    c
                    for c in mdp.get_counter_locations()
                    if state.has_object(c) and state.get_object(c).name == name  # type: ignore[attr-defined]
                ]
                a = go(counters) if counters else None
                if a is None:
                    a = go(where)
                if a is not None:
                    break
    if a is None:
        return pass_action(plan, state, i, held is not None, mdp)
    return a


def bump_action(plan: Planner, state: object, i: int) -> int:
    """Walk towards the partner (produces collisions, swaps and following)."""
    me = state.players[i].position  # type: ignore[attr-defined]
    them = state.players[1 - i].position  # type: ignore[attr-defined]
    return plan.step_to(me, them) if me != them else STAY


def record(mdp: OvercookedGridworld, state: object, pots: list, counters: list) -> dict:
    """The fixture fields of one state."""
    players = state.players  # type: ignore[attr-defined]
    pot_on, pot_to, pot_tick = [], [], []
    for p in pots:
        if state.has_object(p):  # type: ignore[attr-defined]
            soup = state.get_object(p)  # type: ignore[attr-defined]
            pot_on.append(soup.ingredients.count("onion"))
            pot_to.append(soup.ingredients.count("tomato"))
            pot_tick.append(soup._cooking_tick)
        else:
            pot_on.append(0)
            pot_to.append(0)
            pot_tick.append(-1)
    return {
        "positions": [pl.position for pl in players],
        "orientations": [Direction.DIRECTION_TO_INDEX[pl.orientation] for pl in players],
        "held": [object_code(pl.held_object) for pl in players],
        "pot_onions": pot_on,
        "pot_tomatoes": pot_to,
        "pot_ticks": pot_tick,
        "counters": [
            object_code(state.get_object(c)) if state.has_object(c) else 0  # type: ignore[attr-defined]
            for c in counters
        ],
        "timestep": state.timestep,  # type: ignore[attr-defined]
    }


def recipe_targets(mdp: OvercookedGridworld, three_only: bool = False) -> list[tuple]:
    """Soups for ``recipe`` segments: the paying orders whose ingredients the layout
    dispenses and, when three onions is the only one, also every other recipe (paying 0);
    ``three_only`` (old dynamics: only three-ingredient soups cook) keeps 3-item soups."""
    have = {"onion"} if mdp.get_onion_dispenser_locations() else set()
    if mdp.get_tomato_dispenser_locations():
        have.add("tomato")
    orders = [tuple(r.ingredients) for r in mdp.get_standard_start_state().all_orders]
    usable = sorted(r for r in orders if set(r) <= have)
    if any(r != ("onion",) * 3 for r in usable):
        return usable
    every = [
        tuple(sorted(c))
        for n in (1, 2, 3)
        for c in itertools.combinations_with_replacement(sorted(have), n)
    ]
    extra = [r for r in every if r not in usable and (len(r) == 3 or not three_only)]
    return usable + extra


def play(
    mdp: OvercookedGridworld,
    steps: int,
    seed: int,
    obs_every: int,
    obs_first: int = 50,
    targets: list[tuple] | None = None,
) -> dict:
    """One episode of ``steps`` joint actions from the standard start state.

    ``targets``: soups for ``recipe`` segments (None: no such segments, the segment mix the
    first three layouts' fixtures were recorded with)."""
    rng = np.random.default_rng(seed)
    plan = Planner(mdp)
    pots = sorted(mdp.get_pot_locations())
    counters = sorted(mdp.get_counter_locations())
    state = mdp.get_standard_start_state()
    rows: list[dict] = []
    obs: list[np.ndarray] = []
    actions = np.zeros((steps, 2), np.int64)
    sparse = np.zeros((steps, 2), np.float64)
    shaped = np.zeros((steps, 2), np.int64)
    collision = np.zeros(steps, bool)
    kinds = ["scripted", "counter", "random", "bump"]
    weights = [0.5, 0.25, 0.15, 0.10]
    if targets:
        kinds.append("recipe")
        weights = [0.25, 0.15, 0.12, 0.08, 0.40]
    seg_left, kind, eps, target = 0, "scripted", 0.1, ()
    for t in range(steps):
        if seg_left == 0:
            kind = kinds[rng.choice(len(kinds), p=weights)]
            seg_left = (
                int(rng.integers(15, 90))
                if kind in ("scripted", "counter")
                else int(rng.integers(5, 30))
            )
            eps = float(rng.choice([0.0, 0.05, 0.15, 0.3]))
            if kind == "recipe" and targets:
                target = targets[int(rng.integers(len(targets)))]
                seg_left = int(rng.integers(60, 200))
                eps = float(rng.choice([0.0, 0.02, 0.05]))
        seg_left -= 1
        joint = []
        for i in range(2):
            stuck = t > 0 and collision[t - 1] and kind != "bump" and rng.random() < 0.5
            if kind == "random" or stuck or rng.random() < eps:
                a = int(rng.integers(6))
            elif kind == "bump":
                a = bump_action(plan, state, i)
            elif kind == "recipe":
                a = recipe_action(mdp, plan, state, i, target)
            else:
                a = chef_action(mdp, plan, state, i, rng, use_counters=kind == "counter")
            joint.append(a)
        actions[t] = joint
        joint_action = [Action.INDEX_TO_ACTION[a] for a in joint]
        old_pos = tuple(pl.position for pl in state.players)
        intended = tuple(
            mdp._move_if_direction(pl.position, pl.orientation, a)[0]
            for pl, a in zip(state.players, joint_action)
        )
        collision[t] = mdp.is_transition_collision(old_pos, intended)
        state, info = mdp.get_state_transition(state, joint_action)
        sparse[t] = info["sparse_reward_by_agent"]
        shaped[t] = info["shaped_reward_by_agent"]
        rows.append(record(mdp, state, pots, counters))
        if (t + 1) % obs_every == 0 or t < obs_first:
            obs.append(np.stack(mdp.lossless_state_encoding(state, horizon=steps)))
    obs_steps = [t for t in range(steps) if (t + 1) % obs_every == 0 or t < obs_first]
    out = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    out.update(
        actions=actions,
        sparse=sparse,
        shaped=shaped,
        collision=collision,
        obs=np.array(obs, np.uint8),
        obs_steps=np.array(obs_steps),
    )
    return out


def load_mdp(name: str, old_dynamics: bool) -> OvercookedGridworld:
    """A reference layout by name, or a ``.layout`` file (read with ``ast.literal_eval``)."""
    extra = {"old_dynamics": True} if old_dynamics else {}
    if not name.endswith(".layout"):
        return OvercookedGridworld.from_layout_name(name, **extra)
    params = {**ast.literal_eval(Path(name).read_text()), **extra}
    rows = [row.strip() for row in params.pop("grid").split("\n")]
    params["layout_name"] = Path(name).stem
    return OvercookedGridworld.from_grid(rows, params)


def reference_layouts() -> list[str]:
    """Names of every ``.layout`` file the installed reference package ships."""
    import overcooked_ai_py

    folder = Path(overcooked_ai_py.__file__).parent / "data" / "layouts"
    return sorted(p.stem for p in folder.glob("*.layout"))


def compact(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Smallest exact dtypes: int8 / int16 for integers (and integral rewards), float32 else."""
    out = {}
    for k, v in data.items():
        if v.dtype.kind == "f" and v.size and np.isfinite(v).all() and (v == np.round(v)).all():
            v = v.astype(np.int64)
        if v.dtype.kind == "i" and v.size and np.abs(v).max() < 127:
            v = v.astype(np.int8)
        elif v.dtype.kind == "i" and v.size and np.abs(v).max() < 32767:
            v = v.astype(np.int16)
        elif v.dtype.kind == "f":
            v = v.astype(np.float32)
        out[k] = v
    return out


def main() -> None:
    """Write ``<out>/<layout>.npz`` for every layout given."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument(
        "--layouts",
        nargs="+",
        default=None,
        help="reference layout names or .layout files (default: cramped_room, "
        "coordination_ring, tests/fixtures/overcooked/tomato_room.layout; with "
        "--reference-layouts: only these of the package's layouts)",
    )
    ap.add_argument(
        "--reference-layouts",
        action="store_true",
        help="every layout file the reference package ships, with recipe segments; defaults "
        "--out tests/fixtures/overcooked/reference --trajectories 12 --steps 500 "
        "--obs-every 10 --obs-first 20; layouts without exactly two chefs are skipped",
    )
    ap.add_argument(
        "--recipes", action="store_true", help="add recipe segments (soups other than ooo)"
    )
    ap.add_argument("--trajectories", type=int, default=None, help="default 24")
    ap.add_argument("--steps", type=int, default=None, help="default 500")
    ap.add_argument("--obs-every", type=int, default=None, help="default 1")
    ap.add_argument("--obs-first", type=int, default=None, help="default 50")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument(
        "--old-dynamics",
        action="store_true",
        help="cooking starts at three items (needs the reference's development version, "
        "which has OvercookedGridworld(old_dynamics=True)); writes <layout>_auto_cook.npz",
    )
    args = ap.parse_args()
    ref = args.reference_layouts
    defaults = (12, 500, 10, 20) if ref else (24, 500, 1, 50)
    for key, value in zip(("trajectories", "steps", "obs_every", "obs_first"), defaults):
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.out is None:
        args.out = Path("tests/fixtures/overcooked") / ("reference" if ref else "")
    first = ["cramped_room", "coordination_ring", "tests/fixtures/overcooked/tomato_room.layout"]
    layouts = args.layouts or first
    if ref:
        layouts = [n for n in reference_layouts() if args.layouts is None or n in args.layouts]
    args.out.mkdir(parents=True, exist_ok=True)
    for li, name in enumerate(layouts):
        try:
            mdp = load_mdp(name, args.old_dynamics)
        except AssertionError as exc:  # the old dynamics refuse orders of 1-2 items
            print(f"{name}: skipped ({exc})")
            continue
        name = Path(name).stem + ("_auto_cook" if args.old_dynamics else "")
        if mdp.num_players != 2:
            print(f"{name}: skipped ({mdp.num_players} chefs)")
            continue
        targets = recipe_targets(mdp, args.old_dynamics) if ref or args.recipes else None
        eps = [
            play(
                mdp,
                args.steps,
                args.seed + 1000 * li + n,
                args.obs_every,
                args.obs_first,
                targets,
            )
            for n in range(args.trajectories)
        ]
        data = {k: np.stack([e[k] for e in eps]) for k in eps[0] if k != "obs_steps"}
        data["obs_steps"] = eps[0]["obs_steps"]
        data["obs0"] = np.stack(
            mdp.lossless_state_encoding(mdp.get_standard_start_state(), horizon=args.steps)
        ).astype(np.uint8)
        data["pot_positions"] = np.array(sorted(mdp.get_pot_locations()))
        data["counter_positions"] = np.array(sorted(mdp.get_counter_locations()))
        data["start_positions"] = np.array(mdp.start_player_positions)
        out = compact(data)
        out["timestep"] = data["timestep"].astype(np.int16)
        path = args.out / f"{name}.npz"
        np.savez_compressed(path, **out)
        held = data["held"]
        served = (held[:, :-1] >= 4) & (held[:, 1:] == 0) & (data["sparse"][:, 1:] != 0)
        soups = sorted({int(c) for c in held[:, :-1][served]})
        print(
            f"{name}: {args.trajectories} x {args.steps} steps, paid deliveries "
            f"{int((data['sparse'] != 0).sum())} (soup codes {soups}), "
            f"soup pickups {int((data['shaped'] == 5).sum())}, "
            f"collisions {int(data['collision'].sum())}, -> {path} "
            f"({path.stat().st_size / 1e3:.0f} kB)"
        )


if __name__ == "__main__":
    main()
