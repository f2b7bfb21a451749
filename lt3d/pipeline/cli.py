"""Commands ``benchmark``, ``serve`` and ``runs`` (the main CLI mounts them).

``lt3d benchmark`` runs the benchmark flow (Prefect, a temporary local server unless
``PREFECT_API_URL`` names one), or with ``--no-prefect`` the same stage functions in-process.
This module is the one place in ``lt3d`` that launches the flows (an import-linter exception).
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.table import Table

from lt3d.cliutil import StoreOpt, console, err_console
from lt3d.cliutil import fail as _fail
from lt3d.errors import LT3DError

if TYPE_CHECKING:
    from rich.progress import Progress

app = typer.Typer(help="Benchmark runs.", no_args_is_help=True, pretty_exceptions_enable=False)
runs_app = typer.Typer(help="The run registry: list, show and compare benchmark runs.",
                       no_args_is_help=True, pretty_exceptions_enable=False)

HEADLINE = ("All", "Many", "Medium", "Few", "mAP_H LCA1", "mAP_H LCA2", "NDS")




def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "nan" if v != v else f"{100 * v:.1f}" if digits == 1 else f"{v:.{digits}f}"
    return str(v)


def _pct(v: Any) -> str:
    """A figure in percent; ``-`` when the preset has none, ``n/a`` when undefined (NaN)."""
    if v is None:
        return "-"
    return "n/a" if v != v else f"{100 * float(v):.1f}"


def method_table(rows: list[dict[str, Any]], title: str) -> Table:
    """The method table (mAP figures in percent).

    Columns: the method, ``detections`` (when the rows say whether they are simulated), the
    :data:`HEADLINE` figures (CDS for NDS when the rows are an AV2 preset's), then any other
    figure the rows carry (``nuScenes mAP`` ...), in the order the rows give them.
    """
    headline: tuple[str, ...] = HEADLINE
    if rows and any("CDS" in r for r in rows) and not any("NDS" in r for r in rows):
        headline = tuple("CDS" if c == "NDS" else c for c in HEADLINE)  # AV2 presets
    extra = list(dict.fromkeys(k for r in rows for k in r
                               if k not in (*headline, "method", "detections")))
    sims = any("detections" in r for r in rows)
    t = Table(title=title, title_justify="left")
    t.add_column("method")
    if sims:
        t.add_column("detections")
    for c in (*headline, *extra):
        t.add_column(c.replace("mAP_H ", "mAP_H@"), justify="right")
    for r in rows:
        sim = [str(r.get("detections", "-"))] if sims else []
        t.add_row(str(r["method"]), *sim, *[_pct(r.get(c)) for c in (*headline, *extra)])
    return t


def stage_table(stages: list[dict[str, Any]], title: str) -> Table:
    """Per stage: slot, status, seconds and reason."""
    t = Table(title=title, title_justify="left")
    for c, j in (("stage", "left"), ("status", "left"), ("s", "right"), ("why", "left")):
        t.add_column(c, justify=j)  # type: ignore[arg-type]
    for s in stages:
        status = str(s["status"])
        style = "green" if status == "cached" else "yellow" if status != "failed" else "red"
        t.add_row(str(s["slot"]), f"[{style}]{status}[/]", f"{float(s['seconds']):.2f}",
                  str(s["reason"]))
    return t


@contextmanager
def _progress(total: int) -> Iterator[Progress]:
    """A progress bar over the plan's steps, fed by the run's stage records."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from lt3d.pipeline import benchmark as bm
    from lt3d.pipeline import stages

    progress = Progress(TextColumn("[bold]{task.description:<36}"), BarColumn(),
                        MofNCompleteColumn(), TimeElapsedColumn(), console=err_console,
                        transient=False, disable=not err_console.is_terminal)
    task = progress.add_task("benchmark: stages", total=total)
    scenes = progress.add_task("scenes", total=None, visible=False)

    def on_result(result: Any) -> None:
        progress.update(task, advance=1, description=f"{result.slot} ({result.status})")
        progress.update(scenes, visible=False)

    def on_scene(slot: str, done: int, of: int) -> None:
        progress.update(scenes, completed=done, total=of, visible=True,
                        description=f"  {slot}: scenes")

    bm.LISTENERS.append(on_result)
    stages.SCENE_PROGRESS.append(on_scene)
    try:
        with progress:
            yield progress
    finally:
        bm.LISTENERS.remove(on_result)
        stages.SCENE_PROGRESS.remove(on_scene)


@contextmanager
def _prefect_api(no_prefect: bool) -> Iterator[None]:
    """A temporary local Prefect server for the block, unless ``PREFECT_API_URL`` names one.

    lt3d starts it (not Prefect's own temporary server): one server for all processes (Dask
    workers report to the same API), in its own session, so that a Ctrl-C reaches lt3d only
    and lt3d stops the server last. Logs and events still queued are sent before it stops.
    """
    if no_prefect or os.environ.get("PREFECT_API_URL"):
        yield
        return
    from lt3d.runtime import local_prefect_server

    with local_prefect_server(Path(os.environ["PREFECT_HOME"]) / "server") as url:
        os.environ["PREFECT_API_URL"] = url  # for the processes started from here (Dask)
        try:
            from flows.benchmark import flush_to_api, using_api

            with using_api(url):
                try:
                    yield
                finally:
                    flush_to_api()
        finally:
            os.environ.pop("PREFECT_API_URL", None)


@contextmanager
def _dask(task_runner: str, workers: int, address: str | None) -> Iterator[str | None]:
    """The Dask scheduler address: the given one, or a local cluster of ``workers`` processes."""
    if task_runner != "dask":
        if address:
            raise LT3DError("--dask-address needs --task-runner dask")
        yield None
        return
    if address:
        yield address
        return
    with _local_cluster(workers) as scheduler:
        yield scheduler


def _dask_workers(address: str) -> int:
    """The number of workers of the Dask scheduler at ``address`` (at least 1)."""
    from distributed import Client

    with Client(address, timeout=30) as client:  # type: ignore[no-untyped-call]
        return max(1, len(client.scheduler_info().get("workers", {})))


@contextmanager
def _local_cluster(workers: int) -> Iterator[str]:
    from distributed import LocalCluster

    cluster = LocalCluster(  # type: ignore[no-untyped-call]
        n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    with cluster:
        yield str(cluster.scheduler_address)


@app.command()
def benchmark(
    config: Annotated[str, typer.Argument(help="A shipped config name or a TOML file.")] = "synth",
    store: StoreOpt = None,
    no_prefect: Annotated[bool, typer.Option(
        "--no-prefect", help="Run the stage functions in-process, without Prefect.")] = False,
    task_runner: Annotated[str, typer.Option(
        help="threads (default) or dask: fan ingestion, detection and fusion out per scene."
    )] = "threads",
    workers: Annotated[int | None, typer.Option(
        help="Worker processes: of the local Dask cluster (default 2), or of --no-prefect's "
             "pool for the per-scene work (default 1: none).", min=1)] = None,
    scenes_per_task: Annotated[int, typer.Option(
        help="Scenes per fanned-out task (default: about 4 tasks per worker).", min=0)] = 0,
    dask_address: Annotated[str | None, typer.Option(
        help="An existing Dask scheduler (tcp://host:8786); its workers must see the store."
    )] = None,
    force: Annotated[list[str] | None, typer.Option(
        "--force", help="Recompute a stage (detect), a step (detect:lidar:mini_val) or all, "
                        "even when stored. Repeatable.")] = None,
    metadata_only: Annotated[bool, typer.Option(
        "--metadata-only", help="Run on the config's synthetic world without sensor files "
        "(lt3d synth --metadata-only: the same tables, no sweeps or images); the ablation, "
        "which reads the LiDAR points, is left out.")] = False,
) -> None:
    """Run a benchmark config: ingest, detect, calibrate, fuse, evaluate, report.

    Ctrl-C (SIGINT) or SIGTERM stops the run at once: one line on stderr, the run recorded as
    ``interrupted``, the temporary Prefect server stopped, exit status 130 (143); finished
    stages are kept and the same command resumes (see :class:`lt3d.runtime.Interruptible`).

    ``--metadata-only`` needs a synthetic source (exit 2 otherwise):
    :func:`lt3d.config.metadata_only_config`.
    """
    from lt3d.config import dump_toml, load_config, metadata_only_config
    from lt3d.io.store import Store
    from lt3d.pipeline.benchmark import plan
    from lt3d.pipeline.registry import Registry, new_run_id
    from lt3d.runtime import Interruptible, configure_prefect

    st = Store(store)
    forced = tuple(force or ())
    run_id = new_run_id()
    guard = Interruptible(lambda sig: _interrupted_line(run_id, sig))
    guard.records.append(lambda sig: Registry(st).finish_run(
        run_id, "interrupted", error=f"interrupted by {sig}"))

    def body() -> None:
        cfg = load_config(config)
        if metadata_only:
            cfg, notes = metadata_only_config(cfg)
            for note in notes:
                err_console.print(note, highlight=False, soft_wrap=True)
        plan(cfg, "", forced)  # an unknown --force name is an error before anything runs
        if task_runner not in ("threads", "dask"):
            raise LT3DError(f"expected --task-runner threads or dask, got {task_runner!r}")
        if no_prefect and task_runner == "dask":
            raise LT3DError("--task-runner dask runs through Prefect; drop --no-prefect")
        if not no_prefect:
            configure_prefect(st.root)
        with _progress(len(plan(cfg))) as progress, _prefect_api(no_prefect), \
                _dask(task_runner, workers or 2, dask_address) as addr:
            guard.displays.append(progress.stop)
            if no_prefect:
                from lt3d.pipeline.benchmark import ProcessSceneMap, run_benchmark

                n = workers or 1
                pool = ProcessSceneMap(n, scenes_per_task) if n > 1 else None
                run_benchmark(cfg, st, run_id=run_id, force=forced, scene_map=pool)
            else:
                from flows.benchmark import benchmark_flow

                n_workers = (_dask_workers(addr) if dask_address else workers or 2) if addr else 1
                # Workers may run elsewhere: hand them the store as an absolute path.
                benchmark_flow(config=str(config), store=str(st.root.resolve()),
                               config_text=dump_toml(cfg) if metadata_only else None,
                               dask_address=addr, run_id=run_id, force=list(forced),
                               workers=n_workers, scenes_per_task=scenes_per_task)

    try:
        t0 = time.perf_counter()
        guard.run(body)
        wall = time.perf_counter() - t0
        info = Registry(st).run(run_id)
    except LT3DError as exc:
        raise _fail(exc) from None
    _print_run(info, st, wall)


def _interrupted_line(run_id: str, sig: str) -> str:
    """The one line an interrupted ``lt3d benchmark`` prints."""
    how = "interrupted" if sig == "SIGINT" else f"interrupted ({sig})"
    return (f"{how}: run {run_id} stopped; finished stages are kept, re-run the same command "
            "to resume")


def _presets(info: dict[str, Any]) -> list[str]:
    """The run's evaluated presets: ``lt3d`` first, then the config's order."""
    have = {m["preset"] for m in info["methods"]}
    cfg = json.loads(info.get("config_json") or "{}")
    order = list((cfg.get("evaluation") or {}).get("presets") or ())
    return [p for p in dict.fromkeys(["lt3d", *order, *sorted(have)]) if p in have]


def _empty_groups(eval_dir: Path, summary: dict[str, Any]) -> list[str]:
    """The frequency groups with no GT in an evaluation (its ``eval_gt.parquet``)."""
    import pyarrow.parquet as pq

    from lt3d.pipeline.summary import is_av2_summary

    path = eval_dir / "eval_gt.parquet"
    groups = summary.get("groups") or {}
    if not path.is_file() or not groups or is_av2_summary(summary):
        return []
    have = set(pq.read_table(path, columns=["class_name"]).column("class_name").to_pylist())
    return [g for g in ("Many", "Medium", "Few")
            if g in groups and not have & set(groups[g].get("classes") or ())]


def _rows(info: dict[str, Any], st: Any) -> list[dict[str, Any]]:
    """Per method: the headline figures of the run's presets.

    Those of the ``lt3d`` preset (else the first preset), then mAP and NDS of every other preset
    the run evaluated (``nuScenes mAP``, ``nuScenes NDS``). A frequency group with no GT in
    the evaluated split is NaN (printed ``n/a``), not the 0 its mean is by the devkit's
    convention.
    """
    from lt3d.pipeline.stages import headline

    presets = _presets(info)
    cfg = json.loads(info.get("config_json") or "{}")
    order = {m: i for i, m in enumerate((cfg.get("fusion") or {}).get("methods") or ())}
    rows: dict[str, dict[str, Any]] = {}
    for preset in presets:
        for m in info["methods"]:
            if m["preset"] != preset:
                continue
            ev = Path(st.root) / "evaluations" / m["evaluation_key"]
            summary = json.loads((ev / "metrics_summary.json").read_text())
            row = rows.setdefault(m["method"], {"method": m["method"]})
            if preset == presets[0]:
                figures = headline(summary)
                for g in _empty_groups(ev, summary):
                    figures[g] = float("nan")
                row.update(figures)
            elif "average" in summary and "nd_score" not in summary:  # an AV2 preset
                label = _PRESET_LABELS.get(preset, preset)
                row[f"{label} mAP"] = float(summary["average"]["AP"])
                row[f"{label} CDS"] = float(summary["average"]["CDS"])
            else:
                label = _PRESET_LABELS.get(preset, preset)
                row[f"{label} mAP"] = float(summary["mean_ap"])
                row[f"{label} NDS"] = float(summary["nd_score"])
    return sorted(rows.values(), key=lambda r: order.get(r["method"], 99))


_PRESET_LABELS = {"nuscenes": "nuScenes"}


def _simulated(info: dict[str, Any], st: Any, rows: list[dict[str, Any]]) -> list[str]:
    """Mark each row's ``detections`` (SIMULATED or not); the simulated detectors' names."""
    from lt3d.reports.html import provenance

    keys = {m["method"]: m["detections_key"] for m in info["methods"]}
    names: set[str] = set()
    for r in rows:
        p = provenance(st, [keys[r["method"]]]) if r["method"] in keys else None
        r["detections"] = p.status if p is not None else "unknown"
        names.update(p.simulated if p is not None else ())
    recorded = json.loads(info.get("detector_keys") or "{}")
    names.update(provenance(st, sorted(set(recorded.values()))).simulated)
    return sorted(names)


def _print_run(info: dict[str, Any], st: Any, wall: float | None = None) -> None:
    stages = [s for s in info["stages"]]
    console.print(stage_table(stages, f"run {info['run_id']} ({info['config_name']}, config "
                                      f"{info['config_hash']}): stages"))
    computed = sum(1 for s in stages if s["status"] not in ("cached", "passed"))
    cached = sum(1 for s in stages if s["status"] == "cached")
    console.print(f"{computed} stages computed, {cached} from the cache"
                  + (f"; wall time {wall:.1f} s" if wall is not None else ""))
    rows = _rows(info, st)
    sims = _simulated(info, st, rows)
    presets = _presets(info)
    console.print(method_table(rows, f"methods on {info['dataset']} {info['evaluate_split']} "
                               f"(preset{'s' if len(presets) > 1 else ''} "
                               f"{', '.join(presets) or 'none'}; mAP in %)"))
    if sims:
        console.print(f"[bold red]SIMULATED[/]: these detections come from simulated detectors "
                      f"({', '.join(sims)}); the figures are not results of a real detector.",
                      soft_wrap=True)
    if info.get("report_path"):
        console.print(f"report: {info['report_path']}")


@app.command()
def serve(
    config: Annotated[str, typer.Argument(help="A shipped config name or a TOML file.")],
    cron: Annotated[str, typer.Option(help="Cron schedule, e.g. '0 3 * * *'.")],
    store: StoreOpt = None,
    name: Annotated[str | None, typer.Option(help="Deployment name (default: config name).")
                    ] = None,
) -> None:
    """Serve the benchmark flow as a scheduled deployment on a Prefect server.

    Needs ``PREFECT_API_URL`` pointing at a running server (``prefect server start``); serves
    until interrupted.
    """
    from lt3d.config import config_source, parse_config
    from lt3d.io.store import Store
    from lt3d.runtime import configure_prefect

    st = Store(store)
    try:
        text, origin = config_source(config)
        cfg = parse_config(text, origin)
        if not os.environ.get("PREFECT_API_URL"):
            raise LT3DError("expected PREFECT_API_URL to name a running Prefect server "
                            "(start one with `prefect server start`; see the README)")
        configure_prefect(st.root)
        from flows.serve import serve_benchmark

        serve_benchmark(cfg.name if name is None else name, config, text,
                        str(st.root.resolve()), cron)
    except LT3DError as exc:
        raise _fail(exc) from None


@runs_app.command("ls")
def runs_ls(store: StoreOpt = None,
            limit: Annotated[int, typer.Option(help="Newest N runs.")] = 20) -> None:
    """List the runs, newest first."""
    from lt3d.pipeline.registry import Registry

    rows = Registry(store).runs(limit).to_pylist()
    t = Table(title=f"runs ({len(rows)} shown)", title_justify="left")
    t.add_column("run_id", no_wrap=True, min_width=24)
    for c in ("config", "hash", "status", "started (UTC)", "s", "code"):
        t.add_column(c, overflow="fold")
    for r in rows:
        t.add_row(r["run_id"], r["config_name"], r["config_hash"], r["status"],
                  str(r["started_at"])[:19], "-" if r["seconds"] is None else
                  f"{r['seconds']:.1f}", r["code_version"])
    console.print(t)


@runs_app.command("show")
def runs_show(run: Annotated[str, typer.Argument(help="Run id, prefix, latest or latest~N.")],
              store: StoreOpt = None) -> None:
    """A run's stages (status, time, why) and its method table."""
    from lt3d.io.store import Store
    from lt3d.pipeline.registry import Registry

    st = Store(store)
    try:
        info = Registry(st).run(run)
    except LT3DError as exc:
        raise _fail(exc) from None
    console.print(f"run {info['run_id']}: {info['status']}, code {info['code_version']}, "
                  f"detectors {info['detector_keys']}")
    if info.get("error"):
        console.print(f"[red]error:[/] {info['error']}")
    _print_run(info, st)


@runs_app.command("compare")
def runs_compare(
    a: Annotated[str, typer.Argument(help="The baseline run.")],
    b: Annotated[str, typer.Argument(help="The run compared with it.")],
    store: StoreOpt = None,
    threshold: Annotated[float, typer.Option(help="A drop larger than this is a regression.")
                         ] = 0.01,
    preset: Annotated[str | None, typer.Option(help="Only this evaluation preset.")] = None,
    all_rows: Annotated[bool, typer.Option("--all", help="Print every delta.")] = False,
) -> None:
    """Per-class deltas of run B against run A; exit 1 when any regression is found."""
    from lt3d.pipeline.registry import Registry, compare_runs

    try:
        rows = compare_runs(Registry(store), a, b, threshold).to_pylist()
    except LT3DError as exc:
        raise _fail(exc) from None
    if preset:
        rows = [r for r in rows if r["preset"] == preset]
    regressions = [r for r in rows if r["regression"]]
    changed = [r for r in rows if r["delta"] is not None and r["delta"] != 0]
    shown = rows if all_rows else (regressions or changed)
    # One line, not a table title (rich would wrap that to the table's width).
    console.print(f"A {a} -> B {b} (A is the baseline; delta = B - A): {len(regressions)} "
                  f"regressions beyond {threshold}, {len(changed)} changed values of "
                  f"{len(rows)}", highlight=False, soft_wrap=True)
    t = Table()
    for c in ("method", "preset", "metric", "class / group", "lca", "A", "B", "delta", ""):
        t.add_column(c)
    for r in shown[:200]:
        t.add_row(r["method"], r["preset"], r["metric"],
                  str(r["class_name"] or r["group_name"] or "(all)"), _fmt(r["lca"]),
                  _fmt(r["value_a"], 4), _fmt(r["value_b"], 4), _fmt(r["delta"], 4),
                  "[red]REGRESSION[/]" if r["regression"] else "")
    console.print(t)
    for r in regressions:  # one plain line each, for the logs of a scheduled job
        console.print(f"REGRESSION {r['method']} {r['preset']} {r['metric']} "
                      f"{r['class_name'] or r['group_name'] or '(all)'} lca={_fmt(r['lca'])}: "
                      f"{_fmt(r['value_a'], 4)} -> {_fmt(r['value_b'], 4)} "
                      f"({_fmt(r['delta'], 4)})", highlight=False, soft_wrap=True)
    if regressions:
        raise typer.Exit(code=1)


def main() -> None:  # pragma: no cover - for `python -m lt3d.pipeline.cli`
    """Run the commands standalone."""
    sys.exit(app())
