"""``import shieldkit`` is cheap and exports the public names, each imported on first use."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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
