"""No output path of a command may be one of its inputs: ``verify``, ``repair`` and ``report``
refuse, before any work, an output that resolves to the input shield, a file of the input run
or work directory, the run directory itself, or another output (exit 2, one line)."""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from pathlib import Path

import pytest

from shieldkit.cli import main
from shieldkit.envs.gridworld import load_layout
from shieldkit.errors import ShieldkitError
from shieldkit.fileio import check_outputs
from shieldkit.shield_io import save_shield
from tests.helpers import isr_learned_shield

ISR = load_layout("isr")
RUN_FILES = ("shield.safetensors", "policy.safetensors", "checkpoint.pt", "config.json",
             "metrics.csv", "certificate.json")  # fmt: skip


def _run_dir(root: Path) -> Path:
    """A run directory with a small random ISR shield (not certified) and its other files."""
    run = root / "run"
    run.mkdir()
    save_shield(isr_learned_shield((16, 16)), run / "shield.safetensors")
    (run / "config.json").write_text(json.dumps({"env": "gridworld", "layout": "isr", "agents": 2}))
    for name in ("policy.safetensors", "checkpoint.pt", "metrics.csv", "certificate.json"):
        (run / name).write_bytes(f"the run's {name}".encode())
    return run


def _snapshot(run: Path) -> dict[str, tuple[bool, bytes]]:
    return {n: ((run / n).is_symlink(), (run / n).read_bytes()) for n in RUN_FILES}


Case = Callable[[Path, Path], list[str]]
CASES: list[tuple[str, Case, str]] = [
    ("verify --json the shield", lambda r, t: ["verify", str(r), "--json", str(r / "shield.safetensors")],
     "--json"),
    ("verify --all-violations config.json",
     lambda r, t: ["verify", str(r), "--all-violations", str(r / "config.json")],
     "config.json of the input run directory"),
    ("verify --certificate-out metrics.csv",
     lambda r, t: ["verify", str(r), "--certificate-out", str(r / "metrics.csv")], "metrics.csv"),
    ("verify --report the run", lambda r, t: ["verify", str(r), "--report", str(r)],
     "is the input run directory"),
    ("verify SHIELD --json its run's checkpoint",
     lambda r, t: ["verify", str(r / "shield.safetensors"), "--json", str(r / "checkpoint.pt")],
     "the run directory of the input shield"),
    ("verify --json a symlink to the policy",
     lambda r, t: ["verify", str(r), "--json", str(_link(t / "p.json", r / "policy.safetensors"))],
     "policy.safetensors"),
    ("verify --json a hard link to the shield",
     lambda r, t: ["verify", str(r), "--json", str(_hard(t / "h.json", r / "shield.safetensors"))],
     "the input shield"),
    ("verify --json and --certificate-out one file",
     lambda r, t: ["verify", str(r), "--json", str(t / "x"), "--certificate-out", str(t / "x")],
     "same file"),
    ("verify --json the work directory's manifest",
     lambda r, t: ["verify", str(r), "--work-dir", str(t / "w"), "--json",
                   str(t / "w" / "manifest.json")], "the work directory"),
    ("repair --out the checkpoint",
     lambda r, t: ["repair", str(r), "--rounds", "0", "--out", str(r / "checkpoint.pt")],
     "checkpoint.pt of the input run directory"),
    ("repair --json the input shield",
     lambda r, t: ["repair", str(r), "--rounds", "0", "--out", str(t / "o.safetensors"),
                   "--json", str(r / "shield.safetensors")], "the input shield"),
    ("repair --out and --json one file",
     lambda r, t: ["repair", str(r), "--rounds", "0", "--out", str(t / "o"), "--json",
                   str(t / "o")], "same file"),
    ("repair --out the input's certificate",
     lambda r, t: ["repair", str(r), "--rounds", "0", "--out", str(r / "certificate.json")],
     "certificate.json"),
    ("report --out the run", lambda r, t: ["report", str(r), "--out", str(r)],
     "is the input run directory"),
]  # fmt: skip


def _link(link: Path, target: Path) -> Path:
    link.symlink_to(target)
    return link


def _hard(link: Path, target: Path) -> Path:
    os.link(target, link)
    return link


@pytest.mark.parametrize("make_args, message", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_an_output_that_is_an_input_is_refused_in_one_line_and_nothing_is_touched(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], make_args: Case, message: str
) -> None:
    run = _run_dir(tmp_path)
    before = _snapshot(run)
    assert main(make_args(run, tmp_path)) == 2
    err = capsys.readouterr().err
    assert err.startswith("shieldkit: error: ") and err.count("\n") == 1, err
    assert message in err and ("write it elsewhere" in err or "give each its own" in err)
    assert _snapshot(run) == before
    assert sorted(p.name for p in run.iterdir()) == sorted(RUN_FILES)


def test_an_output_beside_the_inputs_that_is_no_input_is_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _run_dir(tmp_path)
    before = _snapshot(run)
    assert main(["verify", str(run), "--json", str(run / "verification.json")]) == 1
    assert json.loads((run / "verification.json").read_text())["agents"] == 2
    assert _snapshot(run) == before
    capsys.readouterr()


def test_verify_may_rewrite_its_own_certificate_in_the_run_directory(tmp_path: Path) -> None:
    run = _run_dir(tmp_path)
    own = [("--certificate-out", run / "certificate.json")]
    dirs = [("the input run directory", run)]
    check_outputs(own, input_dirs=dirs, may_replace=[run / "certificate.json"])
    with pytest.raises(
        ShieldkitError, match=re.escape("certificate.json of the input run directory")
    ):
        check_outputs(own, input_dirs=dirs)
    # A name of a run file that does not exist yet is refused too (a later checkpoint, say).
    with pytest.raises(ShieldkitError, match=re.escape("checkpoint-7.pt")):
        check_outputs([("--out", run / "checkpoint-7.pt")], input_dirs=dirs)
