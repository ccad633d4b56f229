"""The fleet step's outputs, byte for byte, against digests of the code before its speed-ups.

Each case steps a seeded fleet with seeded random actions and hashes everything a step returns
(observations, rewards, terminated, truncated, every info array) and the positions and goals
after it. ``GOLDEN`` was generated from the step at commit d74ebf1 (the branch point of the
fast paths) by ``benchmarks/fleet_ab.py --golden``, so a fast path that changes any output, a
dtype or a shape fails here. A change of the rules that is meant regenerates them from its own
commit (``--golden --rev COMMIT``) and says so.

Under ``collision="terminate"`` with ``obs="local"`` that old step raised on a colliding step
(its view builder refused two agents on one cell); its digests were made with the rows of
``final_obs`` whose step terminated on a collision zeroed, as ``case_digest`` does, and the
convention for those rows is tested in ``test_fleet.py``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from shieldkit.envs.fleet import FleetConfig, FleetVecEnv
from shieldkit.envs.maps import GridMap, load_map

STEPS = 16
HORIZON = 6
CASES = [
    (on_goal, collision, obs, b, k)
    for on_goal in ("freeze", "restart")
    for collision in ("block", "terminate")
    for obs in ("window", "local")
    for b in (1, 4)
    for k in (2, 100, 1000)
]
"""(on_goal, collision, obs, B, K): every combination the issue names."""


def case_grid(k: int) -> GridMap:
    """K = 2 on an open 4 x 4 floor (goals are reached, freeze episodes end), else the
    warehouse."""
    if k == 2:
        return GridMap("open-4x4", np.zeros((4, 4), dtype=bool))
    return load_map("warehouse-10-20-10-2-1")


def _feed(h: Any, arr: Any) -> None:
    a = np.ascontiguousarray(arr)
    h.update(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())


def case_digest(
    make_env: Callable[[GridMap, int, int, int, FleetConfig], Any],
    on_goal: str,
    collision: str,
    obs: str,
    b: int,
    k: int,
) -> str:
    """sha256 of ``STEPS`` seeded steps of one case; ``make_env(grid, K, B, seed, config)``
    builds the env (the code under test, or an old copy of it)."""
    config = FleetConfig(on_goal=on_goal, collision=collision, obs=obs, horizon=HORIZON)
    env = make_env(case_grid(k), k, b, 7, config)
    h = hashlib.sha256()
    first, _ = env.reset(seed=7)
    _feed(h, first)
    rng = np.random.default_rng(11)
    for _ in range(STEPS):
        out, reward, terminated, truncated, info = env.step(rng.integers(0, 5, (b, k)))
        for arr in (out, reward, terminated, truncated, env.positions, env.goals):
            _feed(h, arr)
        for key in sorted(info):
            value = info[key]
            if key == "final_obs" and obs == "local" and collision == "terminate":
                value = value.copy()
                value[terminated & info["unsafe"]] = 0
            h.update(key.encode())
            _feed(h, value)
    return h.hexdigest()


def _current(grid: GridMap, k: int, b: int, seed: int, config: FleetConfig) -> FleetVecEnv:
    return FleetVecEnv(grid, k, num_envs=b, seed=seed, config=config)


GOLDEN: dict[str, str] = {
    "freeze/block/window/B1/K2": "441ec2e0eafdf0d0b5d5d993f649e51efac8b890158d5ba68fe1c9d6f8845339",
    "freeze/block/window/B1/K100": "c04c4c8fb34790142e3f72d65bfebfa66a49339c8ea0bd4e1d2194e95926204d",
    "freeze/block/window/B1/K1000": "401eb2a7369268039f30ff994f01e97949c5a5b4efdfb7b151f634559d4f3616",
    "freeze/block/window/B4/K2": "960a3eb3f6a992c08b7b9e8cf059cd529578ba9a39b440aeaee723da4efe831a",
    "freeze/block/window/B4/K100": "d009680961e588a3ac43afe269b83a417c1c0917f409e67759f2f34322c02114",
    "freeze/block/window/B4/K1000": "c5611e0ae99c97f229df675f033abfaf9b1ad3f70e315b629ce4177adb4d37f7",
    "freeze/block/local/B1/K2": "3b9bfc69ccb5645e4a3363ed6c2988104c5ccc2b72ab106f6b916c7cfe53184f",
    "freeze/block/local/B1/K100": "ddfa7e756b2e3c97a1ea1b2365431be7108548ca6bf41348df86a7d91a55ad40",
    "freeze/block/local/B1/K1000": "0f19bd651fb18220e2905d9b45e0393419fbf317a7f37e5f1810437da5ea5de1",
    "freeze/block/local/B4/K2": "cba05b7463573e5a34548c0f3cab6bd776e6c69e01a008314ac9505e84943015",
    "freeze/block/local/B4/K100": "f2ff98f78ea03013784f47a95a6a7231c153a48a942943fa7a8a310630aeaff7",
    "freeze/block/local/B4/K1000": "a3c6e518d235d7228eb75ed0691cac72274d06a9b80f26ca0efeb1e6fb00319e",
    "freeze/terminate/window/B1/K2": "441ec2e0eafdf0d0b5d5d993f649e51efac8b890158d5ba68fe1c9d6f8845339",
    "freeze/terminate/window/B1/K100": "68870383752764d8918b8a220eaf490d54c00cb764f776bd55c2d03490b622b2",
    "freeze/terminate/window/B1/K1000": "64a5cfe7b214184cfa632596a4742277d15d49ca29269c5fe19530fb42b67438",
    "freeze/terminate/window/B4/K2": "db1266e87f447cacfb31807aaebe7759674e72eb40b2c31dadd1045eea4412c0",
    "freeze/terminate/window/B4/K100": "af99fa86f10e26c2c3069478767d193b4712346bade24ed6e0e1a1a28a318c74",
    "freeze/terminate/window/B4/K1000": "98fdbf1ddca57bce4aa899990cc8efe0cd0150bad193377fa6583462c67a1fd3",
    "freeze/terminate/local/B1/K2": "3b9bfc69ccb5645e4a3363ed6c2988104c5ccc2b72ab106f6b916c7cfe53184f",
    "freeze/terminate/local/B1/K100": "e68591b9b75715cd4d944e91153de1d138d0e093bf638e4841c8fc404ece4370",
    "freeze/terminate/local/B1/K1000": "4bef299392479950678355b0215d95744f12e3dc16739d3bc2ffb9c6f0cb6475",
    "freeze/terminate/local/B4/K2": "c131f8a8fb680f4258010a8d2f00f18373cb0622766b7be820e41ebfe3f5d078",
    "freeze/terminate/local/B4/K100": "1cc1fd97e24cee33ff29e8db5acbf8d1077161c3df2b6be46cb9f9a20610cccb",
    "freeze/terminate/local/B4/K1000": "7bf797d24cb04417a520cb28d861a21cd8047b27f7c222f78806cfafeb8979f4",
    "restart/block/window/B1/K2": "8db81c3b9e29882935106947781b2bec7d6f4029c453b40d31d1f37c67cf814f",
    "restart/block/window/B1/K100": "c04c4c8fb34790142e3f72d65bfebfa66a49339c8ea0bd4e1d2194e95926204d",
    "restart/block/window/B1/K1000": "3d68bb122b6920c13bd548a5889ad0674d1f87fac832c776dfa3420b07a52dfd",
    "restart/block/window/B4/K2": "5a5436a31f6417b1ec4480f9e98f73224eb2a6c1dc3a84c6664ec40636b579a6",
    "restart/block/window/B4/K100": "d009680961e588a3ac43afe269b83a417c1c0917f409e67759f2f34322c02114",
    "restart/block/window/B4/K1000": "4f4558a11272f33fdebc9d07ad2410d28b80f0c94bcdbcc6783ddf9f4580bbcf",
    "restart/block/local/B1/K2": "602fd420ab304ef29cf8b19b5b0369892bcc91ee5c2c18b5aee187dd41b41b6b",
    "restart/block/local/B1/K100": "ddfa7e756b2e3c97a1ea1b2365431be7108548ca6bf41348df86a7d91a55ad40",
    "restart/block/local/B1/K1000": "e37dec225055996f5654527e27dfed790e15c043ce73344f98893cbbaed76a75",
    "restart/block/local/B4/K2": "db96086c36d7dcd21f81166a6ccef3db250342450f4fc9d62cd15524370f6027",
    "restart/block/local/B4/K100": "f2ff98f78ea03013784f47a95a6a7231c153a48a942943fa7a8a310630aeaff7",
    "restart/block/local/B4/K1000": "2738eaf64eb3a6589139b549c7b56a4e3a4f28da10b34b550229391aa43746d5",
    "restart/terminate/window/B1/K2": "8db81c3b9e29882935106947781b2bec7d6f4029c453b40d31d1f37c67cf814f",
    "restart/terminate/window/B1/K100": "68870383752764d8918b8a220eaf490d54c00cb764f776bd55c2d03490b622b2",
    "restart/terminate/window/B1/K1000": "4bf15c510af1cd5a02c1278c4aa5a6bbc3347ae38b9c99cf3107bb3d85d56a13",
    "restart/terminate/window/B4/K2": "5a5436a31f6417b1ec4480f9e98f73224eb2a6c1dc3a84c6664ec40636b579a6",
    "restart/terminate/window/B4/K100": "d8e307c0984f53d0827642af92d7eb56fc4c990243cfa1f36355ef245c6a4939",
    "restart/terminate/window/B4/K1000": "87a187c53eed65a4a0bcfedc0c28f997d4283e4a9bfed800f1e17b6edc9afb3b",
    "restart/terminate/local/B1/K2": "602fd420ab304ef29cf8b19b5b0369892bcc91ee5c2c18b5aee187dd41b41b6b",
    "restart/terminate/local/B1/K100": "e68591b9b75715cd4d944e91153de1d138d0e093bf638e4841c8fc404ece4370",
    "restart/terminate/local/B1/K1000": "578f58a92ae086bb0ad4d4e513ce9664354e556ed9fe1085d842c70627bc843e",
    "restart/terminate/local/B4/K2": "db96086c36d7dcd21f81166a6ccef3db250342450f4fc9d62cd15524370f6027",
    "restart/terminate/local/B4/K100": "707fd81bb6dfa023446c3621a0f8898fd6e2e4b36bd3b56668cdb3850dbbc6b3",
    "restart/terminate/local/B4/K1000": "26bcf4c961e2a879eff9153eb1fa24ddc7dd4ecf53471942a0afe84a50cd2ea2",
}
"""sha256 per case ``on_goal/collision/obs/B/K``, from ``benchmarks/fleet_ab.py --golden``."""


@pytest.mark.parametrize(("on_goal", "collision", "obs", "b", "k"), CASES)
def test_the_step_gives_the_same_bytes_as_before_its_fast_paths(
    on_goal: str, collision: str, obs: str, b: int, k: int
) -> None:
    key = f"{on_goal}/{collision}/{obs}/B{b}/K{k}"
    assert case_digest(_current, on_goal, collision, obs, b, k) == GOLDEN[key]
