"""The llm seed-labels backend and the VLM summary against a scripted OpenAI-compatible server on 127.0.0.1:
valid answers, invalid JSON, overlapping ranges, out-of-range indices, timeouts, replay, fallback."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tasks.manifest import read_manifest
from tasks.params import GripperParams, RelationsParams, SeedLabelsParams
from tasks.schemas import read_table, write_table
from tasks.seed_labels.chat import LlmConfigError, LlmError
from tasks.seed_labels.llm import (
    AnswerError,
    budgeted_frames,
    build_messages,
    exemplars,
    parse_answer,
    segments_from_answer,
)
from tasks.seed_labels.rules import EpisodeEvidence
from tasks.seed_labels.vlm import parse_summary
from tasks.segments import Segment, check_cover, table_segments
from tests.factories import relations_stage, seed_stage
from tests.tasks.llm_server import Reply, ScriptedServer
from tests.tasks.sim_fixtures import write_oracle, write_v3_dataset

CAM = "observation.images.cam_high"
VALID = json.dumps(
    {
        "segments": [
            {"start": 0, "end": 50, "label": "casual"},
            {"start": 50, "end": 90, "label": "precision"},
            {"start": 90, "end": 150, "label": "casual"},
        ]
    }
)
SUMMARY: dict[str, Any] = {
    "task": "pick up the yellow bottle",
    "objects": ["yellow bottle"],
    "steps": [
        {
            "start_frame": 0,
            "end_frame": 150,
            "description": "the left hand reaches for the bottle",
            "interaction": "approach",
        },
        {
            "start_frame": 150,
            "end_frame": 392,
            "description": "the hand grasps and lifts it",
            "interaction": "manipulation",
        },
    ],
}


@pytest.fixture(autouse=True)
def _no_endpoint_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for k in ("ESPADA_LLM_BASE_URL", "OPENAI_BASE_URL", "ESPADA_LLM_MODEL", "ESPADA_VLM_MODEL", "ESPADA_VLM"):
        monkeypatch.delenv(k, raising=False)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2 scripted episodes of 150 frames with world relations (casual approach, slow descent 52..82, ...)."""
    root = write_v3_dataset(tmp_path_factory.mktemp("llm") / "ds", lengths=[150, 150], dim=4)
    write_oracle(root, episodes=2, length=150)
    relations_stage(root, None, root.parent / "rel", RelationsParams(source="world"))
    return root


def llm_params(url: str, **kw: Any) -> SeedLabelsParams:
    llm = {"base_url": url, "model": "scripted-model", "timeout_s": 5.0, **kw.pop("llm", {})}
    return SeedLabelsParams.model_validate({"backend": "llm", "llm": llm, "vlm": {"backend": "none"}, **kw})


def last_user(req: dict[str, Any]) -> str:
    content = req["messages"][-1]["content"]
    return content if isinstance(content, str) else " ".join(p.get("text", "") for p in content)


# -- answers ---------------------------------------------------------------------------------------------
def test_answer_validation_names_what_is_wrong() -> None:
    assert parse_answer(VALID, 150) == [
        Segment(0, 50, "casual"),
        Segment(50, 90, "precision"),
        Segment(90, 150, "casual"),
    ]
    fenced = "Here you go:\n```json\n" + VALID + "\n```"
    assert parse_answer(fenced, 150)[1] == Segment(50, 90, "precision")
    bad = {
        '{"segments": [{"start": 0, "end": 50, "label": "casual"},]}': "not valid JSON",
        '{"segments": [{"start": 0, "end": 60, "label": "casual"}, {"start": 50, "end": 150, "label": "precision"}]}': r"segments\[0\] \[0, 60\) and segments\[1\] \[50, 150\) overlap",
        '{"segments": [{"start": 0, "end": 200, "label": "casual"}]}': r"segments\[0\]\.end: 200 is greater than the maximum of 150",
        '{"segments": [{"start": -3, "end": 20, "label": "casual"}]}': r"segments\[0\]\.start: -3 is less than the minimum of 0",
        '{"segments": [{"start": 30, "end": 30, "label": "casual"}]}': r"empty or reversed",
        '{"segments": [{"start": 50, "end": 60, "label": "casual"}, {"start": 0, "end": 10, "label": "casual"}]}': "not chronological",
        '{"segments": [{"start": 0, "end": 10, "label": "fast"}]}': r"'fast' is not one of \['precision', 'casual'\]",
        '{"segments": []}': r"should be non-empty|is too short",
        '{"ranges": []}': "'segments' is a required property",
    }
    for text, msg in bad.items():
        with pytest.raises(AnswerError, match=msg):
            parse_answer(text, 150)


def ramp_evidence(T: int = 120) -> EpisodeEvidence:
    t = np.arange(T, dtype=float)
    r = np.abs(np.sin(t / 17.0)) * 0.3 + 0.01 + 1e-7 * t
    pos = np.stack(
        [np.stack([r, np.zeros(T), np.ones(T)], 1), np.stack([np.zeros(T), np.zeros(T), np.ones(T)], 1)], 1
    )
    return EpisodeEvidence(T, 30.0, (("g", "o"),), r[:, None], ("g", "o"), pos)


def test_token_budget_sampling_compaction_and_reduction() -> None:
    ev = ramp_evidence(120)
    frames, text, stats = budgeted_frames(ev, 2000, 3)
    assert len(text) <= 2000 and frames[0] == 0 and frames[-1] == 119
    steps = np.diff(frames)
    assert steps.max() - steps.min() <= 1  # evenly spaced
    assert " " not in text and "\n" not in text
    # no float keeps more than 3 decimals
    assert all(len(x.split(".")[1]) <= 3 for x in __import__("re").findall(r"\d+\.\d+", text))
    more, text2, _ = budgeted_frames(ev, 6000, 3)
    assert len(more) > len(frames) and len(text2) <= 6000
    # one more frame would not have fitted: the search finds the largest set under the budget
    from tasks.seed_labels.llm import compact_json, frame_record
    from tasks.video import evenly_spaced

    bigger = compact_json([frame_record(ev, t) for t in evenly_spaced(120, len(frames) + 1)], 3)
    assert len(bigger) > 2000
    assert stats["frames_sent"] == len(frames) and stats["data_chars"] == len(text)
    assert (
        0.3 < stats["compaction_reduction"] < 1 and stats["total_reduction"] > stats["compaction_reduction"]
    )
    assert stats["compaction_reduction_vs_indented"] > stats["compaction_reduction"]
    sent = [frame_record(ev, t) for t in frames]
    assert stats["data_chars_verbose"] == len(json.dumps(sent))  # the baseline: json.dumps defaults
    everything, _, st_all = budgeted_frames(ev, 10**7, 3)
    assert everything == list(range(120)) and st_all["total_reduction"] == pytest.approx(
        st_all["compaction_reduction"]
    )


def test_prompt_holds_summary_exemplars_hints_and_data() -> None:
    ev = ramp_evidence(60)
    msgs, stats = build_messages(ev, 3, "pick the cube", SUMMARY, SeedLabelsParams())
    user = msgs[1]["content"]
    for needle in (
        "TASK: pick the cube",
        "the left hand reaches for the bottle",
        "L_min=8",
        "G_min=5",
        "near-contact plateau",
        '"answer":{"segments"',
        "DATA",
        '"relations_3d":{"g|o"',
        "[start, end)",
    ):
        assert needle in user
    assert stats["prompt_chars"] == len(msgs[0]["content"]) + len(user)
    shots = exemplars(3)
    assert [s["answer"]["segments"][1]["label"] for s in shots if len(s["answer"]["segments"]) > 1] == [
        "precision",
        "precision",
    ]
    plateau = shots[0]["frames"][5]  # frame 25, inside the plateau of the first exemplar
    assert plateau["t"] == 25 and plateau["relations_3d"]["gripper|object"] < 0.05


def test_uncovered_frames_are_filled_like_rules() -> None:
    ev = ramp_evidence(60)
    segs, _, uncovered = segments_from_answer(
        ev, [Segment(0, 20, "casual"), Segment(30, 50, "casual")], SeedLabelsParams().rules
    )
    assert (
        segs == [Segment(0, 60, "casual")] and uncovered == 20
    )  # same label across the gap; the tail extends it
    segs, _, _ = segments_from_answer(ev, [Segment(10, 40, "precision")], SeedLabelsParams().rules)
    assert segs == [Segment(0, 60, "precision")]
    segs, _, _ = segments_from_answer(
        ev, [Segment(0, 25, "casual"), Segment(35, 60, "precision")], SeedLabelsParams().rules
    )
    check_cover(segs, 60)
    assert [s.label for s in segs] == ["casual", "precision"] and 25 <= segs[0].end <= 35


def test_summary_validation() -> None:
    assert parse_summary(json.dumps(SUMMARY), 393).steps[1].interaction == "manipulation"
    wrong = {**SUMMARY, "steps": list(reversed(SUMMARY["steps"]))}
    with pytest.raises(ValueError, match="not chronological"):
        parse_summary(json.dumps(wrong), 393)
    with pytest.raises(ValueError, match=r"the episode has frames 0\.\.199"):
        parse_summary(json.dumps(SUMMARY), 200)
    with pytest.raises(ValueError, match="interaction"):
        parse_summary(
            json.dumps({**SUMMARY, "steps": [{**SUMMARY["steps"][0], "interaction": "dance"}]}), 393
        )
    with pytest.raises(ValueError, match="not valid JSON"):
        parse_summary("the robot picks up a bottle", 393)


# -- the stage against the scripted server -----------------------------------------------------------------
def test_valid_answer_is_used_logged_and_hashed(synthetic: Path, tmp_path: Path) -> None:
    rel = synthetic.parent / "rel"
    with ScriptedServer() as srv:
        srv.script = [Reply(VALID)]
        man = seed_stage(synthetic, rel, tmp_path / "s", llm_params(srv.url), GripperParams())
    t = read_table(tmp_path / "s" / "segments.parquet", "segments")
    assert set(t.column("source").to_pylist()) == {"llm"}
    assert table_segments(t)[0] == parse_answer(VALID, 150)
    lines = [json.loads(x) for x in (tmp_path / "s" / "llm_exchanges.jsonl").read_text().splitlines()]
    assert (
        len(lines) == 1
        and lines[0]["valid"]
        and lines[0]["answer"] == VALID
        and lines[0]["model"] == "scripted-model"
    )
    assert man.backend["name"] == "llm" and man.backend["model"] == "scripted-model"
    assert man.backend["prompt_sha256"] == lines[0]["prompt_sha256"] and man.backend["fallback"] is None
    assert srv.requests[0]["response_format"] == {"type": "json_object"}
    assert srv.requests[0]["messages"] == lines[0]["request"]["messages"]
    assert {o.path for o in read_manifest(tmp_path / "s").outputs} == {
        "segments.parquet",
        "llm_exchanges.jsonl",
    }
    prompt = man.metrics["episodes"]["0"]["prompt"]
    assert prompt["frames_total"] == 150 and prompt["compaction_reduction"] > 0.3


@pytest.mark.parametrize(
    ("bad", "error"),
    [
        ('{"segments": [{"start": 0, "end": 50, "label": "casual"}', "not valid JSON"),
        (
            '{"segments": [{"start": 0, "end": 90, "label": "casual"}, {"start": 50, "end": 150, "label": "precision"}]}',
            "overlap",
        ),
        ('{"segments": [{"start": 0, "end": 400, "label": "casual"}]}', "greater than the maximum of 150"),
    ],
)
def test_invalid_answers_are_retried_with_the_validation_error(
    synthetic: Path, tmp_path: Path, bad: str, error: str
) -> None:
    with ScriptedServer() as srv:
        srv.script = [Reply(bad), Reply(VALID)]
        man = seed_stage(
            synthetic, synthetic.parent / "rel", tmp_path / "s", llm_params(srv.url), GripperParams()
        )
    assert len(srv.requests) == 2
    retry = srv.requests[1]["messages"]
    assert retry[-2] == {"role": "assistant", "content": bad} and error in retry[-1]["content"]
    assert retry[:2] == srv.requests[0]["messages"]
    ep = man.metrics["episodes"]["0"]
    assert ep["attempts"] == 2 and error in ep["errors"][0] and man.backend["name"] == "llm"
    lines = [json.loads(x) for x in (tmp_path / "s" / "llm_exchanges.jsonl").read_text().splitlines()]
    assert [x["valid"] for x in lines] == [False, True] and error in lines[0]["validation_error"]


def test_final_failure_falls_back_to_rules_and_says_so(synthetic: Path, tmp_path: Path) -> None:
    rel = synthetic.parent / "rel"
    rules = seed_stage(synthetic, rel, tmp_path / "r", SeedLabelsParams(), GripperParams())
    with ScriptedServer() as srv:
        srv.script = [Reply("no idea")]
        man = seed_stage(
            synthetic, rel, tmp_path / "s", llm_params(srv.url, llm={"max_attempts": 2}), GripperParams()
        )
    assert len(srv.requests) == 2
    t = read_table(tmp_path / "s" / "segments.parquet", "segments")
    assert set(t.column("source").to_pylist()) == {"rules"}
    assert table_segments(t) == table_segments(read_table(tmp_path / "r" / "segments.parquet", "segments"))
    assert (
        man.backend["name"] == "rules"
        and man.backend["requested"] == "llm"
        and man.backend["fallback"] == "rules"
    )
    assert "no valid answer" in man.backend["reason"] and "not valid JSON" in man.backend["reason"]
    assert man.metrics["episodes"]["0"]["fallback"] == "rules" and rules.backend["name"] == "rules"
    assert len((tmp_path / "s" / "llm_exchanges.jsonl").read_text().splitlines()) == 2


def test_timeouts_fail_clearly_when_fallback_is_fail(synthetic: Path, tmp_path: Path) -> None:
    with ScriptedServer() as srv:
        srv.script = [Reply(VALID, delay=1.5)]
        p = llm_params(srv.url, llm={"timeout_s": 0.3, "max_attempts": 2}, llm_fallback="fail")
        with pytest.raises(
            LlmError, match=r"no valid answer .* after 2 attempt\(s\): attempt 1: APITimeoutError"
        ):
            seed_stage(synthetic, synthetic.parent / "rel", tmp_path / "s", p, GripperParams())
    assert not (tmp_path / "s").exists()  # nothing published; the exchanges are kept for the audit
    (kept,) = (tmp_path / ".runs" / "s" / "failed").glob("*llm_exchanges.jsonl")
    lines = [json.loads(x) for x in kept.read_text().splitlines()]
    assert len(lines) == 2 and all(x["answer"] is None and "Timeout" in x["error"] for x in lines)


def test_http_errors_are_retried(synthetic: Path, tmp_path: Path) -> None:
    with ScriptedServer() as srv:
        srv.script = [Reply(status=500), Reply(VALID)]
        man = seed_stage(
            synthetic, synthetic.parent / "rel", tmp_path / "s", llm_params(srv.url), GripperParams()
        )
    assert man.backend["name"] == "llm" and "InternalServerError" in man.metrics["episodes"]["0"]["errors"][0]


def test_a_run_replays_from_its_exchange_cache_offline(synthetic: Path, tmp_path: Path) -> None:
    rel = synthetic.parent / "rel"
    with ScriptedServer() as srv:
        srv.script = [Reply("not json"), Reply(VALID)]
        first = seed_stage(synthetic, rel, tmp_path / "a", llm_params(srv.url), GripperParams())
    # the server is gone: offline replay must reproduce the run from the cache alone
    p = llm_params("http://127.0.0.1:9/v1", llm={"replay": str(tmp_path / "a"), "offline": True})
    again = seed_stage(synthetic, rel, tmp_path / "b", p, GripperParams())
    a = read_table(tmp_path / "a" / "segments.parquet", "segments")
    b = read_table(tmp_path / "b" / "segments.parquet", "segments")
    assert (
        table_segments(a) == table_segments(b)
        and again.backend["prompt_sha256"] == first.backend["prompt_sha256"]
    )
    lines = [json.loads(x) for x in (tmp_path / "b" / "llm_exchanges.jsonl").read_text().splitlines()]
    assert [x["cached"] for x in lines] == [True, True] and again.backend["replay"].endswith(
        "llm_exchanges.jsonl"
    )
    # a changed prompt (other rules) misses the cache: offline, that is a failure, not a silent call
    changed = llm_params(
        "http://127.0.0.1:9/v1",
        llm={"replay": str(tmp_path / "a"), "offline": True},
        rules={"l_min": 9},
        llm_fallback="fail",
    )
    with pytest.raises(LlmError, match="not in the replay cache"):
        seed_stage(synthetic, rel, tmp_path / "c", changed, GripperParams())


def test_missing_configuration_fails_before_any_work(
    synthetic: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import tasks.seed_labels.stage as stage

    monkeypatch.setattr(
        stage, "load_evidence", lambda *a, **k: pytest.fail("worked before checking the config")
    )
    rel = synthetic.parent / "rel"
    with pytest.raises(
        LlmConfigError, match=r"seed_labels.llm.base_url in params.yaml or ESPADA_LLM_BASE_URL"
    ):
        seed_stage(synthetic, rel, tmp_path / "s", SeedLabelsParams(backend="llm"), GripperParams())
    p = SeedLabelsParams.model_validate({"backend": "llm", "llm": {"base_url": "http://127.0.0.1:9/v1"}})
    with pytest.raises(LlmConfigError, match=r"seed_labels.llm.model in params.yaml or ESPADA_LLM_MODEL"):
        seed_stage(synthetic, rel, tmp_path / "s", p, GripperParams())
    monkeypatch.setenv("ESPADA_LLM_MODEL", "m")
    p = SeedLabelsParams.model_validate(
        {"backend": "llm", "llm": {"base_url": "http://127.0.0.1:9/v1"}, "vlm": {"backend": "internvl"}}
    )
    with pytest.raises(FileNotFoundError, match=r"vlm weights: .*seed_labels.vlm.model.*ESPADA_VLM"):
        seed_stage(synthetic, rel, tmp_path / "s", p, GripperParams())
    assert not (tmp_path / "s").exists()


def test_no_relations_falls_back_to_rules(synthetic: Path, tmp_path: Path) -> None:
    man = seed_stage(synthetic, None, tmp_path / "s", llm_params("http://127.0.0.1:9/v1"), GripperParams())
    assert man.backend["name"] == "rules" and "needs relations" in man.backend["reason"]
    assert man.backend["input"] == "proprioception"


# -- with the VLM summary, on real G1 frames -------------------------------------------------------------
@pytest.fixture(scope="module")
def g1_relations(g1_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Relations of G1 episode 1 from a scripted tracks table (a hand closing on a bottle, then holding it)."""
    d = tmp_path_factory.mktemp("g1rel")
    T = 393
    t = np.arange(T)
    hand_u = np.where(t < 150, 100 + (400 - 100) * t / 150, 400.0)
    rows: dict[str, list[Any]] = {
        k: []
        for k in (
            "episode_index",
            "frame_index",
            "camera",
            "entity",
            "track_id",
            "centroid_u",
            "centroid_v",
            "depth",
            "score",
            "source",
        )
    }
    for f in range(T):
        for tid, (name, u) in enumerate((("left_gripper", hand_u[f]), ("bottle", 410.0))):
            for k, v in zip(
                rows, (1, f, CAM, name, tid, float(u), 240.0, 1.0, 1.0, "grounded_sam2"), strict=True
            ):
                rows[k].append(v)
    write_table(rows, d / "tracks" / "tracks.parquet", "tracks")
    relations_stage(g1_root, d / "tracks", d / "rel", RelationsParams(source="camera", fov_deg=90.0))
    return d / "rel"


def vlm_reply(body: dict[str, Any]) -> str:
    """A summary when the request carries images (the VLM call), else the segments (the LLM call)."""
    content = body["messages"][0]["content"]
    if isinstance(content, list) and any(p.get("type") == "image_url" for p in content):
        return json.dumps(SUMMARY)
    return json.dumps(
        {
            "segments": [
                {"start": 0, "end": 140, "label": "casual"},
                {"start": 140, "end": 393, "label": "precision"},
            ]
        }
    )


def test_vlm_summary_from_real_frames_goes_into_the_llm_prompt(
    g1_root: Path, g1_relations: Path, tmp_path: Path
) -> None:
    with ScriptedServer() as srv:
        srv.script = [Reply("not a summary"), Reply(respond=vlm_reply)]
        p = llm_params(srv.url, seed_episode=1, vlm={"backend": "openai", "frames": 6, "image_size": 128})
        man = seed_stage(g1_root, g1_relations, tmp_path / "s", p, GripperParams(dims=tuple(range(14, 26))))
    vlm_requests = [r for r in srv.requests if isinstance(r["messages"][0]["content"], list)]
    assert len(vlm_requests) == 2  # an invalid summary, retried with its error
    content = vlm_requests[0]["messages"][0]["content"]
    images = [p for p in content if p["type"] == "image_url"]
    assert len(images) == 6 and images[0]["image_url"]["url"].startswith("data:image/jpeg;base64,")
    assert (
        "Pick up the yellow bottle" in content[0]["text"]
        and '"r_t":{"left_gripper|bottle"' in content[1]["text"]
    )
    assert vlm_requests[1]["messages"][-1]["content"].startswith("Your answer is invalid: not valid JSON")
    llm_request = next(r for r in srv.requests if isinstance(r["messages"][0]["content"], str))
    assert "the hand grasps and lifts it" in last_user(llm_request)
    saved = json.loads((tmp_path / "s" / "vlm_summary.json").read_text())["summaries"][0]
    assert saved["episode"] == 1 and saved["camera"] == CAM and saved["summary"] == SUMMARY
    assert saved["frames"] == [0, 78, 157, 235, 314, 392]
    lines = [json.loads(x) for x in (tmp_path / "s" / "llm_exchanges.jsonl").read_text().splitlines()]
    assert [x["kind"] for x in lines] == ["vlm", "vlm", "llm"]
    stored = next(p for p in lines[0]["request"]["messages"][0]["content"] if p["type"] == "image_url")
    assert stored["image_url"]["url"].startswith("sha256:")  # images hashed in the log, not stored
    assert man.backend["name"] == "llm" and man.backend["vlm"]["backend"] == "openai"
    segs = table_segments(read_table(tmp_path / "s" / "segments.parquet", "segments"))[1]
    assert segs == [Segment(0, 140, "casual"), Segment(140, 393, "precision")]
    outputs = {o.path for o in read_manifest(tmp_path / "s").outputs}
    assert outputs == {"segments.parquet", "llm_exchanges.jsonl", "vlm_summary.json"}


def test_internvl_code_path_on_a_tiny_model(g1_root: Path, g1_relations: Path, tmp_path: Path) -> None:
    """A tiny random InternVL runs the local path end to end; its text is no summary, so the stage falls back."""
    from tests.tasks.perception_fixtures import save_tiny_internvl

    folder = save_tiny_internvl(tmp_path / "internvl")
    with ScriptedServer() as srv:
        srv.script = [Reply(VALID)]
        p = llm_params(
            srv.url,
            seed_episode=1,
            vlm={
                "backend": "internvl",
                "model": str(folder),
                "frames": 4,
                "image_size": 64,
                "max_new_tokens": 16,
                "max_attempts": 2,
                "device": "cpu",
                "dtype": "float32",
            },
        )
        man = seed_stage(g1_root, g1_relations, tmp_path / "s", p, GripperParams(dims=tuple(range(14, 26))))
        assert srv.requests == []  # the LLM is never asked without a valid summary
    lines = [json.loads(x) for x in (tmp_path / "s" / "llm_exchanges.jsonl").read_text().splitlines()]
    assert [x["kind"] for x in lines] == ["vlm", "vlm"] and all(isinstance(x["answer"], str) for x in lines)
    assert lines[0]["model"] == str(folder) and lines[0]["request"]["messages"][0]["content"][2][
        "image"
    ].startswith("sha256:")
    assert lines[1]["request"]["messages"][-1]["role"] == "user"  # the retry carries the validation error
    assert man.backend["name"] == "rules" and man.backend["fallback"] == "rules"
    assert "no valid VLM summary after 2 attempt(s)" in man.backend["reason"]


# -- doctor and the prompt preview ------------------------------------------------------------------------
def test_doctor_reports_weights_gpu_and_endpoints(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from tasks.params import Params
    from tasks.tracks.doctor import diagnose

    for k in ("ESPADA_GROUNDING_DINO", "ESPADA_SAM2", "ESPADA_DEPTH"):
        monkeypatch.delenv(k, raising=False)
    (tmp_path / "gd").mkdir()
    (tmp_path / "gd" / "config.json").write_text("{}")
    monkeypatch.setenv("ESPADA_GROUNDING_DINO", str(tmp_path / "gd"))
    with ScriptedServer() as srv:
        p = Params.model_validate(
            {
                "tracks": {
                    "backend": "grounded_sam2",
                    "grounded_sam2": {"segmenter": str(tmp_path / "none")},
                },
                "seed_labels": {
                    "backend": "llm",
                    "llm": {"base_url": srv.url, "model": "scripted-model"},
                    "vlm": {"backend": "openai", "model": "other-model"},
                },
            }
        )
        checks = {c.backend: c for c in diagnose(p)}
    gs = checks["tracks.grounded_sam2"]
    assert gs.selected and not gs.ready
    assert any(d.startswith("grounding_dino weights: ") and "(from env)" in d for d in gs.details)
    assert any("none (from tracks.grounded_sam2.segmenter) is not a folder" in d for d in gs.details)
    assert any("depth weights: not configured (tracks.depth.model or $ESPADA_DEPTH)" in d for d in gs.details)
    assert any("CUDA" in d or "GPU" in d for d in gs.details)
    assert (
        checks["seed_labels.llm"].ready
        and "reachable, model 'scripted-model'" in checks["seed_labels.llm"].details[0]
    )
    vlm = checks["seed_labels.vlm.openai"]
    assert not vlm.ready and "'other-model' is not listed" in vlm.details[0]
    assert checks["seed_labels.rules"].ready and not checks["seed_labels.rules"].selected
    down = Params.model_validate(
        {"seed_labels": {"llm": {"base_url": "http://127.0.0.1:9/v1", "model": "m"}}}
    )
    llm = next(c for c in diagnose(down, probe_timeout_s=1.0) if c.backend == "seed_labels.llm")
    assert not llm.ready and "not reachable" in llm.details[0]


def test_cli_doctor_and_llm_prompt(synthetic: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from flows.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["doctor", "--json"])
    assert res.exit_code == 0, res.output
    assert {c["backend"] for c in json.loads(res.stdout)} >= {
        "tracks.oracle",
        "tracks.grounded_sam2",
        "seed_labels.llm",
    }
    params = tmp_path / "params.yaml"
    params.write_text("seed_labels:\n  backend: llm\n  llm:\n    char_budget: 3000\n")
    assert (
        runner.invoke(app, ["doctor", "--params", str(params), "--strict"]).exit_code == 1
    )  # llm selected, no endpoint
    res = runner.invoke(
        app,
        [
            "llm-prompt",
            "--dataset",
            str(synthetic),
            "--relations",
            str(synthetic.parent / "rel"),
            "--params",
            str(params),
            "--json",
            "--out",
            str(tmp_path / "prompt.json"),
        ],
    )
    assert res.exit_code == 0, res.output
    stats = json.loads(res.stdout)
    assert stats["frames_total"] == 150 and stats["data_chars"] <= 3000 and stats["frames_sent"] < 150
    messages = json.loads((tmp_path / "prompt.json").read_text())
    assert [m["role"] for m in messages] == ["system", "user"] and len(messages[1]["content"]) == stats[
        "prompt_chars"
    ] - len(messages[0]["content"])


def test_cli_seed_labels_llm_failure_is_one_clear_message(synthetic: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from flows.cli import app

    params = tmp_path / "params.yaml"
    params.write_text(
        "seed_labels:\n  backend: llm\n  llm_fallback: fail\n  vlm: {backend: none}\n"
        "  llm: {base_url: 'http://127.0.0.1:9/v1', model: m, max_attempts: 1, timeout_s: 2}\n"
    )
    res = CliRunner().invoke(
        app,
        [
            "stage",
            "seed_labels",
            "--dataset",
            str(synthetic),
            "--out",
            str(tmp_path / "s"),
            "--relations",
            str(synthetic.parent / "rel"),
            "--params",
            str(params),
        ],
    )
    assert res.exit_code == 2 and "no valid answer" in res.output and "APIConnectionError" in res.output
    assert "Traceback" not in res.output and not (tmp_path / "s").exists()
    assert list((tmp_path / ".runs" / "s" / "failed").glob("*llm_exchanges.jsonl"))
