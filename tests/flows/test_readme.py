"""Every `espada` command the README and the docs show exists, with the options they show, and every
script and README link they name is there (so the documentation cannot rot).

The documents: ``README.md``, every page under ``docs/`` and every results page
(``benchmarks/results/*/README.md``). Commands are read from their bash blocks; nothing is run, so this
stays fast. ``make docs`` (``mkdocs build --strict``) checks the site's own links.
"""

from __future__ import annotations

import importlib.util
import re
import shlex
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import typer
import yaml

from flows.cli import app

ROOT = Path(__file__).resolve().parents[2]


def documents() -> list[Path]:
    """The README, the pages under docs/ (not through the docs/results link) and the results pages."""
    pages = [p for p in (ROOT / "docs").rglob("*.md") if "results" not in p.relative_to(ROOT / "docs").parts]
    return [
        ROOT / "README.md",
        *sorted(pages),
        *sorted((ROOT / "benchmarks" / "results").glob("*/README.md")),
    ]


def bash_blocks(path: Path) -> list[str]:
    return re.findall(r"```bash\n(.*?)```", path.read_text(), flags=re.S)


def shown_commands(path: Path) -> list[list[str]]:
    """Each ``espada ...`` line of the file's bash blocks, as tokens (comments, ``[optional]`` parts and
    continuation lines joined)."""
    found = []
    for block in bash_blocks(path):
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


def readme_commands() -> list[list[str]]:
    return shown_commands(ROOT / "README.md")


def resolve(tokens: list[str]) -> tuple[Any, list[str]]:
    """The (sub)command the tokens name, and the tokens left for it (typer's own command objects)."""
    cmd: Any = typer.main.get_command(app)
    rest = list(tokens)
    while getattr(cmd, "commands", None) and rest and not rest[0].startswith("-"):
        sub = cmd.commands.get(rest[0])
        assert sub is not None, f"`espada {' '.join(tokens)}`: no command {rest[0]!r}"
        cmd, rest = sub, rest[1:]
    return cmd, rest


def check_command(tokens: list[str], where: str) -> None:
    cmd, rest = resolve(tokens)
    options = {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)}
    for tok in rest:
        if not tok.startswith("--"):
            continue
        name = tok.split("=", 1)[0]
        if name == "--help":
            continue  # click's own, on every command
        if "." in name and tokens[0] in ("run", "stage"):
            continue  # a params.yaml override (--section.key=value), validated when the command runs
        assert name in options, f"{where}: `espada {' '.join(tokens)}`: {cmd.name} has no option {name}"


def test_readme_and_docs_show_many_commands() -> None:
    assert len(readme_commands()) >= 5
    assert sum(len(shown_commands(p)) for p in documents()) >= 40


def test_every_readme_command_and_option_exists() -> None:
    for tokens in readme_commands():
        check_command(tokens, "README.md")


@pytest.mark.parametrize("page", documents()[1:], ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_docs_command_and_option_exists(page: Path) -> None:
    for tokens in shown_commands(page):
        check_command(tokens, page.relative_to(ROOT).as_posix())


def test_a_wrong_option_is_caught() -> None:
    with pytest.raises(AssertionError, match="has no option --no-such-option"):
        check_command(["run", "--no-such-option"], "here")
    with pytest.raises(AssertionError, match="no command 'no-such-stage'"):
        check_command(["stage", "no-such-stage"], "here")


def test_every_script_the_docs_name_exists() -> None:
    for doc in documents():
        for script in re.findall(r"(?<![\w/])((?:benchmarks|docs)/[\w/]+\.py)\b", doc.read_text()):
            assert (ROOT / script).is_file(), f"{doc.relative_to(ROOT)} names {script}, which does not exist"


def test_every_relative_link_of_the_readme_and_the_results_pages_resolves() -> None:
    """mkdocs checks the pages under docs/; these are read where they are (on a forge, in an editor)."""
    pages = [ROOT / "README.md", *sorted((ROOT / "benchmarks" / "results").glob("*/README.md"))]
    for page in pages:
        for target in re.findall(r"\]\(([^)\s#]+)(?:#[^)]*)?\)", page.read_text()):
            if re.match(r"[a-z]+:", target):
                continue  # http:, https:, mailto:
            assert (page.parent / target).exists(), (
                f"{page.relative_to(ROOT)} links to {target}, which is not there"
            )


def docs_hooks() -> ModuleType:
    spec = importlib.util.spec_from_file_location("docs_hooks", ROOT / "docs" / "hooks.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_page_the_nav_does_not_list_is_built_under_more(tmp_path: Path) -> None:
    """The project's mkdocs settings, on a tiny site: --strict passes with a page outside the nav, and
    the hook puts that page under "More"."""
    docs = tmp_path / "docs"
    (docs / "guides").mkdir(parents=True)
    (docs / "index.md").write_text("# Home\n\nSee [the new page](new-topic.md).\n")
    (docs / "new-topic.md").write_text("# A new topic\n\nBack [home](index.md).\n")
    (docs / "guides" / "listed.md").write_text("# Listed\n")
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    config |= {
        "docs_dir": str(docs),
        "site_dir": str(tmp_path / "site"),
        "hooks": [str(ROOT / "docs" / "hooks.py")],
        "nav": [{"Home": "index.md"}, {"Guides": ["guides/listed.md"]}],
    }
    (tmp_path / "mkdocs.yml").write_text(yaml.safe_dump(config))
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(tmp_path / "mkdocs.yml")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    home = (tmp_path / "site" / "index.html").read_text()
    assert "A new topic" in home and "More" in home
    assert docs_hooks().unlisted(docs, config["nav"]) == ["new-topic.md"]


def test_the_site_nav_names_only_pages_that_exist() -> None:
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    for page in sorted(docs_hooks().listed(config["nav"])):
        assert (ROOT / "docs" / page).is_file(), f"mkdocs.yml's nav names {page}, which is not there"
