"""``espada evaluate replay``: open-loop replay of compiled replicas in the sample's own simulator."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from tasks.errors import InputError, MissingInputError
from tasks.evaluate.replay import ReplayConfig, ReplayError, check_reproduces, load_sample, replay_episode
from tasks.evaluate.replay_report import run_replay
from tasks.params import Params, SampleParams
from tests.factories import make_v3_dataset, params_with, run


@pytest.fixture(scope="module")
def sample(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "sample"
    run("sample", out, params_with(sample=SampleParams(task="insertion", episodes=2)))
    return out


def test_the_source_actions_replay_to_the_recorded_states_and_succeed(sample: Path) -> None:
    task, eps = load_sample(sample)
    assert task == "insertion" and len(eps) == 2
    assert check_reproduces(task, eps[0]) < 0.05
    rows = replay_episode(task, eps[0], [ReplayConfig("original", "truth", 1, 1)])
    assert len(rows) == 1 and rows[0]["success"] and rows[0]["steps"] == 400
    assert rows[0]["path"] < 1.0  # mm: the replay follows the demonstration's tool points
    assert rows[0]["frames_precision"] + rows[0]["frames_casual"] == 400


def test_a_wrong_initial_state_is_detected(sample: Path) -> None:
    task, eps = load_sample(sample)
    ep = eps[0]
    ep.pose = ep.pose + np.r_[0.05, 0.0, 0.0, np.zeros(4), 0.05, 0.0, 0.0, np.zeros(4)]
    with pytest.raises(ReplayError, match="episode 0: replaying its actions"):
        check_reproduces(task, ep)


def test_compressed_replicas_are_all_replayed(sample: Path) -> None:
    task, eps = load_sample(sample)
    rows = replay_episode(
        task, eps[1], [ReplayConfig("u3", "truth", 3, 3), ReplayConfig("l3", "truth", 3, 3, "lead", 2)]
    )
    assert [r["config"] for r in rows] == ["u3"] * 3 + ["l3"] * 3
    assert sorted(r["replica"] for r in rows[:3]) == [0, 1, 2]
    assert all(abs(r["steps"] - 400 / 3) <= len(set(eps[1].labels["truth"].tolist())) * 4 for r in rows)
    assert sum(r["steps"] for r in rows[:3]) == 400  # the three replicas partition the episode
    assert all(r["track"] > 0 for r in rows)


def test_run_replay_publishes_the_table_and_refuses_a_foreign_folder(sample: Path, tmp_path: Path) -> None:
    out = tmp_path / "replay"
    grid = [ReplayConfig("original", "truth", 1, 1), ReplayConfig("uniform2x", "truth", 2, 2)]
    res = run_replay([sample], out, Params(), "espada evaluate replay ...", episodes=1, configs=grid)
    assert {p.name for p in out.iterdir()} >= {
        "replay.csv",
        "replay.md",
        "replay.png",
        "replay.json",
        "README.md",
    }
    with (out / "replay.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert [r["config"] for r in table] == ["original", "uniform2x"]
    assert float(table[0]["success"]) == 1.0 and int(table[1]["replicas"]) == 2
    assert res["facts"][0]["measured_lag"] >= 0
    assert json.loads((out / "replay.json").read_text())["command"] == "espada evaluate replay ..."
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep")
    with pytest.raises(InputError, match="refusing"):
        run_replay([sample], foreign, Params(), "x", episodes=1, configs=grid)
    assert (foreign / "notes.txt").read_text() == "keep"


def test_a_dataset_that_is_not_a_sample_is_refused(tmp_path: Path) -> None:
    ds = make_v3_dataset(tmp_path / "raw", lengths=[10], dim=4)
    with pytest.raises(MissingInputError, match=r"sim/episodes\.json"):
        load_sample(ds)


def test_contact_from_world_relations_replays_as_from_the_oracle(sample: Path, tmp_path: Path) -> None:
    """relations.source: world gives the simulator's own tool points as gripper centers: the relations-source
    contact frames agree with the oracle's on every frame, and their replicas replay alike."""
    from tasks.params import RelationsParams
    from tests.factories import relations_stage

    rel = tmp_path / "rel"
    relations_stage(sample, None, rel, RelationsParams(source="world"))
    task, eps = load_sample(sample, relations=rel, limit=1)
    assert len(eps) == 1 and eps[0].relation_tools is not None
    np.testing.assert_allclose(eps[0].relation_tools, eps[0].tools)
    grid = [
        ReplayConfig("o", "truth", 2, 4, contact=1),
        ReplayConfig("r", "truth", 2, 4, contact=1, contact_source="relations"),
    ]
    rows = replay_episode(task, eps[0], grid)
    o, r = [x for x in rows if x["config"] == "o"], [x for x in rows if x["config"] == "r"]
    assert [x["success"] for x in o] == [x["success"] for x in r] and len(o) == 4
    first = r[0]
    assert first["agree_oracle_only"] == 0 and first["agree_relations_only"] == 0 and first["agree_both"] > 0
    with pytest.raises(InputError, match="needs the relations stage's output"):
        from tasks.evaluate.replay import replay_sample

        replay_sample(sample, grid, episodes=1)
