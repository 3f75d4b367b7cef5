"""Every `espada` command the README shows exists, with the options it shows (so the README cannot rot)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from typing import Any

import typer

from flows.cli import app

ROOT = Path(__file__).resolve().parents[2]


def readme_commands() -> list[list[str]]:
    """Each ``espada ...`` line of the README's bash blocks, as tokens (comments, ``[optional]`` parts and
    continuation lines joined)."""
    text = (ROOT / "README.md").read_text()
    found = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = re.sub(r"\s#.*$", "", line).strip()
            line = re.sub(r"\[[^\]]*\]", "", line)  # [--optional parts]
            for prefix in (".venv/bin/espada ", "$E ", "MUJOCO_GL=egl .venv/bin/espada "):
                if line.startswith(prefix):
                    line = "espada " + line[len(prefix) :]
            if line.startswith("espada "):
                found.append(shlex.split(line)[1:])
    return found


def resolve(tokens: list[str]) -> tuple[Any, list[str]]:
    """The (sub)command the tokens name, and the tokens left for it (typer's own command objects)."""
    cmd: Any = typer.main.get_command(app)
    rest = list(tokens)
    while getattr(cmd, "commands", None) and rest and not rest[0].startswith("-"):
        sub = cmd.commands.get(rest[0])
        assert sub is not None, f"`espada {' '.join(tokens)}`: no command {rest[0]!r}"
        cmd, rest = sub, rest[1:]
    return cmd, rest


def test_readme_shows_many_commands() -> None:
    assert len(readme_commands()) >= 25


def test_every_readme_command_and_option_exists() -> None:
    for tokens in readme_commands():
        cmd, rest = resolve(tokens)
        options = {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)}
        for tok in rest:
            if not tok.startswith("--"):
                continue
            name = tok.split("=", 1)[0]
            if "." in name and tokens[0] in ("run", "stage"):
                continue  # a params.yaml override (--section.key=value), validated when the command runs
            assert name in options, f"`espada {' '.join(tokens)}`: {cmd.name} has no option {name}"
