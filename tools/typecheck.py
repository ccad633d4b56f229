"""Run mypy on the installed layout (``shieldkit``, ``shieldkit.envs``, ``shieldkit.verify``)
and on the analysis package ``experiments`` beside it.

The source tree maps ``envs/`` and ``verify/`` onto ``shieldkit.envs`` and ``shieldkit.verify``
(see pyproject.toml), which mypy cannot follow through an editable install's import hook. So
this script lays the package out as it is installed, with symlinks, and checks that tree;
``experiments`` (not installed, run from the repository root) is linked in next to it.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STAGE = ROOT / ".typecheck"


def stage() -> list[Path]:
    """Build ``.typecheck/shieldkit`` and ``.typecheck/experiments``, whose files are symlinks
    to the sources; returns the two packages."""
    if STAGE.exists():
        shutil.rmtree(STAGE)
    pkg = STAGE / "shieldkit"
    experiments = STAGE / "experiments"
    for src_dir, dst_dir in (
        (ROOT / "shieldkit", pkg),
        (ROOT / "envs", pkg / "envs"),
        (ROOT / "verify", pkg / "verify"),
        (ROOT / "experiments", experiments),
    ):
        for src in src_dir.rglob("*.py"):
            dst = dst_dir / src.relative_to(src_dir)
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.symlink_to(src)
    (pkg / "py.typed").touch()
    return [pkg, experiments]


def main() -> int:
    packages = [str(p) for p in stage()]
    # The cache lives outside the stage, which is rebuilt on every run: a warm run rechecks
    # only the modules that changed (47 s cold, a few seconds warm, on 2 cores).
    cache = str(ROOT / ".mypy_cache")
    cmd = [
        sys.executable, "-m", "mypy", "--config-file", str(ROOT / "pyproject.toml"),
        "--cache-dir", cache, *packages,
    ]  # fmt: skip
    return subprocess.call(cmd, cwd=STAGE)


if __name__ == "__main__":
    raise SystemExit(main())
