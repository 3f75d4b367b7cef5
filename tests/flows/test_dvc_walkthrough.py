"""The project commands of README.md ("As a versioned project (DVC)") and of docs/dvc-project.md
("Commands"), read from those code blocks and run in order on the G1 subset, in one project.

The dataset keeps its repo id (``my-lab/g1_pick_bottle``): the test's ``HF_LEROBOT_HOME`` holds the
repository's G1 subset (``tests/data/g1_pick_bottle``) under it, which is what lerobot resolves. What
differs from a person at a terminal: ``espada run`` gets ``--json`` (its record is checked);
``espada studio`` is replaced by what the page's "Save as the seed" does (the studio model's
``save_labels``, checked as the HTTP route checks it: the server itself is tested in
tests/flows/test_studio_http.py); a ``git commit`` with nothing left to commit counts as done (the docs
block repeats the README's commit). The teammate block (an S3 remote) is
tests/flows/test_dvc_project.py::test_teammate_round_trip_over_s3.
"""

from __future__ import annotations

import json
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from tests.flows.conftest import DVC, project_env, run_cli

ROOT = Path(__file__).resolve().parents[2]
REPO_ID = "my-lab/g1_pick_bottle"
DATA = "data/g1_pick_bottle"
GIT = ["git", "-c", "user.email=test@espada", "-c", "user.name=test"]


def commands_of(text: str, heading: str) -> list[list[str]]:
    """The commands of the first ``bash`` block under ``heading``: one per ``&&`` part, comments dropped."""
    assert heading in text, f"no section {heading!r}"
    section = text.split(heading, 1)[1]
    block = section.split("```bash\n", 1)[1].split("```", 1)[0]
    out: list[list[str]] = []
    for line in block.splitlines():
        line = line.split(" #", 1)[0].strip()
        if not line or line.startswith("#"):
            continue
        words = shlex.split(line)
        while "&&" in words:
            i = words.index("&&")
            out.append(words[:i])
            words = words[i + 1 :]
        out.append(words)
    return out


def readme_block() -> list[list[str]]:
    return commands_of((ROOT / "README.md").read_text(), "### As a versioned project (DVC)")


def docs_block() -> list[list[str]]:
    return commands_of((ROOT / "docs" / "dvc-project.md").read_text(), "## Commands")


def heads(commands: list[list[str]]) -> list[str]:
    return [" ".join(c[:3] if c[0] == "dvc" and c[1] == "exp" else c[:2]) for c in commands]


def test_the_blocks_are_the_commands_this_test_knows() -> None:
    """Fails when a block changes, so this test is updated with it (fast)."""
    assert heads(readme_block()) == [
        "espada init", "cd g1-project", "espada run", "git add", "git commit",
        "dvc exp run", "dvc exp show",
    ]  # fmt: skip
    assert heads(docs_block()) == [
        "export HF_LEROBOT_HOME=~/.cache/huggingface/lerobot", "espada init", "cd g1-project",
        "espada run", "git add", "git commit", "dvc repro", "dvc exp run", "dvc exp show",
        "dvc metrics", "dvc plots", "espada studio", "dvc status", "dvc repro", "espada lineage",
        "espada lineage",
    ]  # fmt: skip


def _dvc(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = project_env(cwd, {"COLUMNS": "400"})  # dvc exp show drops columns on a narrow terminal
    proc = subprocess.run([DVC, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, f"dvc {shlex.join(args)}: {proc.stdout}\n{proc.stderr[-4000:]}"
    return proc


def ran_stages(output: str) -> list[str]:
    return [ln.split("'")[1] for ln in output.splitlines() if ln.startswith("Running stage '")]


def exp_figures(project: Path) -> set[tuple[float, int]]:
    """(mean speed-up, K') of every revision and experiment ``dvc exp show --json`` lists."""
    shown = json.loads(_dvc(["exp", "show", "--json"], project).stdout)
    figures = set()
    for commit in shown:
        for exp in [commit, *(e for e in commit.get("experiments") or [] for e in e.get("revs") or [])]:
            data = (exp.get("data") or {}).get("metrics", {}).get(f"{DATA}/metrics.json", {}).get("data")
            if data:
                figures.add((data["compile"]["mean_speedup"], data["compile"]["K_prime"]))
    return figures


def save_a_seed(project: Path, home: Path) -> list[tuple[int, int, str]]:
    """What ``espada studio``'s "Save as the seed" does for episode 1 (three spans)."""
    from flows.studio.bodies import LabelsBody
    from flows.studio.model import Studio
    from flows.studio.sources import StudioPaths

    studio = Studio(StudioPaths.make(home / REPO_ID, None, project / DATA, project), score_on_start=False)
    n = studio.lengths[1]
    thirds = [(0, n // 3, "casual"), (n // 3, 2 * n // 3, "precision"), (2 * n // 3, n, "casual")]
    body = {"mode": "seed", "segments": [{"start": a, "end": b, "label": c} for a, b, c in thirds]}
    saved = studio.save_labels(1, LabelsBody.model_validate(body))
    assert saved["dvc_yaml"] == "updated", saved
    return thirds


@pytest.mark.slow
def test_the_readme_and_docs_project_commands_on_the_g1_subset(
    tmp_path: Path, g1_root: Path, prefect_server: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    home = tmp_path / "lerobot-home"
    shutil.copytree(g1_root, home / REPO_ID)
    monkeypatch.setenv("HF_LEROBOT_HOME", str(home))
    project = tmp_path / "g1-project"
    repros = 0
    seed: list[tuple[int, int, str]] | None = None
    for block, commands in (("README.md", readme_block()), ("docs/dvc-project.md", docs_block())):
        cwd = tmp_path  # each block starts where a person would type it
        for cmd in commands:
            where = f"{block}: {shlex.join(cmd)}"
            if cmd[0] == "export":
                assert cmd[1].startswith("HF_LEROBOT_HOME="), where  # the test's own home stands in
            elif cmd[0] == "cd":
                cwd = cwd / cmd[1]
                assert cwd.resolve() == project.resolve(), where
            elif cmd[:2] == ["espada", "init"]:
                assert cmd[2] == REPO_ID, where
                run_cli(*cmd[1:], cwd=cwd)
                params = yaml.safe_load((project / "params.yaml").read_text())
                assert params["dataset"] == {"repo_id": REPO_ID, "episodes": "1,2"}, where
            elif cmd[:2] == ["espada", "run"]:
                record = json.loads(run_cli(*cmd[1:], "--json", cwd=cwd, timeout=1500).stdout)
                assert record["dvc"]["recorded"], (where, record["dvc"])
                lock = yaml.safe_load((project / "dvc.lock").read_text())
                assert set(lock["stages"]) == {"source", "seed_labels", "propagate", "compile", "metrics"}
            elif cmd[0] == "git":
                proc = subprocess.run([*GIT, *cmd[1:]], cwd=cwd, capture_output=True, text=True)
                nothing = cmd[1] == "commit" and "nothing to commit" in proc.stdout
                assert proc.returncode == 0 or nothing, (where, proc.stdout, proc.stderr)
            elif cmd[:2] == ["dvc", "repro"]:
                out = _dvc(cmd[1:], cwd).stdout
                repros += 1
                want = [] if seed is None else ["seed_labels", "propagate", "compile", "metrics"]
                assert ran_stages(out) == want, (where, out)
            elif cmd[:3] == ["dvc", "exp", "run"]:
                _dvc(cmd[1:], cwd)
            elif cmd[:3] == ["dvc", "exp", "show"]:
                out = _dvc(cmd[1:], cwd).stdout
                assert "mean_speedup" in out and "K_prime" in out, (where, out)
                if block == "README.md":  # the variant's speed-up and K' beside the committed run's
                    assert len(exp_figures(project)) >= 2, (where, exp_figures(project))
            elif cmd[:2] == ["dvc", "metrics"]:
                _dvc([*cmd[1:], "--json"], cwd)
            elif cmd[:2] == ["dvc", "plots"]:
                out = _dvc([*cmd[1:], "--json"], cwd).stdout
                assert "speedup" in out and "dtw_cost_per_frame" in out, (where, out[-2000:])
            elif cmd[:2] == ["espada", "studio"]:
                assert cmd[2:] == ["--dataset", REPO_ID], where
                seed = save_a_seed(project, home)
            elif cmd[:2] == ["dvc", "status"]:
                status = json.loads(_dvc([*cmd[1:], "--json"], cwd).stdout)
                assert list(status) == ["seed_labels"], (where, status)  # the seed, nothing else
            elif cmd[:2] == ["espada", "lineage"]:
                proc = run_cli(*cmd[1:], cwd=cwd)
                text = proc.stdout + proc.stderr
                if "--verify" in cmd:
                    assert "every hash, row count and recorded field matches" in text, (where, text)
                else:
                    assert f"source  {REPO_ID}" in text and "dvc.lock  stage compile" in text, (where, text)
                    assert "labels" in text, "the person's seed is in the chain"
            else:
                raise AssertionError(f"{where}: a command this test does not know; add it here")
    assert repros == 2 and seed is not None
    from tasks.schemas import read_table

    seg = read_table(project / DATA / "05_propagate" / "segments.parquet", "segments").to_pylist()
    assert [(r["start"], r["end"], r["label"]) for r in seg if r["episode_index"] == 1] == seed
