"""The stage table against the stage functions, dvc.yaml and the planner; a user dataset end to end."""

from __future__ import annotations

import inspect
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from flows.stages import CALLS, ORDER, SPECS, SRC

from flows.dvc import dvc_yaml, render_dvc_yaml
from flows.pipeline import plan_stages, shard_episodes
from flows.tasks import combine_metrics
from tasks.params import Params, load_params

ROOT = Path(__file__).resolve().parents[2]


def test_every_stage_function_accepts_what_the_flow_passes(tmp_path: Path) -> None:
    params = Params()
    for name in ORDER:
        spec = SPECS[name]
        fn = spec.resolve()
        args = CALLS[name]({k: tmp_path for k in spec.inputs}, tmp_path, spec.sections(params))
        if spec.shardable:
            args["episodes"] = [0]
        inspect.signature(fn).bind(**args)
        for code in spec.code_paths():
            assert code.exists(), f"{name}: code path {code} does not exist"


def test_committed_dvc_yaml_is_generated_from_the_stage_table() -> None:
    assert (ROOT / "dvc.yaml").read_text() == render_dvc_yaml(load_params(ROOT / "params.yaml")), (
        "dvc.yaml is stale: run `espada dvc-yaml`"
    )
    stages = dvc_yaml(load_params(ROOT / "params.yaml"))["stages"]
    assert stages["propagate"]["params"] == ["propagate"]
    assert stages["seed_labels"]["params"] == ["seed_labels", "propagate.gripper"]
    assert (
        "data/04_seed_labels" in stages["propagate"]["deps"]
        and "tasks/propagate" in stages["propagate"]["deps"]
    )
    assert all(s["cmd"].startswith(f"espada stage {n} ") for n, s in stages.items())
    assert all(s["outs"] == [f"data/{SPECS[n].folder}"] for n, s in stages.items())
    for name in stages:
        for dep in stages[name]["deps"]:
            assert dep.startswith("data/") or (SRC / dep).exists()


def test_plan_skips_what_cannot_run(tmp_path: Path) -> None:
    default = plan_stages(None, Params())
    assert default["sample"] is None and default["relations"] is None
    assert "world" in (default["tracks"] or "")
    camera = Params.model_validate({"relations": {"source": "camera"}})
    assert "render: top" in (plan_stages(None, camera)["tracks"] or "")
    rendered = Params.model_validate({"relations": {"source": "camera"}, "sample": {"render": "top"}})
    assert plan_stages(None, rendered)["tracks"] is None and plan_stages(None, rendered)["relations"] is None
    user = tmp_path / "user"
    (user / "meta").mkdir(parents=True)
    plan = plan_stages(user, Params())
    assert plan["sample"] and plan["tracks"] and plan["relations"]
    assert plan["seed_labels"] is None and plan["propagate"] is None and plan["compile"] is None
    (user / "sim").mkdir()
    pq.write_table(pa.table({"camera": ["world", "world"]}), user / "sim" / "oracle.parquet")
    assert plan_stages(user, Params())["relations"] is None


def test_shards_are_contiguous_and_cover_every_episode() -> None:
    assert shard_episodes([4, 0, 1, 2, 3], 2) == [(0, 1, 2), (3, 4)]
    assert shard_episodes([7], 4) == [(7,)]
    assert [e for s in shard_episodes(list(range(11)), 3) for e in s] == list(range(11))


def test_shard_metrics_combine() -> None:
    m = combine_metrics(
        [
            {"episodes": 2, "frames": 100, "precision_fraction": 0.5, "seconds": 1.0},
            {"episodes": 1, "frames": 300, "precision_fraction": 0.1, "seconds": 2.0},
        ]
    )
    assert m["episodes"] == 3 and m["frames"] == 400 and m["seconds"] == 3.0 and m["shards"] == 2
    assert m["precision_fraction"] == pytest.approx((0.5 * 100 + 0.1 * 300) / 400)
