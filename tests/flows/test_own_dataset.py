"""The README's "Using it on your own dataset" walkthrough, command by command, on the real G1 subset.

The commands are read from the README's code block itself, so the section and this test cannot drift
apart. The dataset sits where lerobot keeps it (``HF_LEROBOT_HOME/my-lab/g1_pick_bottle``) and is named
by its repo id. What differs from a person at a terminal: the studio runs with ``--port 0 --no-open``
and the test saves the seed through the page's own HTTP call; ``lerobot-train`` runs the command the
run printed with a tiny ACT for two CPU steps appended; ``espada push`` has the hub's network calls
replaced (tests/flows/hub_fakes.py).
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest
from typer.testing import CliRunner

from flows.cli import app
from tasks.manifest import read_manifest
from tasks.schemas import read_table
from tests.factories import TINY_ACT_TRAIN
from tests.flows.conftest import ESPADA, TINY_PARAMS, make_project, project_env, run_cli
from tests.flows.hub_fakes import fake_hub

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
REPO_ID = "my-lab/g1_pick_bottle"
CAM = "observation.images.cam_high"


def walkthrough() -> list[list[str]]:
    """The commands of the README section's first code block, one per line, comments dropped."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Using it on your own dataset", 1)[1].split("\n## ", 1)[0]
    block = section.split("```bash\n", 1)[1].split("```", 1)[0]
    commands = []
    for line in block.splitlines():
        line = line.split(" #", 1)[0].strip()
        if line and not line.startswith("#"):
            commands.append(shlex.split(line))
    return commands


def labels_of(table: Path, episode: int) -> list[tuple[int, int, str]]:
    seg = read_table(table, "segments").to_pylist()
    return [(r["start"], r["end"], r["label"]) for r in seg if r["episode_index"] == episode]


def test_the_readme_walkthrough_from_a_repo_id_to_a_trained_policy_and_a_push(
    tmp_path: Path, g1_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    commands = walkthrough()
    heads = [c[:2] if c[0] == "espada" else c[:1] for c in commands]
    assert heads == [
        ["export"],
        ["espada", "info"],
        ["espada", "run"],
        ["espada", "studio"],
        ["espada", "run"],
        ["lerobot-train"],
        ["espada", "push"],
    ], f"the README's walkthrough changed: {heads}; update this test with it"
    home = tmp_path / "lerobot-home"
    shutil.copytree(g1_root, home / REPO_ID)
    project = make_project(tmp_path / "project", TINY_PARAMS)
    env = {"HF_LEROBOT_HOME": str(home), "PREFECT_API_URL": ""}
    data = project / "data" / "g1_pick_bottle"
    printed: str | None = None

    for cmd in commands:
        if cmd[0] == "export":
            assert cmd[1].startswith("HF_LEROBOT_HOME="), cmd  # the test's own HF_LEROBOT_HOME stands in
        elif cmd[:2] == ["espada", "info"]:
            proc = run_cli(*cmd[1:], "--json", cwd=project, env=env)
            summary = json.loads(proc.stdout)
            assert summary["episodes"] == 10 and summary["fps"] == 30
            assert 3 in summary["missing_videos"][CAM] and 1 not in summary["missing_videos"][CAM]
        elif cmd[:2] == ["espada", "run"]:
            proc = run_cli(*cmd[1:], "--json", cwd=project, env=env, timeout=900)
            record = json.loads(proc.stdout)
            assert record["origin"]["repo_id"] == REPO_ID and record["episodes"] == [1, 2]
            compiled = Path(record["final"])
            info = json.loads((compiled / "meta" / "info.json").read_text())
            assert CAM in info["features"], "the compiled dataset lost its camera"
            assert info["features"]["source_episode_index"]["dtype"] == "int64"
            man = read_manifest(compiled)
            assert man.inputs[0].origin and man.inputs[0].origin["repo_id"] == REPO_ID
            found = [ln for ln in proc.stderr.splitlines() if ln.startswith("train with: ")]
            assert found, proc.stderr[-3000:]
            printed = found[-1].removeprefix("train with: ")
            if "--propagate.rho=0.1" in cmd:  # the second run: after the studio saved a seed
                seed_table = data / "labels" / "seed" / "segments.parquet"
                mine = labels_of(seed_table, 1)
                assert labels_of(data / "04_seed_labels" / "segments.parquet", 1) == mine
                assert labels_of(data / "05_propagate" / "segments.parquet", 1) == mine
                assert read_manifest(data / "05_propagate").params["propagate"]["rho"] == 0.1
        elif cmd[:2] == ["espada", "studio"]:
            studio = subprocess.Popen(
                [ESPADA, *cmd[1:], "--port", "0", "--no-open"],
                cwd=project,
                env=project_env(project, env),
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                start_new_session=True,
            )
            try:
                url = token = None
                assert studio.stdout is not None
                for line in studio.stdout:
                    if m := re.search(r"open (http://127\.0\.0\.1:\d+/)\?token=(\w+)", line):
                        url, token = m.group(1), m.group(2)
                        break
                assert url and token, "the studio did not print its address with its token"
                auth = {"Authorization": f"token {token}"}  # what the printed address's cookie carries
                episode = json.loads(
                    urllib.request.urlopen(
                        urllib.request.Request(f"{url}api/episode/1", headers=auth), timeout=60
                    ).read()
                )
                n = episode["length"]
                body = {
                    "mode": "seed",
                    "segments": [
                        {"start": 0, "end": n // 3, "label": "casual"},
                        {"start": n // 3, "end": 2 * n // 3, "label": "precision"},
                        {"start": 2 * n // 3, "end": n, "label": "casual"},
                    ],
                }
                req = urllib.request.Request(
                    f"{url}api/labels/1",
                    data=json.dumps(body).encode(),
                    headers={"Content-Type": "application/json", **auth},
                )
                saved = json.loads(urllib.request.urlopen(req, timeout=60).read())
                assert saved["seeds"] == [1]
            finally:
                studio.send_signal(signal.SIGINT)
                studio.wait(timeout=60)
        elif cmd[0] == "lerobot-train":
            assert printed is not None
            args = shlex.split(printed)
            assert args[0] == "lerobot-train" and any(a.startswith("--dataset.root=") for a in args)
            train = [str(Path(sys.executable).with_name("lerobot-train")), *args[1:], *TINY_ACT_TRAIN]
            train.append(f"--output_dir={tmp_path / 'train'}")
            proc = subprocess.run(
                train,
                cwd=project,
                env=project_env(project, env),
                capture_output=True,
                text=True,
                timeout=900,
                check=False,
            )
            out = proc.stdout + proc.stderr
            assert proc.returncode == 0, out[-4000:]
            assert "step:2" in out.replace(" ", "") or "End of training" in out
        elif cmd[:2] == ["espada", "push"]:
            hub = fake_hub(monkeypatch)
            monkeypatch.chdir(project)
            res = CliRunner().invoke(app, cmd[1:])
            assert res.exit_code == 0, res.output
            assert [c[0] for c in hub.calls][:2] == ["create_repo", "upload_folder"]
            assert hub.calls[0][1]["repo_id"] == f"{REPO_ID}_espada"  # the source's namespace kept
            (card,) = hub.cards
            assert REPO_ID in card and read_manifest(data / "06_compile").sha256 in card
            assert "license: mit" in card  # the source's LICENSE, not a default
