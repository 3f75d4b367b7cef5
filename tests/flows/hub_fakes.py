"""The hub's network calls replaced, and what they would have sent kept (for `espada push` tests)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import huggingface_hub
import huggingface_hub.repocard
import pytest


@dataclass
class FakeHub:
    calls: list[tuple[str, dict[str, Any]]] = field(default_factory=list)
    """``(HfApi method, its arguments)`` in call order."""
    cards: list[str] = field(default_factory=list)
    """Each dataset card as it would have been uploaded."""


def fake_hub(monkeypatch: pytest.MonkeyPatch) -> FakeHub:
    """Replace the HfApi calls lerobot's ``push_to_hub`` makes, and the card's own upload."""
    hub = FakeHub()

    def record(name: str) -> Any:
        def fake(self: Any, *args: Any, **kwargs: Any) -> Any:
            hub.calls.append((name, {"args": args, **kwargs}))

        return fake

    for name in ("create_repo", "create_branch", "upload_folder", "delete_tag", "create_tag"):
        monkeypatch.setattr(huggingface_hub.HfApi, name, record(name))
    monkeypatch.setattr(huggingface_hub.repocard.RepoCard, "validate", lambda self, repo_type=None: None)

    def card_upload(**kw: Any) -> None:
        body = kw["path_or_fileobj"]
        hub.cards.append(body.decode() if isinstance(body, bytes) else Path(body).read_text())

    monkeypatch.setattr(huggingface_hub.repocard, "upload_file", card_upload)
    return hub
