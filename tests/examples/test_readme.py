"""The README's "Use a shield in your own code" snippet runs, it stays short, and docs/cli.md
names every flag of every command."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from shieldkit.cli import build_parser
from shieldkit.envs.gridworld import load_layout
from shieldkit.verify.permissive import most_permissive_table

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()
CLI_DOC = (ROOT / "docs" / "cli.md").read_text()


def section(title: str) -> str:
    """The README section under ``## title``, up to the next ``## ``."""
    start = README.index(f"## {title}\n")
    end = README.find("\n## ", start + 1)
    return README[start : end if end >= 0 else None]


def test_the_use_a_shield_snippet_masks_a_pettingzoo_env_with_a_certified_shield(
    tmp_path: Path,
) -> None:
    blocks = re.findall(r"```python\n(.*?)```", section("Use a shield in your own code"), re.S)
    assert len(blocks) == 1 and len(blocks[0].splitlines()) <= 15
    path = most_permissive_table(load_layout("isr"), 2).save(tmp_path / "certified.json")
    code = blocks[0].replace("runs/demo/repaired.safetensors", str(path))
    assert code != blocks[0]
    namespace: dict[str, object] = {}
    exec(compile(code, "README.md", "exec"), namespace)
    assert namespace["env"].agents == []  # type: ignore[attr-defined]  # the episode ran to its end


def test_the_readme_says_how_to_reach_the_venvs_commands() -> None:
    assert "source .venv/bin/activate" in README and ".venv/bin/shieldkit" in README


def command_section(command: str) -> str:
    """The text of docs/cli.md under ``### `shieldkit COMMAND` ``, up to the next heading."""
    start = CLI_DOC.index(f"### `shieldkit {command}`\n")
    end = CLI_DOC.find("\n#", start + 1)
    return CLI_DOC[start : end if end >= 0 else None]


def test_the_readme_stays_a_five_minute_read() -> None:
    assert len(README.splitlines()) <= 200
    assert max(len(line) for line in README.splitlines()) <= 200


@pytest.mark.parametrize(
    "command", ["train", "verify", "export", "repair", "prove", "report", "experiment", "demo"]
)
def test_every_flag_of_every_command_is_in_docs_cli(command: str) -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    row = command_section(command)
    assert f"| `shieldkit {command}" in README, f"the README's command table lacks {command}"
    for action in sub.choices[command]._actions:  # type: ignore[union-attr]
        for flag in action.option_strings:
            if flag.startswith("--") and flag != "--help":
                assert f"{flag}" in row, f"shieldkit {command} {flag} is not in docs/cli.md"
        for choice in action.choices or ():
            if action.option_strings:
                assert str(choice) in row, f"shieldkit {command} {action.dest} {choice}"
