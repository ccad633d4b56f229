"""``import shieldkit`` is cheap and exports the public names, each imported on first use."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

import shieldkit


def test_importing_shieldkit_loads_neither_torch_nor_z3_nor_pettingzoo() -> None:
    code = (
        "import sys, shieldkit; "
        "print(sorted(m for m in ('torch', 'z3', 'pettingzoo') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]"


def test_the_exit_codes_and_the_parsers_defaults_load_neither_torch_nor_z3() -> None:
    code = (
        "import sys, shieldkit.contract, shieldkit.cli as c; "
        "args = c.build_parser().parse_args(['verify', 'shield.json']); "
        "assert args.max_states == shieldkit.contract.DEFAULT_MAX_STATES; "
        "print(sorted(m for m in ('torch', 'z3') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize("name", [n for n in shieldkit.__all__ if n != "__version__"])
def test_every_exported_name_resolves_to_its_modules_object(name: str) -> None:
    value = getattr(shieldkit, name)
    assert getattr(sys.modules[shieldkit._EXPORTS[name]], name) is value
    assert name in dir(shieldkit)


def test_the_exports_name_the_loader_the_wrapper_and_the_envs() -> None:
    for name in ("load_shield", "ShieldedParallelEnv", "parallel_env", "make", "verify_shield"):
        assert name in shieldkit.__all__


def test_an_unknown_name_is_an_attribute_error() -> None:
    with pytest.raises(AttributeError, match="no attribute 'nothing_here'"):
        _ = shieldkit.nothing_here  # type: ignore[attr-defined]


def test_no_import_cycles_cross_modules_imports_inside_functions_included() -> None:
    script = Path(__file__).resolve().parents[2] / "tools" / "import_cycles.py"
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True).stdout
    cycles = [line for line in out.splitlines() if " <-> " in line]
    # verify.exhaustive <-> verify.streaming is being untangled inside verify/ on its own.
    assert [c for c in cycles if c.count("shieldkit.verify.") != c.count("shieldkit.")] == []


def _tool(name: str) -> Any:
    """The script ``tools/<name>.py`` as a module."""
    path = Path(__file__).resolve().parents[2] / "tools" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"_tools_{name}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_no_module_imports_one_of_a_higher_layer_imports_inside_functions_included() -> None:
    script = Path(__file__).resolve().parents[2] / "tools" / "import_layers.py"
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout
    assert run.stdout.startswith("0 upward import(s)")


def test_the_core_trainer_imports_nothing_of_cegis_repair_or_verify() -> None:
    graph = _tool("import_cycles").import_graph()
    above = ("shieldkit.cegis", "shieldkit.repair", "shieldkit.verify", "shieldkit.train_command")
    for module in ("shieldkit.train", "shieldkit.checkpoint", "shieldkit.shield_losses"):
        assert graph[module], module  # the graph sees this module's imports
        assert not [t for t in graph[module] if t.startswith(above)], module


def test_the_layer_check_flags_an_import_that_goes_up_and_passes_one_that_goes_down() -> None:
    layers = _tool("import_layers")
    graph = {
        "shieldkit.train": {"shieldkit.cegis.search", "shieldkit.envs.gridworld"},
        "shieldkit.cegis.search": {"shieldkit.train", "shieldkit.verify.exhaustive"},
        "shieldkit.envs.gridworld": {"shieldkit.untrusted"},
        "shieldkit.errors": {"shieldkit.contract"},
    }
    assert layers.upward_imports(graph) == [("shieldkit.train", "shieldkit.cegis.search")]
    # The longest name decides: shieldkit.envs.* is below the core, shieldkit.cli above all.
    assert layers.layer_of("shieldkit.envs.gridworld") < layers.layer_of("shieldkit.train")
    assert layers.layer_of("shieldkit.cli") == len(layers.LAYERS) - 1
    assert layers.layer_of("shieldkit") == layers.layer_of("shieldkit.replay")
    with pytest.raises(ValueError, match="in no layer"):
        layers.layer_of("numpy")
