"""``dataset``: the dataset a project runs on; read by ``espada run`` and ``dvc.yaml``, never a stage."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field, field_validator, model_validator

from tasks.params.base import _Section


class DatasetParams(_Section):
    """The dataset a project runs on (``espada init DATASET``); empty: the simulated sample.

    Read by ``espada run`` and by the ``dvc.yaml`` that ``espada dvc-yaml`` writes for the project (its
    commands interpolate these keys, so DVC tracks them), never by a stage: a stage is handed the
    dataset itself, and its identity is the content hash of the parts it reads.
    """

    repo_id: str | None = Field(None, pattern=r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")
    """A hub repo id (``user/name``), found the way lerobot finds it (``HF_LEROBOT_HOME/<repo id>``,
    then the hub cache)."""
    revision: str | None = Field(None, pattern=r"^[\w./-]+$")
    """A hub revision (branch, tag or commit) of ``repo_id``; ``None``: the local copy, else ``main``."""
    path: str | None = None
    """A dataset folder instead of a repo id (relative to the project)."""
    episodes: str | None = Field(None, pattern=r"^\d+(-\d+)?(,\d+(-\d+)?)*$")
    """The episode subset, as ``--episodes`` takes it (``"1,2,4-9"``); ``None``: every episode."""

    @field_validator("episodes", mode="before")
    @classmethod
    def _one_episode(cls, v: Any) -> Any:
        return str(v) if isinstance(v, int) and not isinstance(v, bool) else v  # ``episodes: 3``

    @model_validator(mode="after")
    def _one_source(self) -> DatasetParams:
        if self.repo_id is not None and self.path is not None:
            raise ValueError("give repo_id or path, not both")
        if self.revision is not None and self.repo_id is None:
            raise ValueError("revision needs repo_id (a folder has no revisions)")
        if self.episodes is not None and self.repo_id is None and self.path is None:
            raise ValueError("episodes needs repo_id or path (the sample's size is sample.episodes)")
        return self

    @property
    def spec(self) -> str | None:
        """What ``--dataset`` would be given: the repo id or the path (``None``: the sample)."""
        return self.repo_id or self.path

    @property
    def episode_list(self) -> list[int] | None:
        """:attr:`episodes` as indices (``"1,4-6"`` -> ``[1, 4, 5, 6]``)."""
        if self.episodes is None:
            return None
        out: list[int] = []
        for part in self.episodes.split(","):
            a, _, b = part.partition("-")
            out.extend(range(int(a), int(b or a) + 1))
        return out

    @property
    def name(self) -> str | None:
        """The data folder's name under ``data/``: the repo id's or the path's last part."""
        spec = self.spec
        return None if spec is None else Path(spec).name
