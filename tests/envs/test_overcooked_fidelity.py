"""Replay trajectories recorded with the reference ``overcooked-ai`` through our env.

The fixtures come from ``tools/gen_overcooked_fixtures.py`` (run in a throw-away venv with the
reference installed); they hold the reference's state, rewards, collision flag and both
players' lossless encodings after every one of 500 steps, for 24 trajectories per layout.
``<layout>.npz`` were recorded with ``overcooked-ai==1.1.0`` (interact-to-cook dynamics,
replayed with ``auto_cook=False``); ``<layout>_auto_cook.npz`` with the reference's
development version and ``old_dynamics=True`` (cooking starts at three ingredients, replayed
with the default ``auto_cook=True``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shieldkit.envs import make
from shieldkit.envs.overcooked import OvercookedVecEnv, overcooked_unsafe

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures" / "overcooked"
LAYOUTS = ("cramped_room", "coordination_ring", "tomato_room")
CASES = [(layout, auto) for auto in (False, True) for layout in LAYOUTS]
"""``tomato_room`` is a layout file of the fixtures (two pots, tomatoes, two orders, a bonus
order, cook time 12, delivery reward 15, custom reward shaping): it checks that reference
``.layout`` files load with the reference's meaning."""


def layout_arg(name: str) -> str:
    path = FIXTURES / f"{name}.layout"
    return str(path) if path.exists() else name


def load(name: str) -> dict[str, np.ndarray]:
    with np.load(FIXTURES / f"{name}.npz") as data:
        return {k: data[k].astype(np.int64) for k in data.files}


def order(env: OvercookedVecEnv, tile: str, positions: np.ndarray) -> np.ndarray:
    """Index into the fixture's object list for each of our pots / counters."""
    ours = env.layout.cells_of(tile)
    theirs = positions[:, 0] * env.layout.height + positions[:, 1]
    assert sorted(ours) == sorted(theirs)
    return np.array([int(np.flatnonzero(theirs == c)[0]) for c in ours])


@pytest.fixture(
    scope="module", params=CASES, ids=[f"{lay}-{'auto' if a else 'interact'}" for lay, a in CASES]
)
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
        "obs0": obs0,
        "pots": pots,
        "counters": counters,
        "states": states,
        "before": np.stack(before, 1),
        **{k: np.stack(v, 1) for k, v in got.items()},
    }


def test_fixtures_cover_deliveries_cooking_counters_and_collisions(replay: dict) -> None:
    fx = replay["fx"]
    n, steps = fx["actions"].shape[:2]
    assert n >= 20 and steps == 500
    assert (fx["sparse"] > 0).sum() >= 50, "scripted segments must deliver soups"
    assert len(np.unique(fx["shaped"])) >= 3, "placement, dish and soup pickup rewards"
    assert fx["collision"].sum() >= 100
    assert (fx["counters"] != 0).any(), "items parked on counters"
    env = replay["env"]
    ready = fx["pot_ticks"] >= env._tab.cook_time[fx["pot_onions"] + 4 * fx["pot_tomatoes"]]
    assert ((fx["pot_ticks"] >= 0) & ready).any(), "soups cooked to ready"
    paying = {4 + o + 4 * t for o, t in env.layout.orders}
    soups = np.unique(fx["held"][fx["held"] >= 4])
    if not replay["auto"] or env.layout.name.endswith(".layout"):
        assert set(soups) - paying, "soups that match no order"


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
