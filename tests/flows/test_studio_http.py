"""The studio's HTTP side: the token and its cookie, Origin checks, strict request bodies, error statuses,
the leftovers of a killed save, and the command's one-line errors.

Each request here is what a person, a script or another account on the machine would send.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import subprocess
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pyarrow as pa
import pytest

from flows.studio.bodies import MAX_DEPTH, json_depth
from flows.studio.coverage import Coverage
from flows.studio.model import Studio, cost_percentiles, frame_size
from flows.studio.sources import StudioPaths
from tests.flows.studio_support import (
    G1_ENTITIES,
    HAND_LABELS,
    copy_dataset,
    g1_source,
    running_studio,
    write_project,
)

EP1 = [
    {"start": 0, "end": 145, "label": "casual"},
    {"start": 145, "end": 393, "label": "precision"},
]
JSON = {"Content-Type": "application/json"}


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args: Any, **kwargs: Any) -> None:
        return None


OPENER = urllib.request.build_opener(_NoRedirect)


def req(
    url: str, body: Any = None, headers: dict[str, str] | None = None, method: str | None = None
) -> tuple[int, bytes, dict[str, str]]:
    """Status, body and headers of one request (no redirect followed, errors returned, not raised)."""
    data = body if isinstance(body, bytes) or body is None else json.dumps(body).encode()
    r = urllib.request.Request(url, data=data, headers=headers or {}, method=method)
    try:
        with OPENER.open(r, timeout=60) as resp:
            return resp.status, resp.read(), dict(resp.headers)
    except urllib.error.HTTPError as e:
        return e.code, e.read(), dict(e.headers)


def error(resp: tuple[int, bytes, dict[str, str]]) -> str:
    return str(json.loads(resp[1])["error"])


@pytest.fixture(scope="module")
def g1(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return copy_dataset(g1_source(), tmp_path_factory.mktemp("g1") / "g1_pick_bottle", {1})


@pytest.fixture
def project(tmp_path: Path) -> Path:
    return write_project(tmp_path / "project", G1_ENTITIES)


def test_http_api(g1: Path, project: Path) -> None:
    with running_studio(g1, project, truth=HAND_LABELS) as server:
        url, auth = server.url, server.auth_headers()
        assert server.server_address[0] == "127.0.0.1"
        status, body, _ = req(url)
        assert status == 200 and b"ESPADA studio" in body
        status, body, _ = req(url + "static/timeline.js")
        assert status == 200 and b"EspadaTimeline" in body
        assert req(url + "static/../server.py")[0] == 404
        ov = json.loads(req(url + "api/overview", headers=auth)[1])
        assert len(ov["episodes"]) == 10 and ov["seeds"] == []
        assert ov["episodes"][1]["truth"][:3] == [0, 145, 0] and ov["episodes"][1]["video"]
        ep = json.loads(req(url + "api/episode/1", headers=auth)[1])
        assert ep["length"] == 393 and [s["kind"] for s in ep["signals"]] == ["gripper", "gripper", "speed"]
        assert len(ep["signals"][0]["values"]) == 393 and ep["cameras"][0]["video"]
        status, jpg, headers = req(url + "api/frame/1/0/10.jpg", headers=auth)
        assert status == 200 and jpg[:2] == b"\xff\xd8" and headers["content-type"] == "image/jpeg"
        resp = req(url + "api/episode/100", headers=auth)
        assert resp[0] == 400 and "episode 100 does not exist" in error(resp)
        resp = req(url + "api/frame/1/0/393.jpg", headers=auth)
        assert resp[0] == 404 and "frame 393 out of range [0, 393)" in error(resp)
        assert req(url + "api/frame/1/7/0.jpg", headers=auth)[0] == 404
        assert req(url + "api/overview", headers={"Host": "evil.example:80", **auth})[0] == 403
        resp = req(
            url + "api/labels/1", b"mode=seed", {"Content-Type": "application/x-www-form-urlencoded", **auth}
        )
        assert resp[0] == 415 and "application/json" in error(resp)
        assert not server.studio.paths.seed_dir.exists()
        sug = json.loads(req(url + "api/suggest?video=1", headers=auth)[1])
        assert sug["episode"] is None and "no seeds" in sug["reason"]
        assert req(url + "api/jobs/99", headers=auth)[0] == 404
        saved = req(url + "api/labels/1", {"mode": "seed", "segments": EP1}, {**JSON, **auth})
        assert saved[0] == 200 and json.loads(saved[1])["seeds"] == [1]


# -- the token -------------------------------------------------------------------------------------------
GETS = ["api/overview", "api/episode/1", "api/frame/1/0/0.jpg", "api/jobs/1", "api/suggest", "api/keyframes"]
POSTS = ["api/labels/1", "api/propagate", "api/coverage", "api/keyframes", "api/keyframes/delete"]


def test_every_api_route_refuses_a_request_without_the_token(g1: Path, project: Path) -> None:
    with running_studio(g1, project) as server:
        url = server.url
        for path in GETS:
            resp = req(url + path)
            assert resp[0] == 401 and "not signed in" in error(resp), path
            assert req(url + path, headers={"Authorization": "token wrong-token"})[0] == 401, path
            assert (
                req(url + path, headers={"Cookie": f"espada-studio-{server.server_address[1]}=x"})[0] == 401
            )
        for path in POSTS:
            assert req(url + path, {"mode": "seed", "segments": EP1}, JSON)[0] == 401, path
        assert req(url + "api/nothing")[0] == 401  # no route is found without signing in
        assert req(url)[0] == 200  # the page itself (no data) loads, and tells the person to sign in
        assert not server.studio.paths.labels.exists() or not server.studio.paths.seed_dir.exists()
        assert server.studio.jobs.jobs == {}, "nothing was started"


def test_the_printed_address_sets_an_httponly_samesite_strict_cookie(g1: Path, project: Path) -> None:
    with running_studio(g1, project) as server:
        port = server.server_address[1]
        assert server.page_url() == f"http://127.0.0.1:{port}/?token={server.token}"
        assert len(server.token or "") >= 32
        status, _, headers = req(server.page_url())
        assert status == 303 and headers["location"] == "/"
        cookie = headers["set-cookie"]
        attrs = [a.strip().lower() for a in cookie.split(";")]
        assert cookie.startswith(f"espada-studio-{port}={server.token}")
        assert "httponly" in attrs and "samesite=strict" in attrs and "path=/" in attrs
        jar = {"Cookie": cookie.split(";")[0]}
        assert req(server.url + "api/overview", headers=jar)[0] == 200
        wrong = req(server.url + "?token=guess")
        assert wrong[0] == 401 and "set-cookie" not in {k.lower() for k in wrong[2]}
    with running_studio(g1, project) as other:
        assert other.token != server.token, "a fresh token at each start"


NOBODY = 65534
AS_OTHER = ["setpriv", f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups"]
"""Runs a command as another account (``nobody``), the way the probe ran its curl."""


@pytest.mark.skipif(os.geteuid() != 0, reason="running curl as another uid needs root (setpriv)")
@pytest.mark.skipif(not shutil.which("curl") or not shutil.which("setpriv"), reason="needs curl and setpriv")
def test_another_account_cannot_change_the_labels(g1: Path, project: Path) -> None:
    """The probe's command, run as another uid on the same machine: 401, and nothing changes on disk."""
    with running_studio(g1, project) as server:
        seed = server.studio.paths.seed_dir
        whoami = subprocess.run([*AS_OTHER, "id", "-u"], capture_output=True, text=True, check=True)
        assert whoami.stdout.strip() == str(NOBODY) != str(os.getuid())
        assert (
            req(
                server.url + "api/labels/1",
                {"mode": "seed", "segments": EP1},
                {**JSON, **server.auth_headers()},
            )[0]
            == 200
        )
        before = {p.name: p.read_bytes() for p in seed.iterdir()}
        probe = {"mode": "seed", "segments": [{"start": 0, "end": 393, "label": "precision"}]}
        for path, body in (("api/labels/1", probe), ("api/propagate", {}), ("api/overview", None)):
            cmd = ["curl", "-s", "-w", "\n%{http_code}"]
            if body is not None:
                cmd += ["-X", "POST", "-H", "Content-Type: application/json", "--data", json.dumps(body)]
            out = subprocess.run(
                [*AS_OTHER, *cmd, server.url + path], capture_output=True, text=True, timeout=60, check=False
            )
            answer, _, code = out.stdout.rpartition("\n")
            assert code == "401", (path, out.stdout, out.stderr)
            assert "not signed in" in json.loads(answer)["error"]
        assert {p.name: p.read_bytes() for p in seed.iterdir()} == before
        assert server.studio.jobs.active("propagate") is None


def test_no_token_is_for_people_who_know_why(g1: Path, project: Path, tmp_path: Path) -> None:
    from flows.studio.server import make_server

    paths = StudioPaths.make(g1, None, None, project)
    server = make_server(paths, 0, 1, token=None).start()
    try:
        assert server.page_url() == server.url
        assert req(server.url + "api/overview")[0] == 200
        # Origin is still checked
        hostile = {**JSON, "Origin": "http://evil.example"}
        assert req(server.url + "api/labels/1", {"mode": "seed", "segments": EP1}, hostile)[0] == 403
    finally:
        server.shutdown()
        server.server_close()


# -- origin, preflights, content type --------------------------------------------------------------------
def test_cross_origin_changes_and_preflights_are_refused(g1: Path, project: Path) -> None:
    with running_studio(g1, project) as server:
        url, auth = server.url, server.auth_headers()
        own = f"http://127.0.0.1:{server.server_address[1]}"
        for origin in ("http://evil.example", "null", f"http://127.0.0.1:{server.server_address[1] + 1}"):
            resp = req(
                url + "api/labels/1", {"mode": "seed", "segments": EP1}, {**JSON, **auth, "Origin": origin}
            )
            assert resp[0] == 403 and "may not change" in error(resp), origin
            pre = req(
                url + "api/labels/1",
                None,
                {
                    "Origin": origin,
                    "Access-Control-Request-Method": "POST",
                    "Access-Control-Request-Headers": "content-type",
                },
                "OPTIONS",
            )
            assert pre[0] == 403 and not any(k.lower().startswith("access-control-") for k in pre[2]), origin
        assert not server.studio.paths.seed_dir.exists()
        pre = req(
            url + "api/labels/1", None, {"Origin": own, "Access-Control-Request-Method": "POST"}, "OPTIONS"
        )
        assert pre[0] == 204 and pre[2]["access-control-allow-origin"] == own
        ok = req(url + "api/labels/1", {"mode": "seed", "segments": EP1}, {**JSON, **auth, "Origin": own})
        assert ok[0] == 200
        for ctype in (
            "text/plain",
            "application/x-www-form-urlencoded",
            "multipart/form-data; boundary=x",
            "",
        ):
            resp = req(
                url + "api/labels/1", {"mode": "seed", "segments": EP1}, {**auth, "Content-Type": ctype}
            )
            assert resp[0] == 415, ctype


# -- request bodies --------------------------------------------------------------------------------------
def _seg(start: Any) -> dict[str, Any]:
    return {"mode": "seed", "segments": [{"start": start, "end": 393, "label": "casual"}]}


BAD_LABELS: list[tuple[bytes, str]] = [
    (json.dumps(_seg(0.7)).encode(), "segments[0].start: input should be a valid integer, got 0.7"),
    (json.dumps(_seg(False)).encode(), "segments[0].start: input should be a valid integer, got False"),
    (json.dumps(_seg("0")).encode(), "segments[0].start: input should be a valid integer, got '0'"),
    (json.dumps(_seg(-1)).encode(), "segments[0].start: input should be greater than or equal to 0"),
    (
        b'{"mode": "seed", "segments": [{"start": 1e999, "end": 393, "label": "casual"}]}',
        "1e999 is not finite",
    ),
    (b'{"mode": "seed", "segments": [{"start": NaN, "end": 393, "label": "casual"}]}', "NaN is not a number"),
    (b"[" * 100_000 + b"]" * 100_000, "nests 100000 deep"),
    (b'{"a": ' * 100_000 + b"1" + b"}" * 100_000, "nests 100000 deep"),
    (
        b'{"mode": "seed", "segments": [' + b'{"start": 0, "end": 1, "label": "casual"},' * 10_001 + b"{}]}",
        "at most 10000",
    ),
    (b"{" + b" " * (1 << 20) + b"}", "over 1048576 bytes"),
    (b'{"mode": "seed"', "not JSON"),
    (b'["seed"]', "must be a JSON object"),
    (b'{"mode": "overwrite"}', "mode: input should be 'seed', 'add_seed', 'reviewed' or 'remove_seed'"),
    (b'{"mode": "seed", "segments": [], "extra": 1}', "extra: extra inputs are not permitted"),
    (json.dumps({"mode": "seed", "segments": [{"start": 0, "end": 393, "label": "fast"}]}).encode(), "label"),
    (json.dumps({"mode": "seed", "segments": [{"start": 0, "end": 390, "label": "casual"}]}).encode(), "gap"),
]


@pytest.mark.parametrize(("body", "message"), BAD_LABELS, ids=[m[:30] for _, m in BAD_LABELS])
def test_bad_label_bodies_get_a_clean_4xx_and_change_nothing(
    g1: Path, project: Path, body: bytes, message: str
) -> None:
    with running_studio(g1, project) as server:
        resp = req(server.url + "api/labels/1", body, {**JSON, **server.auth_headers()})
        assert resp[0] in (400, 413), resp
        assert message in error(resp) and "\n" not in error(resp)
        assert not server.studio.paths.seed_dir.exists()


def test_json_depth_ignores_brackets_inside_strings() -> None:
    assert json_depth(b'{"a": "[[[[[[[[[[[[[[[[[[[[[[[", "b": [1, [2]]}') == 3
    assert json_depth(b'{"a": "\\"[[[[[[[[[[[[[[[[["}') == 1
    assert json_depth(b"1") == 0 and MAX_DEPTH >= 3


def test_keyframe_cameras_and_boxes_are_checked(g1: Path, project: Path) -> None:
    with running_studio(g1, project) as server:
        url, h = server.url + "api/keyframes", {**JSON, **server.auth_headers()}
        cam = "observation.images.cam_high"
        kf: dict[str, Any] = {
            "episode": 1,
            "frame": 3,
            "entity": "bottle",
            "camera": cam,
            "box": [10, 20, 110, 220],
        }
        bad: list[tuple[dict[str, Any], str]] = [
            (
                {"camera": "../../../etc/passwd"},
                "keyframe camera '../../../etc/passwd': episode 1 has cameras",
            ),
            ({"box": [0, 0, 1e300, 1e300]}, "inside the 640x480 frame"),
            ({"box": [0, 0, 641, 10]}, "inside the 640x480 frame"),
            ({"box": [50, 0, 10, 10]}, "0 <= x0 < x1"),
            ({"box": [0, 0, 10]}, "box: list should have at least 4 items"),
            ({"box": [0, 0, "10", 10]}, "box[2]: input should be a valid number"),
            ({"frame": 393}, "frame 393 out of range [0, 393)"),
            ({"frame": 3.0}, "frame: input should be a valid integer"),
            ({"episode": True}, "episode: input should be a valid integer"),
            (
                {"entity": "cube"},
                "keyframe entity 'cube' is not one of ['left_hand', 'right_hand', 'bottle']",
            ),
            ({"entity": "x" * 300}, "entity: string should have at most 256 characters"),
        ]
        for change, message in bad:
            resp = req(url, kf | change, h)
            assert resp[0] == 400 and message in error(resp), (change, error(resp))
        assert not server.studio.paths.keyframes.exists()
        resp = req(url, kf, h)
        assert resp[0] == 200 and json.loads(resp[1])["keyframes"][0]["box"] == [10.0, 20.0, 110.0, 220.0]
        gone = req(url + "/delete", {k: kf[k] for k in ("episode", "frame", "entity", "camera")}, h)
        assert gone[0] == 200 and json.loads(gone[1])["keyframes"] == []
        again = req(url + "/delete", {k: kf[k] for k in ("episode", "frame", "entity", "camera")}, h)
        assert again[0] == 400 and "no keyframe for 'bottle'" in error(again)
        assert req(server.url + "api/keyframes?episode=x", headers=server.auth_headers())[0] == 400


def test_frame_size_reads_the_feature_shape() -> None:
    assert frame_size((480, 640, 3), ("height", "width", "channel")) == (640, 480)
    assert frame_size((3, 480, 640), ("channel", "height", "width")) == (640, 480)
    assert frame_size((480, 640, 3), None) == (640, 480)
    assert frame_size((3, 480, 640), None) == (640, 480)


# -- errors: only EspadaError is the person's --------------------------------------------------------------
def test_a_bug_is_a_500_and_logged_not_a_400(
    g1: Path, project: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    with running_studio(g1, project) as server:
        studio = server.studio

        def broken(ep: int) -> dict[str, Any]:
            raise KeyError("a bug in the studio")

        def also_broken(ep: int) -> dict[str, Any]:
            raise ValueError("another bug")

        with caplog.at_level(logging.ERROR, logger="flows.studio.app"):
            monkeypatch.setattr(studio, "episode", broken)
            resp = req(server.url + "api/episode/1", headers=server.auth_headers())
            assert resp[0] == 500 and "KeyError" in error(resp)
            monkeypatch.setattr(studio, "episode", also_broken)
            resp = req(server.url + "api/episode/1", headers=server.auth_headers())
            assert resp[0] == 500 and "ValueError: another bug" in error(resp)
        logged = "\n".join(r.getMessage() for r in caplog.records)
        assert (
            "GET /api/episode/1 failed" in logged
            and "Traceback" in logged
            and "a bug in the studio" in logged
        )


# -- leftovers -------------------------------------------------------------------------------------------
def test_leftovers_of_a_studio_killed_mid_save_are_swept_at_start(g1: Path, project: Path) -> None:
    paths = StudioPaths.make(g1, None, None, project)
    first = Studio(paths, score_on_start=False)
    from flows.studio.bodies import LabelsBody

    first.save_labels(1, LabelsBody.model_validate({"mode": "seed", "segments": EP1}))
    labels = paths.labels
    dead = 2**22 + 12345  # beyond pid_max: no such process
    tmp = labels / f".seed.tmp-{dead}-0123abcd"
    old = labels / f".reviewed.old-{dead}-89abcdef"
    alive = labels / f".seed.tmp-{os.getppid()}-feedf00d"  # a process still running: left alone
    mine = labels / "notes.txt"  # not the studio's: never touched
    for p in (tmp, old, alive):
        p.mkdir()
        (p / "segments.parquet").write_bytes(b"half written")
    mine.write_text("a person's notes")
    second = Studio(paths, score_on_start=False)
    assert sorted(second.swept) == sorted([tmp, old])
    assert not tmp.exists() and not old.exists() and alive.exists() and mine.read_text() == "a person's notes"
    assert sorted(second.seeds) == [1]

    # killed between the two renames of a publish: the seed folder set aside is put back
    aside = labels / f".seed.old-{dead}-00000000"
    paths.seed_dir.rename(aside)
    third = Studio(paths, score_on_start=False)
    assert paths.seed_dir.is_dir() and not aside.exists() and sorted(third.seeds) == [1]


# -- where entities come from, and the cost scale -----------------------------------------------------------
def test_entities_come_from_the_dataset_not_the_simulator(g1: Path, tmp_path: Path) -> None:
    project = write_project(tmp_path / "plain")  # params.yaml without tracks.entities
    paths = StudioPaths.make(g1, None, None, project)
    studio = Studio(paths, score_on_start=False)
    assert studio.entities == [] and "tracks.entities" in studio.entities_from
    assert "cube" not in studio.keyframes(None)["entities"]

    paths.keyframes.parent.mkdir(parents=True, exist_ok=True)
    paths.keyframes.write_text("- {episode: 1, frame: 3, entity: bottle, box: [1, 2, 30, 40]}\n")
    studio = Studio(paths, score_on_start=False)
    assert studio.entities == ["bottle"] and str(paths.keyframes) in studio.entities_from

    tracks = paths.pipeline("tracks") / "tracks.parquet"
    tracks.parent.mkdir(parents=True)
    n = 3
    from tasks.schemas import SCHEMAS

    schema = SCHEMAS["tracks"]
    cols = {f.name: pa.nulls(n, f.type) for f in schema}
    cols |= {
        "episode_index": pa.array([1] * n, pa.int64()),
        "frame_index": pa.array(range(n), pa.int64()),
        "camera": pa.array(["observation.images.cam_high"] * n),
        "entity": pa.array(["left_hand", "bottle", "right_hand"]),
        "track_id": pa.array([1, 2, 3], pa.int32()),
        "source": pa.array(["keyframe"] * n),
    }
    import pyarrow.parquet as pq

    pq.write_table(pa.table(cols, schema=schema), tracks)
    studio = Studio(paths, score_on_start=False)
    assert (
        studio.entities == ["bottle", "left_hand", "right_hand"] and "tracks.parquet" in studio.entities_from
    )


def test_costs_are_shown_as_percentiles_among_the_episodes() -> None:
    costs = {e: Coverage(e, 0, c) for e, c in enumerate([0.0, 160.0, 370.0, 200.0, 200.0, 250.0])}
    pct = cost_percentiles(costs, {0})
    assert 0 not in pct, "a seed has no percentile: it covers itself"
    assert pct[1] == 0.0 and pct[2] == 100.0 and pct[5] == 75.0
    assert pct[3] == pct[4] == 37.5, "ties share their mean rank"
    assert cost_percentiles({3: Coverage(3, 0, 5.0)}, set()) == {3: 100.0}
    assert cost_percentiles(costs, set(costs)) == {}


# -- the command's one-line errors -------------------------------------------------------------------------
def _studio_cli(args: list[str]) -> Any:
    from typer.testing import CliRunner

    from flows.cli import app

    return CliRunner().invoke(app, ["studio", *args])


def test_cli_port_in_use_says_so_in_one_line(g1: Path, project: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        out = _studio_cli(["--dataset", str(g1), "--project", str(project), "--port", str(port)])
    assert out.exit_code == 2, out.output
    text = " ".join(out.output.split())
    assert f"port {port} on 127.0.0.1: address in use" in text and "Traceback" not in out.output
    assert len(out.output.strip().splitlines()) <= 2, out.output


def test_cli_refuses_labels_inside_the_dataset_or_a_stage_folder(g1: Path, project: Path) -> None:
    data = project / "data" / "g1_pick_bottle"
    for labels, message in (
        (g1 / "labels", "must not be inside the dataset"),
        (g1, "must not be inside the dataset"),
        (data / "05_propagate", "inside the pipeline's propagate folder"),
        (data / "03_relations" / "mine", "inside the pipeline's relations folder"),
        (data / "06_compile", "inside the pipeline's compile folder"),
    ):
        out = _studio_cli(["--dataset", str(g1), "--project", str(project), "--labels", str(labels)])
        assert out.exit_code == 2 and message in " ".join(out.output.split()), out.output
        assert "Traceback" not in out.output
    assert not (g1 / "labels").exists()


def test_cli_token_options(g1: Path, project: Path) -> None:
    out = _studio_cli(["--dataset", str(g1), "--project", str(project), "--token", "abcdefgh", "--no-token"])
    assert out.exit_code == 2 and "--token and --no-token" in out.output
    out = _studio_cli(["--dataset", str(g1), "--project", str(project), "--token", "short"])
    assert out.exit_code == 2 and "at least 8 characters" in out.output
    helptext = _studio_cli(["--help"]).output
    assert "--token" in helptext and "--no-token" in helptext
