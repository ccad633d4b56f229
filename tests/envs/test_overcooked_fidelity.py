"""Replay trajectories recorded with the reference ``overcooked-ai`` through our env.

The fixtures come from ``tools/gen_overcooked_fixtures.py`` (run in a throw-away venv with the
reference installed); they hold the reference's state, rewards, collision flag and both
players' lossless encodings after every step, for many trajectories per layout:

- ``<layout>.npz`` (24 x 500 steps, observations at every step) were recorded with
  ``overcooked-ai==1.1.0`` (interact-to-cook dynamics, replayed with ``auto_cook=False``);
  ``<layout>_auto_cook.npz`` with the reference's development version and
  ``old_dynamics=True`` (cooking starts at three ingredients, replayed with the default
  ``auto_cook=True``), for cramped_room, coordination_ring and the layout file tomato_room;
- ``reference/<layout>.npz`` (``--reference-layouts``): every layout file
  ``overcooked-ai==1.1.0`` ships that two chefs can play (43, the built-in layouts), 12 x 500
  steps with ``overcooked-ai==1.1.0``, observations in the first 20 steps and every 10th,
  with segments that cook and serve soups other than three onions (each recipe's own cook
  time and value); ``reference/<layout>_auto_cook.npz``: the 7 of them whose orders all have
  three ingredients and whose cook times or values are not the default 20, recorded with the
  development version's old dynamics. The two reference layouts with another number of chefs
  are refused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shieldkit.envs import describe_envs, make
from shieldkit.envs.overcooked import OvercookedVecEnv, overcooked_unsafe
from shieldkit.envs.overcooked_layout import (
    BUILTIN_LAYOUTS,
    SERVING,
    UNSUPPORTED_REFERENCE_LAYOUTS,
    load_overcooked_layout,
)

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures" / "overcooked"
LAYOUTS = ("cramped_room", "coordination_ring", "tomato_room")
REFERENCE = tuple(
    sorted(p.stem for p in (FIXTURES / "reference").glob("*.npz") if "_auto" not in p.stem)
)
"""Layouts of the ``reference/`` fixtures (every built-in layout)."""
REFERENCE_AUTO = tuple(
    sorted(p.stem[: -len("_auto_cook")] for p in (FIXTURES / "reference").glob("*_auto_cook.npz"))
)
"""Reference layouts also recorded with the old dynamics (their own cook times and values)."""
CASES = (
    [(layout, auto) for auto in (False, True) for layout in LAYOUTS]
    + [(f"reference/{layout}", False) for layout in REFERENCE]
    + [(f"reference/{layout}", True) for layout in REFERENCE_AUTO]
)
"""``tomato_room`` is a layout file of the fixtures (two pots, tomatoes, two orders, a bonus
order, cook time 12, delivery reward 15, custom reward shaping): it checks that reference
``.layout`` files load with the reference's meaning."""
INTERACT = 5
THREE_ONIONS = 4 + 3


def layout_arg(name: str) -> str:
    name = name.removeprefix("reference/")
    path = FIXTURES / f"{name}.layout"
    return str(path) if path.exists() else name


def load(name: str) -> dict[str, np.ndarray]:
    with np.load(FIXTURES / f"{name}.npz") as data:
        return {
            k: data[k].astype(np.float64 if data[k].dtype.kind == "f" else np.int64)
            for k in data.files
        }


def case_id(case: tuple[str, bool]) -> str:
    layout, auto = case
    if layout.startswith("reference/"):
        return layout.removeprefix("reference/") + ("-auto" if auto else "")
    return f"{layout}-{'auto' if auto else 'interact'}"


def order(env: OvercookedVecEnv, tile: str, positions: np.ndarray) -> np.ndarray:
    """Index into the fixture's object list for each of our pots / counters."""
    ours = env.layout.cells_of(tile)
    theirs = positions[:, 0] * env.layout.height + positions[:, 1]
    assert sorted(ours) == sorted(theirs)
    return np.array([int(np.flatnonzero(theirs == c)[0]) for c in ours])


def ready_pots(env: OvercookedVecEnv, fx: dict[str, np.ndarray]) -> np.ndarray:
    """bool ``[N, T, P]``: pots holding a soup cooked for its recipe's time."""
    times = np.array(env.layout.recipe_times)[fx["pot_onions"] + 4 * fx["pot_tomatoes"]]
    return (fx["pot_ticks"] >= 0) & (fx["pot_ticks"] >= times)


def served_soups(env: OvercookedVecEnv, fx: dict[str, np.ndarray]) -> tuple[set, set]:
    """Object codes of the soups served at a window in the fixture: ``(paid, unpaid)``."""
    lay = env.layout
    pos, held = fx["positions"][:, :-1], fx["held"]
    dxy = np.array([[0, -1], [0, 1], [1, 0], [-1, 0]])[fx["orientations"][:, :-1]]
    tx = np.clip(pos[..., 0] + dxy[..., 0], 0, lay.width - 1)
    ty = np.clip(pos[..., 1] + dxy[..., 1], 0, lay.height - 1)
    serve = (
        (lay.terrain_codes[tx * lay.height + ty] == SERVING)
        & (fx["actions"][:, 1:] == INTERACT)
        & (held[:, :-1] >= 4)
        & (held[:, 1:] == 0)
    )
    paid = serve & (fx["sparse"][:, 1:] != 0)
    return set(held[:, :-1][paid].tolist()), set(held[:, :-1][serve & ~paid].tolist())


def connected(env: OvercookedVecEnv) -> bool:
    """Whether floor joins the two chefs' start cells (so that they can collide)."""
    floor = {(int(x), int(y)) for x, y in env.layout.floor_cells}
    start, goal = env.layout.start_positions
    seen, todo = {start}, [start]
    while todo:
        x, y = todo.pop()
        for nxt in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if nxt in floor and nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return goal in seen


@pytest.fixture(scope="module", params=CASES, ids=[case_id(c) for c in CASES])
def replay(request: pytest.FixtureRequest) -> dict[str, object]:
    """Replay every fixture trajectory of one layout (all of them in one batch)."""
    layout, auto = request.param
    fx = load(layout + ("_auto_cook" if auto else ""))
    n, steps = fx["actions"].shape[:2]
    env = make(
        "overcooked",
        layout=layout_arg(layout),
        num_envs=n,
        seed=0,
        auto_cook=auto,
        horizon=steps,
    )
    assert isinstance(env, OvercookedVecEnv)
    pots = order(env, "P", fx["pot_positions"])
    counters = order(env, "X", fx["counter_positions"])
    obs0, _ = env.reset()
    got: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "sparse", "shaped", "unsafe")}
    states = []
    before = []
    for t in range(steps):
        before.append(env.get_states().positions)
        obs, reward, terminated, truncated, info = env.step(fx["actions"][:, t])
        assert not terminated.any()
        assert truncated.all() == (t == steps - 1)
        if t == steps - 1:
            assert np.array_equal(obs, obs0), "auto-reset to the start state"
        got["obs"].append(info["final_obs"])
        got["sparse"].append(info["sparse_reward_by_agent"])
        got["shaped"].append(info["shaped_reward_by_agent"])
        got["unsafe"].append(info["unsafe"])
        np.testing.assert_allclose(
            reward, info["sparse_reward"] + info["shaped_reward"], rtol=0, atol=0
        )
        if t < steps - 1:
            states.append(env.get_states())
    return {
        "fx": fx,
        "env": env,
        "auto": auto,
        "reference": layout.startswith("reference/"),
        "obs0": obs0,
        "pots": pots,
        "counters": counters,
        "states": states,
        "before": np.stack(before, 1),
        **{k: np.stack(v, 1) for k, v in got.items()},
    }


def test_fixtures_cover_deliveries_cooking_counters_and_collisions(replay: dict) -> None:
    """The first three layouts: many deliveries, every shaped reward, collisions, counters,
    soups that match no order. Every reference layout: cooking to each recipe's time,
    counters, collisions wherever the chefs can meet, and a paid soup other than three onions
    where an order asks for one (else such a soup served for 0)."""
    fx, env = replay["fx"], replay["env"]
    lay = env.layout
    n, steps = fx["actions"].shape[:2]
    assert steps == 500
    assert ready_pots(env, fx).any(), "soups cooked to their recipe's time"
    assert (fx["counters"] != 0).any(), "items parked on counters"
    paid, unpaid = served_soups(env, fx)
    if not replay["reference"]:
        assert n >= 20
        assert (fx["sparse"] > 0).sum() >= 50, "scripted segments must deliver soups"
        assert len(np.unique(fx["shaped"])) >= 3, "placement, dish and soup pickup rewards"
        assert fx["collision"].sum() >= 100
        paying = {4 + o + 4 * t for o, t in lay.orders}
        soups = np.unique(fx["held"][fx["held"] >= 4])
        if not replay["auto"] or lay.name.endswith(".layout"):
            assert set(soups) - paying, "soups that match no order"
        return
    assert n >= 12
    assert (fx["collision"].sum() > 0) == connected(env), "collisions wherever chefs can meet"
    assert paid, "paid deliveries"
    has_onion, has_tomato = lay.cells_of("O").size > 0, lay.cells_of("T").size > 0
    makeable = {
        4 + o + 4 * t for o, t in lay.orders if (has_onion or not o) and (has_tomato or not t)
    }
    if makeable - {THREE_ONIONS}:
        assert paid - {THREE_ONIONS}, "a paid soup other than three onions"
    elif not replay["auto"]:  # (the old dynamics cook three ingredients only)
        assert unpaid - {THREE_ONIONS}, "a soup other than three onions, served for 0"
    assert paid <= makeable


def test_every_builtin_layout_has_a_reference_fixture() -> None:
    assert REFERENCE == tuple(sorted(BUILTIN_LAYOUTS)) and len(REFERENCE) == 43
    assert len(REFERENCE_AUTO) == 7 and set(REFERENCE_AUTO) <= set(REFERENCE)
    for name in REFERENCE_AUTO:
        assert load_overcooked_layout(name).auto_cook_ok


def test_shieldkit_envs_lists_every_layout_and_names_what_the_refused_ones_need() -> None:
    table = describe_envs()
    for name in BUILTIN_LAYOUTS:
        assert f"overcooked  {name} " in table
    for name, why in UNSUPPORTED_REFERENCE_LAYOUTS.items():
        assert name in table and why in table
        with pytest.raises(ValueError, match=f"'{name}' is not supported: it has [14] chefs?;"):
            load_overcooked_layout(name)


def test_start_observation_matches_reference(replay: dict) -> None:
    fx = replay["fx"]
    expected = fx["obs0"].reshape(2, -1)
    assert np.array_equal(replay["obs0"], np.broadcast_to(expected, replay["obs0"].shape))


def test_replayed_states_match_reference_at_every_step(replay: dict) -> None:
    fx = replay["fx"]
    for t, st in enumerate(replay["states"]):
        np.testing.assert_array_equal(st.positions, fx["positions"][:, t], err_msg=f"t={t}")
        np.testing.assert_array_equal(st.orientations, fx["orientations"][:, t], err_msg=f"t={t}")
        np.testing.assert_array_equal(st.held, fx["held"][:, t], err_msg=f"t={t}")
        pots = replay["pots"]
        np.testing.assert_array_equal(st.pot_onions, fx["pot_onions"][:, t][:, pots])
        np.testing.assert_array_equal(st.pot_tomatoes, fx["pot_tomatoes"][:, t][:, pots])
        np.testing.assert_array_equal(st.pot_ticks, fx["pot_ticks"][:, t][:, pots])
        np.testing.assert_array_equal(st.counters, fx["counters"][:, t][:, replay["counters"]])
        np.testing.assert_array_equal(st.timestep, fx["timestep"][:, t])


def test_replayed_rewards_and_collisions_match_reference(replay: dict) -> None:
    fx = replay["fx"]
    np.testing.assert_array_equal(replay["sparse"], fx["sparse"])
    np.testing.assert_array_equal(replay["shaped"], fx["shaped"])
    np.testing.assert_array_equal(replay["unsafe"], fx["collision"].astype(bool))


def test_unsafe_predicate_on_recorded_batches_matches_reference(replay: dict) -> None:
    fx = replay["fx"]
    flags = overcooked_unsafe(replay["env"].layout, replay["before"], None, fx["actions"])
    np.testing.assert_array_equal(flags, fx["collision"].astype(bool))


def test_replayed_observations_match_reference_lossless_encoding(replay: dict) -> None:
    fx = replay["fx"]
    steps = fx["obs_steps"]
    n = fx["actions"].shape[0]
    expected = fx["obs"].reshape(n, len(steps), 2, -1)
    np.testing.assert_array_equal(replay["obs"][:, steps], expected)
