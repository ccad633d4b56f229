"""``shieldkit demo --fleet``: a local shield learned, certified for every K, a floor of robots
under it without a collision, an animation and a report; the same seed, the same output."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from shieldkit.cli import main
from shieldkit.envs.fleet import transition_tables
from shieldkit.envs.maps import distance_field, load_map
from shieldkit.fleet_demo import (
    ANIMATION_FILE,
    REPORT_JSON,
    REPORT_TEXT,
    SHIELD_FILE,
    FleetDemoConfig,
    greedy_actions,
    run_fleet_demo,
)
from shieldkit.local_learning import LocalLearnConfig
from tests.helpers import one_line_error

AISLES = """type octile
height 5
width 9
map
.........
.@@.@.@@.
.........
.@@.@.@@.
.........
"""
"""A floor of shelves between one-cell aisles: windows of few free cells, a check of seconds."""


def tiny_config(floor: Path) -> FleetDemoConfig:
    """6 robots on the aisle floor, a 16-unit network, little interaction."""
    return FleetDemoConfig(
        floor=str(floor),
        robots=6,
        steps=60,
        train_map=str(floor),
        train_agents=3,
        fleet_steps=400,
        isr_steps=400,
        learn=LocalLearnConfig(
            hidden=(16,), train_steps=40, retrain_steps=20, rounds=1, batch_size=128
        ),
        frames=12,
    )


@pytest.fixture(scope="module")
def tiny_floor(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("floor") / "aisles.map"
    path.write_text(AISLES)
    return path


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory: pytest.TempPathFactory, tiny_floor: Path) -> Path:
    out = tmp_path_factory.mktemp("fleet") / "demo"
    run_fleet_demo(tiny_config(tiny_floor), out, say=lambda _text: None)
    return out


def test_the_tiny_fleet_demo_is_certified_for_every_k_and_its_floor_never_collides(
    tiny_demo: Path,
) -> None:
    report = json.loads((tiny_demo / REPORT_JSON).read_text())
    assert report["verdict"] == "certified"
    assert all(c["certified_every_k"] for c in report["compositional"])
    shielded = report["floor"]["shielded"]
    assert shielded["robots"] == 6 and shielded["steps"] == 60
    assert shielded["collisions"] == 0 and shielded["unsafe_steps"] == 0
    # The same greedy policy without the shield collides on this crowded floor.
    assert report["floor"]["unshielded"]["collisions"] > 0
    assert "CERTIFIED" in (tiny_demo / REPORT_TEXT).read_text()


def test_the_animation_is_a_gif_with_one_frame_per_drawn_step(tiny_demo: Path) -> None:
    with Image.open(tiny_demo / ANIMATION_FILE) as gif:
        assert gif.format == "GIF"
        assert gif.n_frames == 12
        assert gif.size[0] > gif.size[1] > 0  # the floor is wider than it is high
        gif.seek(gif.n_frames - 1)
        colours = {tuple(c) for c in np.asarray(gif.convert("RGB")).reshape(-1, 3).tolist()}
        assert len(colours) > 2  # shelves, floor, robots at least


def test_the_fleet_demos_certificate_rechecks_from_the_command_line(
    tiny_demo: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shield = tiny_demo / SHIELD_FILE
    cert = tiny_demo / "fleet-shield.certificate.json"
    assert json.loads(cert.read_text())["scope"] == "any K on this map"
    assert main(["verify", str(shield), "--certificate", str(cert)]) == 0
    assert "re-checked" in capsys.readouterr().out


@pytest.mark.slow  # 12 s: a second full tiny demo
def test_the_same_seed_gives_the_same_shield_animation_and_report(
    tiny_demo: Path, tiny_floor: Path, tmp_path: Path
) -> None:
    again = tmp_path / "again"
    run_fleet_demo(tiny_config(tiny_floor), again, say=lambda _text: None)
    for name in (SHIELD_FILE, ANIMATION_FILE):
        assert (again / name).read_bytes() == (tiny_demo / name).read_bytes(), name
    first, second = (json.loads((d / REPORT_JSON).read_text()) for d in (tiny_demo, again))
    first.pop("seconds"), second.pop("seconds")
    assert first == second


def test_distances_are_shortest_paths_around_the_shelves() -> None:
    grid = load_map("warehouse-3-2-2-1-1")
    target, _ = transition_tables(grid.walls)
    w = grid.width
    goal = 0 * w + 10  # the top aisle, above the first shelf's left end
    dist = distance_field(target, goal)
    assert dist[goal] == 0 and dist[0 * w + 12] == 2
    # Straight below it, past the shelf in row 1: around the shelf's end, 4 moves.
    assert grid.walls[1, 10] and dist[2 * w + 10] == 4
    walls = grid.walls.ravel()
    assert (dist[walls] == grid.walls.size).all()  # shelves are never reached
    # Every free cell's distance is one more than its best neighbour's.
    free = np.flatnonzero(~walls)
    nb = dist[target[free, 1:]].min(axis=1)
    assert ((dist[free] == nb + 1) | (free == goal)).all()


def test_the_greedy_robot_takes_the_nearest_allowed_action_and_never_a_blocked_one() -> None:
    rng = np.random.default_rng(0)
    allowed = np.array([[True, True, False, True, True], [True, False, False, False, False]])
    next_dist = np.array([[5, 4, 3, 6, 6], [5, 4, 4, 4, 4]])
    for _ in range(20):
        acts = greedy_actions(allowed, next_dist, rng, epsilon=0.0)
        assert acts.tolist() == [1, 0]
    explored = {int(greedy_actions(allowed, next_dist, rng, 1.0)[0]) for _ in range(200)}
    assert explored == {0, 1, 3, 4}


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--robots", "5"], "--robots is an option of shieldkit demo --fleet"),
        (["--fleet", "--steps", "10"], "--floor-steps"),
        (["--fleet", "--floor", "no-such-map"], "unknown map"),
        (["--fleet", "--robots", "0"], "robots must be at least 1"),
        (["--fleet", "--floor-steps", "0"], "steps must be at least 1"),
        (["--fleet", "--seed", "-1"], "seed must be at least 0"),
        (["--fleet", "--floor", "warehouse-3-2-2-1-1", "--robots", "500"], "free cells"),
    ],
)
def test_a_bad_fleet_demo_flag_is_one_line_and_exit_two_before_anything_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    out = tmp_path / "out"
    assert main(["demo", "--out", str(out), *argv]) == 2
    assert message in one_line_error(capsys)
    assert not out.exists()


def test_a_fleet_demo_out_that_is_a_file_is_exit_two_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "file"
    out.write_text("keep me\n")
    assert main(["demo", "--fleet", "--out", str(out), "--floor", "warehouse-3-2-2-1-1"]) == 2
    assert str(out) in one_line_error(capsys)
    assert out.read_text() == "keep me\n"


@pytest.mark.slow
def test_the_fleet_demo_certifies_its_shield_and_runs_100_robots_without_a_collision(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "fleet"
    assert main(["demo", "--fleet", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "verdict" in text and "certified" in text
    report = json.loads((out / REPORT_JSON).read_text())
    shielded = report["floor"]["shielded"]
    assert (shielded["robots"], shielded["steps"]) == (100, 3000)
    assert shielded["collisions"] == 0 and shielded["goals_reached"] > 0
    assert report["compositional"][0]["map"] == "warehouse-10-20-10-2-1"
    with Image.open(out / ANIMATION_FILE) as gif:
        assert gif.n_frames == FleetDemoConfig().frames
    cert = out / "fleet-shield.certificate.json"
    assert main(["verify", str(out / SHIELD_FILE), "--certificate", str(cert)]) == 0
