"""Run mypy on the installed layout (``shieldkit``, ``shieldkit.envs``, ``shieldkit.verify``).

The source tree maps ``envs/`` and ``verify/`` onto ``shieldkit.envs`` and ``shieldkit.verify``
(see pyproject.toml), which mypy cannot follow through an editable install's import hook. So
this script lays the package out as it is installed, with symlinks, and checks that tree.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STAGE = ROOT / ".typecheck"


def stage() -> Path:
    """Build ``.typecheck/shieldkit`` whose files are symlinks to the sources."""
    if STAGE.exists():
        shutil.rmtree(STAGE)
    pkg = STAGE / "shieldkit"
    for src_dir, dst_dir in (
        (ROOT / "shieldkit", pkg),
        (ROOT / "envs", pkg / "envs"),
        (ROOT / "verify", pkg / "verify"),
    ):
        for src in src_dir.rglob("*.py"):
            dst = dst_dir / src.relative_to(src_dir)
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.symlink_to(src)
    (pkg / "py.typed").touch()
    return pkg


def main() -> int:
    pkg = stage()
    cmd = [sys.executable, "-m", "mypy", "--config-file", str(ROOT / "pyproject.toml"), str(pkg)]
    return subprocess.call(cmd, cwd=STAGE)


if __name__ == "__main__":
    raise SystemExit(main())
