"""mkdocs hook (``hooks:`` in mkdocs.yml): pages under ``docs/`` that the nav does not list go under "More".

So a new page, ``docs/<topic>.md``, is in the site's navigation without an edit to ``mkdocs.yml``
(two branches adding nav lines side by side would conflict). Generated reports under ``results/``
(``matrix.md``, ``results.md``, ...) are linked from their folder's ``README.md`` and are left out.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

MORE = "More"


def listed(nav: Any) -> set[str]:
    """Every page path a (nested) mkdocs nav names."""
    if isinstance(nav, str):
        return {nav}
    if isinstance(nav, dict):
        return {p for v in nav.values() for p in listed(v)}
    if isinstance(nav, list):
        return {p for item in nav for p in listed(item)}
    return set()


def unlisted(docs_dir: Path, nav: list[Any]) -> list[str]:
    """Pages under ``docs_dir`` (outside ``results/``) that ``nav`` does not name, sorted."""
    named = listed(nav)
    pages = (p.relative_to(docs_dir).as_posix() for p in docs_dir.rglob("*.md"))
    return sorted(p for p in pages if p not in named and not p.startswith("results/"))


def on_config(config: Any) -> Any:
    nav = config["nav"]
    if nav is None:  # no nav: mkdocs lists every page itself
        return config
    extra = unlisted(Path(config["docs_dir"]), nav)
    if extra:
        config["nav"] = [*nav, {MORE: extra}]
    return config
