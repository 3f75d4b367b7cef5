"""Project-level ``espada`` commands around the pipeline: ``lineage``, ``report``, ``dvc-yaml``, ``push``,
``init``, ``dataset-id`` and ``metrics``.

Plain functions, registered on the app by :mod:`flows.cli` (through :mod:`flows.commands`, which also
holds the commands that run flows: ``run``, ``flow`` and ``serve``). Each imports what it needs when it
runs, so ``espada --help`` stays fast.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from flows.cli_common import (
    EpisodesOpt,
    ProjectOpt,
    RevisionOpt,
    _params_path,
    _resolve,
    console,
    fail,
    guarded,
    load,
    parse_episodes,
)
from tasks.errors import InputError

log = logging.getLogger(__name__)


def lineage_cmd(
    path: Annotated[
        Path,
        typer.Argument(
            help="A stage output folder or a file inside one; or the dataset card (README.md) espada push "
            "wrote, or a published (downloaded) copy of a compiled dataset."
        ),
    ],
    as_json: Annotated[bool, typer.Option("--json")] = False,
    verify_: Annotated[
        bool, typer.Option("--verify", help="Recompute every hash; exit 1 at the first drift.")
    ] = False,
    project: Annotated[
        Path,
        typer.Option(
            "--project", help="The project a card or a published copy is matched in (its compile outputs)."
        ),
    ] = Path("."),
) -> None:
    """The chain of stages back to the raw dataset: hashes, params, code, backend, inputs, times and machines.

    In a DVC project also the dvc.lock entry that records the artefact and the git commit that
    recorded it; --verify first pulls from the DVC remote what the chain reads and this checkout lacks,
    and checks the folders against dvc.lock too. A dataset card or a published copy is matched, by its
    compile output's sha256 and fingerprint, to the project's compile output, and audited from there.
    """
    from flows.lineage import (
        dvc_drift,
        dvc_entry,
        fetch_missing,
        lineage,
        owning_folder,
        source_of,
        stale_code,
        start_of_audit,
        unverifiable,
        verify,
    )

    path, started = guarded(start_of_audit, path, project)
    if started is not None:
        console.print(
            started.get("note")
            or f"{started['kind']} {started['from']}: compile output sha256 {started['sha256'][:16]} "
            f"= {started['folder']}",
            soft_wrap=True,
            highlight=False,
        )
    fetched = guarded(fetch_missing, path) if verify_ and Path(path).exists() else []
    nodes = guarded(lineage, path)
    drifts = [*verify(nodes), *guarded(dvc_drift, nodes)] if verify_ else []
    stale = stale_code(nodes)
    owner = owning_folder(path)
    entry = dvc_entry(owner) if owner is not None else None
    source = source_of(nodes)
    if fetched:
        console.print(f"fetched from the DVC remote: {', '.join(fetched)}", soft_wrap=True, highlight=False)
    if as_json:
        doc: dict[str, Any] = {
            "chain": [n.to_json() for n in nodes],
            "stale_code": stale,
            "dvc": entry,
            "source": source,
            "start": started,
        }
        if verify_:
            doc["drift"] = [str(d) for d in drifts]
            doc["unverifiable"] = unverifiable(nodes)
            doc["fetched"] = fetched
        sys.stdout.write(json.dumps(doc, indent=2, default=str) + "\n")
    else:
        out = Console(soft_wrap=True, highlight=False)
        from rich.markup import escape

        if source is not None:
            where = source["repo_id"] or source["path"]
            rev = f" revision {source['revision']}" if source["revision"] else ""
            out.print(
                f"[bold]source[/]  {escape(str(where))}{rev}  sha256 {source['sha256'][:16]} [{', '.join(source['parts'])}]"
            )
        if entry is not None:
            commit = (entry["commit"] or "not committed yet")[:12]
            out.print(f"[bold]dvc.lock[/]  stage {entry['stage']}, recorded in commit {commit}")

        for n in nodes:
            out.print(f"[bold]{n.stage}[/]  {n.path}  sha256 {(n.sha256 or '?')[:16]}")
            if n.problem:
                out.print(f"  [red]problem:[/] {n.problem}")
            if n.manifest is None:
                continue
            m = n.manifest
            out.print(
                f"  code: stage code {m.code[:16]}{' (stale: this checkout differs)' if m.stage in stale else ''}"
            )
            out.print(f"  params: {escape(json.dumps(m.params, sort_keys=True))}")
            if m.episodes is not None:
                out.print(f"  episodes: {escape(str(m.episodes))}")
            if m.backend:
                out.print(f"  backend: {escape(json.dumps(m.backend, sort_keys=True, default=str))}")
            for i in m.inputs:
                origin = f"  ({json.dumps(i.origin, sort_keys=True)})" if i.origin else ""
                parts = escape(f" [{', '.join(i.parts)}]") if i.parts else ""
                out.print(f"  input {i.name}: {i.path}{parts}  sha256 {i.sha256[:16]}{origin}")
            for o in m.outputs:
                rows = f"  rows {o.rows}" if o.rows is not None else ""
                out.print(f"  output {o.path}  sha256 {o.sha256[:16]}{rows}")
            r = n.run
            if r:
                when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(r["started"]))
                git = (r.get("git_commit") or "?")[:12]
                out.print(
                    f"  run: {when}, {r['seconds']:.2f} s on {r.get('host')} ({r.get('user')}), git {git}"
                )
            else:
                out.print("  run: no run record here (computed elsewhere, e.g. pulled with dvc)")
    if verify_:
        if drifts:
            console.print(
                f"[bold red]drift:[/] {drifts[0]}"
                + (f" (and {len(drifts) - 1} more)" if len(drifts) > 1 else ""),
                soft_wrap=True,
                highlight=False,
            )
            for d in drifts[1:]:
                console.print(f"  {d}", soft_wrap=True, highlight=False)
            raise typer.Exit(1)
        console.print(f"verified: {len(nodes)} artefact(s), every hash, row count and recorded field matches")
        for line in unverifiable(nodes):
            console.print(f"  not checkable: {line}", soft_wrap=True, highlight=False)


def report_cmd(
    run_record: Annotated[
        Path | None, typer.Option("--run", help="Run record (DATA/.runs/*.json); default the latest.")
    ] = None,
    data: Annotated[Path, typer.Option("--data", help="Data folder whose latest run to report.")] = Path(
        "data"
    ),
    out: Annotated[
        Path | None, typer.Option("--out", help="HTML file (default reports/run-<id>.html).")
    ] = None,
    episodes: Annotated[
        int, typer.Option("--episodes", min=1, help="Episodes to draw (seeds, then worst-aligned).")
    ] = 12,
) -> None:
    """A self-contained HTML page of one run: what ran and cost, label timelines, speed-up and K', lineage."""
    from flows.report import latest_run, read_record, render_report

    record = run_record or guarded(latest_run, data)
    run_id = str(guarded(read_record, record)["run_id"])
    target = out or Path("reports") / f"run-{run_id[:8]}.html"
    path = guarded(render_report, record, target, max_episodes=episodes)
    console.print(f"report: {path}")


def dvc_yaml_cmd(
    params: Annotated[Path | None, typer.Option("--params")] = None,
    project: ProjectOpt = Path("."),
    check: Annotated[
        bool,
        typer.Option(
            "--check", help="Exit 1 if dvc.yaml or stage_code.yaml differs from what would be written."
        ),
    ] = False,
) -> None:
    """Write dvc.yaml from the stage declarations and params.yaml (one DVC stage per stage that applies),
    and stage_code.yaml (each stage's hash of its part of tasks/params/ and tasks/stages.py)."""
    from flows.dvc import STAGE_CODE, person_inputs, refresh_stage_code, render_dvc_yaml, render_stage_code
    from tasks.atomic import write_text

    params_path = _params_path(project, params)
    params_doc = load(params_path)
    person, drawn = person_inputs(Path(project), params_doc)
    text = render_dvc_yaml(params_doc, person_seed=person, person_keyframes=drawn, project=Path(project))
    target = Path(project) / "dvc.yaml"
    code = Path(project) / STAGE_CODE
    if check:
        stale = [
            p
            for p, want in ((target, text), (code, render_stage_code()))
            if not p.is_file() or p.read_text() != want
        ]
        for p in stale:
            console.print(f"[bold red]stale:[/] {p} differs from `espada dvc-yaml` output; regenerate it")
        if stale:
            raise typer.Exit(1)
        console.print(f"{target}, {code}: up to date")
        return
    write_text(target, text)
    guarded(refresh_stage_code, Path(project))
    console.print(f"wrote {target} and {code}")


def push_cmd(
    folder: Annotated[Path, typer.Argument(help="A compile stage output folder.")],
    repo_id: Annotated[
        str | None,
        typer.Option(
            "--repo-id", help="Hub dataset repo (default: the compiled repo id, source namespace kept)."
        ),
    ] = None,
    private: Annotated[bool, typer.Option("--private", help="Create the hub repo private.")] = False,
    branch: Annotated[str | None, typer.Option("--branch", help="Push to this branch.")] = None,
    license: Annotated[
        str | None, typer.Option("--license", help="Card licence (default: the source dataset's).")
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="List every file and print the card; upload nothing.")
    ] = False,
) -> None:
    """Publish a compiled dataset to the Hugging Face hub through lerobot's own push_to_hub, with a card."""
    from flows.push import plan_push, push_compiled

    if dry_run:
        plan = guarded(plan_push, folder, repo_id, license)
        out = sys.stdout
        out.write(
            f"would push {Path(folder).resolve()} -> https://huggingface.co/datasets/{plan['repo_id']}\n"
        )
        out.write(f"licence: {plan['license']} (from {plan['license_from']})\n")
        out.write(f"{len(plan['files'])} files:\n")
        for f in plan["files"]:
            out.write(f"  {f}\n")
        out.write("dataset card (README.md):\n" + plan["card"] + "\n")
        return
    url = guarded(push_compiled, folder, repo_id, private=private, branch=branch, license=license)
    console.print(f"pushed {folder} -> {url}")


def init_cmd(
    dataset: Annotated[
        str | None,
        typer.Argument(help="Hub repo id (user/name) or dataset folder; omit for the built-in sample."),
    ] = None,
    directory: Annotated[
        Path, typer.Argument(help="Project folder (made if missing; default: here).")
    ] = Path("."),
    revision: RevisionOpt = None,
    episodes: EpisodesOpt = None,
) -> None:
    """Make a project for a dataset: git repo, .dvc/, params.yaml naming the dataset, and its dvc.yaml.

    Then `espada run`, `dvc repro`, `dvc exp run -S ...` and `dvc push`/`pull` there are one pipeline.
    Inside an existing project it sets params.yaml's dataset section and regenerates dvc.yaml.
    """
    from flows.project import init_project

    if episodes is not None:
        parse_episodes(episodes)  # a malformed subset is reported before anything is written
    done = guarded(init_project, directory, dataset, revision, episodes)
    for step in done["done"]:
        console.print(f"  {step}")
    what = done["dataset"] or "the built-in sample"
    console.print(f"project {done['project']}: {what}; next: espada run (or dvc repro)", soft_wrap=True)


def dataset_id_cmd(
    out: Annotated[Path, typer.Option("--out", help="Identity folder (data/<name>/00_source).")],
    params: Annotated[Path, typer.Option("--params", help="params.yaml naming the dataset.")] = Path(
        "params.yaml"
    ),
) -> None:
    """Write the identity of params.yaml's dataset: repo id/revision/path and a hash per part stages read.

    dvc.yaml's `source` stage (run by dvc repro when params.yaml's dataset section, or a dataset folder
    named by path, changes; the hashes are memoised): the stages depend on these files instead of on a
    copy of the dataset.
    """
    from flows.project import write_source
    from tasks.contract import cache_db

    p = load(params)
    if p.dataset.spec is None:
        fail(InputError(f"{params}: no dataset section naming a repo_id or path (see espada init)"))
    project = Path(params).resolve().parent
    spec = p.dataset.repo_id or str(project / str(p.dataset.path))
    root, origin = _resolve(spec, p.dataset.revision)
    assert root is not None
    changed = guarded(write_source, out, root, origin, p, cache_db(project))
    console.print(f"{out}: {'written' if changed else 'unchanged'} ({spec})")


def metrics_cmd(
    data: Annotated[Path, typer.Option("--data", help="Data folder holding the stage folders.")],
    truth: Annotated[
        Path | None,
        typer.Option(
            "--truth", help="Dataset with ground-truth phases (sim/phases.parquet) for frame accuracy."
        ),
    ] = None,
) -> None:
    """Write DATA/metrics.json and DATA/plots/*.csv from the stage folders (dvc.yaml's metrics stage)."""
    from flows.layout import METRICS
    from flows.project import write_metrics

    doc = guarded(write_metrics, data, truth)
    console.print(f"wrote {Path(data) / METRICS}: {', '.join(doc) or 'no stage output yet'}")
