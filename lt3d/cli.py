"""The ``lt3d`` command line. Each command calls one library function; logging is set up here.

Start-up is kept light: this module and the command modules it mounts import only typer, rich
and the standard library at module level; each command imports the library code it runs (and
with it numpy, pyarrow, numba, scipy, DuckDB ...) inside its function
(``tests/test_lazy_imports.py``).
"""

from __future__ import annotations

import errno
import json
import logging
import os
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table
from typer.core import TyperGroup

from lt3d.cliutil import JsonStrictOpt, StoreOpt, console, err_console, json_text
from lt3d.cliutil import fail as _fail
from lt3d.errors import LT3DError


class _Group(TyperGroup):
    """The top-level command group: an error that reaches it exits 2 with a message.

    An :class:`~lt3d.errors.LT3DError` or :class:`OSError` that a command lets through (a
    read-only store, a full disk, a file where a folder is expected) is printed as
    ``error: <the file>: <strerror>`` (:func:`lt3d.cliutil.fail`) instead of a traceback. A
    broken pipe is left to click, and ``KeyboardInterrupt`` is not caught.
    """

    def invoke(self, ctx: Any) -> Any:
        try:
            return super().invoke(ctx)
        except LT3DError as exc:
            raise _fail(exc) from None
        except OSError as exc:
            if exc.errno == errno.EPIPE:
                raise
            raise _fail(exc) from None


app = typer.Typer(
    cls=_Group,
    name="lt3d",
    help="Long-Tailed 3D Detection: ingest, detect, fuse, evaluate and report.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
ingest_app = typer.Typer(help="Ingest a dataset into the store.", no_args_is_help=True)
app.add_typer(ingest_app, name="ingest")
export_app = typer.Typer(help="Export a dataset and its detections (MCAP for Foxglove).",
                         no_args_is_help=True)
app.add_typer(export_app, name="export")


@export_app.command("mcap")
def export_mcap_cmd(
    out: Annotated[Path, typer.Option(help="A .mcap file (one scene) or a folder (one "
                                           "<scene>.mcap per scene).")],
    dataset: Annotated[str | None, typer.Option(help="Dataset name (default: the run's).")] = None,
    split: Annotated[str | None, typer.Option(
        help="Split to export (default: the run's evaluated split).")] = None,
    detections: Annotated[list[str] | None, typer.Option(
        "--detections", help="Detection cache key (or unique prefix), 3D or 2D; repeatable.")
    ] = None,
    run: Annotated[str | None, typer.Option(
        help="A benchmark run (id, prefix, latest): add its detection and fused sets.")] = None,
    scene: Annotated[list[str] | None, typer.Option(
        "--scene", help="Only this scene of the split (by name); repeatable.")] = None,
    min_score: Annotated[float, typer.Option(
        help="Leave out detections scored below this.")] = 0.0,
    store: StoreOpt = None,
) -> None:
    """Write a split's sensor data, GT and detections as MCAP, to open in Foxglove.

    Foxglove schemas in the layout of Foxglove's nuScenes converter (which `lt3d ingest mcap`
    reads), plus the ego pose at every capture time, the record tokens and detection topics.
    """
    import time

    from lt3d.io.store import Store
    from lt3d.mcap.export import export_mcap, run_keys, run_selection

    try:
        st = Store(store)
        keys = list(detections or [])
        if run is not None:
            sel = run_selection(st, run)
            dataset, split = dataset or sel.dataset, split or sel.split
        if dataset is None or split is None:
            raise LT3DError("expected --dataset and --split (or a --run that records them)")
        ds = st.open_dataset(dataset)
        if run is not None:
            keys = list(detections or []) + run_keys(st, sel, ds, split)
        t0 = time.perf_counter()
        res = export_mcap(ds, split, out, detections=keys, scenes=scene, store=st,
                          min_score=min_score,
                          on_scene=lambda name: err_console.print(f"  {name}", highlight=False))
        secs = time.perf_counter() - t0
    except LT3DError as exc:
        raise _fail(exc) from None
    mb = res.bytes / 1e6
    console.print(f"exported {len(res.files)} scene(s) of {ds.name}/{split} to {res.out}: "
                  f"{res.messages} messages, {mb:.1f} MB in {secs:.1f} s "
                  f"({mb / max(secs, 1e-9):.0f} MB/s)", highlight=False)
    for key, n in res.detections.items():
        console.print(f"detections {key}: {n} boxes", highlight=False)
    if res.metadata_only:
        console.print(f"metadata-only dataset (no sensor file under {ds.dataroot}): poses, "
                      "calibration, boxes and detections exported, no point clouds or images",
                      highlight=False)
    elif res.missing_files:
        console.print(f"{res.missing_files} of {res.sensor_files} sensor files missing under "
                      f"{ds.dataroot}: their point clouds / images were left out", highlight=False)
    for why, n in res.skipped.items():
        console.print(f"not carried: {n} {why} record(s) (transforms only)", highlight=False)
    for note in res.notes:
        console.print(note, highlight=False)


def _mount_detections() -> None:
    from lt3d.detections.cli import app as detections_app

    app.add_typer(detections_app, name="detections", help="Detection tables in the cache.")


_mount_detections()


def _mount_fusion() -> None:
    from lt3d.fusion import cli as fusion_cli

    app.command("calibrate")(fusion_cli.calibrate)
    app.command("ablate")(fusion_cli.ablate)


_mount_fusion()


def _mount_reports() -> None:
    from lt3d.reports import cli as reports_cli

    for command in reports_cli.app.registered_commands:
        app.registered_commands.append(command)


_mount_reports()


def _mount_pipeline() -> None:
    from lt3d.pipeline import cli as pipeline_cli

    app.command("benchmark")(pipeline_cli.benchmark)
    app.command("serve")(pipeline_cli.serve)
    app.add_typer(pipeline_cli.runs_app, name="runs")
    from lt3d.pipeline.store_cli import gc

    app.command("gc")(gc)


_mount_pipeline()


def _mount_mcap() -> None:
    from lt3d.mcap import cli as mcap_cli

    ingest_app.command("mcap")(mcap_cli.ingest_mcap_cmd)
    app.add_typer(mcap_cli.app, name="mcap", help="MCAP recordings: inspect.")


_mount_mcap()


def _mount_models() -> None:
    from lt3d.models.cli import app as models_app

    app.add_typer(models_app, name="train")


_mount_models()


def _mount_av2() -> None:
    from lt3d.io.av2 import cli as av2_cli

    ingest_app.command("av2")(av2_cli.ingest_av2_cmd)


_mount_av2()




def configure_environment() -> None:
    """The one place where process-wide settings are made (logging now; Prefect later)."""
    from rich.logging import RichHandler

    level = os.environ.get("LT3D_LOG_LEVEL", "INFO").upper()
    logging.basicConfig(
        level=level,
        format="%(message)s",
        handlers=[RichHandler(console=err_console, show_path=False, show_time=False)],
        force=True,
    )
    from lt3d.runtime import configure_logging

    configure_logging(level)


@app.callback()
def _main() -> None:
    configure_environment()




@app.command()
def synth(
    dataroot: Annotated[Path, typer.Argument(help="Where to write the nuScenes-format dataset.")],
    scenes: Annotated[int, typer.Option(help="Number of scenes.")] = 10,
    samples_per_scene: Annotated[int, typer.Option(help="Key frames per scene.")] = 20,
    seed: Annotated[int, typer.Option(help="Random seed (same seed, same bytes).")] = 0,
    val_scenes: Annotated[int | None, typer.Option(
        help="How many of the scenes are val scenes (default: 15 % above 10 scenes).")] = None,
    instances_per_scene: Annotated[int | None, typer.Option(
        help="Mean tracked objects per scene (default 32).", min=1)] = None,
    metadata_only: Annotated[bool, typer.Option(
        "--metadata-only", help="Tables, calibration and maps only, no sensor files (no LiDAR "
        "sweeps, no images); the tables are byte-identical to the full world's.")] = False,
    workers: Annotated[int, typer.Option(
        help="Processes writing scenes (same bytes for any number).", min=1)] = 1,
    format_: Annotated[str, typer.Option(
        "--format", help="nuscenes (v1.0 tables) or av2 (the Argoverse 2 sensor-dataset "
        "layout: a scene is a log, a sample a LiDAR sweep).")] = "nuscenes",
) -> None:
    """Write the synthetic world (nuScenes format, or --format av2; SIMULATED data)."""
    from concurrent.futures import ProcessPoolExecutor

    if format_ not in ("nuscenes", "av2"):
        from lt3d.errors import InputError

        raise _fail(InputError(f"expected nuscenes or av2, got {format_!r}", field="--format"))
    pool = ProcessPoolExecutor(workers) if workers > 1 else None
    mapper = None if pool is None else (lambda fn, jobs: pool.map(fn, jobs))
    try:
        if format_ == "av2":
            from lt3d.synth.av2 import generate_av2

            summary = generate_av2(dataroot, logs=scenes, sweeps_per_log=samples_per_scene,
                                   seed=seed, val_logs=val_scenes, metadata_only=metadata_only,
                                   instances_per_log=instances_per_scene, log_map=mapper)
        else:
            from lt3d.synth import generate

            summary = generate(dataroot, scenes=scenes, samples_per_scene=samples_per_scene,
                               seed=seed, val_scenes=val_scenes, metadata_only=metadata_only,
                               instances_per_scene=instances_per_scene, scene_map=mapper)
    except (LT3DError, ValueError, FileExistsError) as exc:
        raise _fail(exc) from None
    finally:
        if pool is not None:
            pool.shutdown()
    if format_ == "av2":
        n_ann = sum(summary["counts"]["annotations_per_category"].values())
        console.print(
            f"synthetic Argoverse 2 world (simulated, seed {seed}"
            + (", metadata only: no sensor files" if metadata_only else "")
            + f") written to {dataroot}: logs {len(summary['logs'])}, sweeps "
            + f"{len(summary['logs']) * samples_per_scene}, annotations {n_ann}")
        return
    tables = summary.get("counts", {}).get("tables", {})
    console.print(
        f"synthetic world (simulated, seed {seed}"
        + (", metadata only: no sensor files" if metadata_only else "")
        + f") written to {dataroot}: "
        + ", ".join(
            f"{k} {tables[k]}"
            for k in ("scene", "sample", "sample_annotation", "sample_data")
            if k in tables
        )
    )


@ingest_app.command("nuscenes")
def ingest_nuscenes_cmd(
    dataroot: Annotated[Path, typer.Argument(help="nuScenes dataset root.")],
    version: Annotated[
        str,
        typer.Option(
            help="Table folder: v1.0-mini, v1.0-trainval or v1.0-test (Lyft: v1.01-train, "
            "v1.01-test)."
        ),
    ] = "v1.0-mini",
    store: StoreOpt = None,
    name: Annotated[
        str | None, typer.Option(help="Dataset name in the store (default nuscenes-<version>).")
    ] = None,
    splits: Annotated[
        Path | None,
        # "\[" keeps rich from reading "[scene names]" as markup (and dropping it).
        typer.Option(
            help='Split lists JSON {"splits": {name: \\[scene names]}} (default official).'
        ),
    ] = None,
    check_files: Annotated[
        bool, typer.Option("--check-files", help="Also check that every sensor file exists.")
    ] = False,
    sweeps: Annotated[
        bool, typer.Option("--sweeps", help="Also ingest non-key-frame sample_data (sweeps).")
    ] = False,
    taxonomy: Annotated[
        str | None,
        typer.Option(
            help="Raw taxonomy of the tables' categories: nuscenes or lyft (lt3d/taxonomy/data/"
            "lyft.toml); default chosen by --version (v1.01-* -> lyft, else nuscenes)."
        ),
    ] = None,
) -> None:
    """Ingest nuScenes v1.0 tables (or tables in that schema, such as Lyft's) as Parquet."""
    from lt3d.data import SplitLists
    from lt3d.io.ingest.nuscenes import ingest_nuscenes

    try:
        split_lists = None
        if splits is not None:
            try:
                split_lists = SplitLists.from_doc(json.loads(splits.read_text()))
            except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
                raise LT3DError(f"{splits}: expected a split-lists JSON file ({exc})") from None
        result = ingest_nuscenes(
            dataroot,
            version,
            store,
            name=name,
            splits=split_lists,
            check_files=check_files,
            sweeps=sweeps,
            taxonomy=taxonomy,
        )
    except LT3DError as exc:
        raise _fail(exc) from None
    console.print(
        f"ingested {result.name} into {result.path}: "
        + ", ".join(f"{k} {v}" for k, v in result.counts.items())
        + f" (raw taxonomy {result.raw_taxonomy})"
    )


@app.command()
def info(
    dataset: Annotated[str, typer.Argument(help="Dataset name in the store.")],
    store: StoreOpt = None,
    taxonomy: Annotated[
        str | None,
        typer.Option(help="Taxonomy to count classes under: nuscenes-lt3d or nuscenes-detection "
                          "(av2-lt3d for AV2); default the dataset's first."),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
    json_strict: JsonStrictOpt = False,
) -> None:
    """Summarise a dataset: scenes, samples and class counts per group and split."""
    from lt3d.io.store import Store
    from lt3d.io.summary import summarize

    try:
        ds = Store(store).open_dataset(dataset)
        summary = summarize(ds, taxonomy)
    except LT3DError as exc:
        raise _fail(exc) from None
    if as_json:
        console.print_json(json_text(summary.as_dict(), strict=json_strict))
        return
    splits = list(summary.splits)
    t = Table(title=f"{ds.name}  (fingerprint {ds.fingerprint[:12]})")
    t.add_column("split")
    for c in ("scenes", "samples", "annotations"):
        t.add_column(c, justify="right")
    for s, v in summary.splits.items():
        t.add_row(s, str(v["scenes"]), str(v["samples"]), str(v["annotations"]))
    console.print(t)
    ct = Table(title=f"annotations per class ({summary.taxonomy})")
    ct.add_column("group")
    ct.add_column("class")
    for s in splits:
        ct.add_column(s, justify="right")
    by_class: dict[str, dict[str, int]] = {}
    groups: dict[str, str | None] = {}
    for cls, grp, split, n in summary.classes:
        by_class.setdefault(cls, {})[split] = n
        groups[cls] = grp
    order = sorted(
        by_class, key=lambda k: {"Many": 0, "Medium": 1, "Few": 2}.get(groups[k] or "", 3)
    )
    for cls in order:
        ct.add_row(groups[cls] or "-", cls, *(str(by_class[cls].get(s, 0)) for s in splits))
    console.print(ct)
    raw = summary.raw_taxonomy or "not recorded"
    console.print(f"raw categories mapped by raw taxonomy {raw}")
    if summary.unmapped:
        console.print(
            "not mapped to a class: " + ", ".join(f"{k} {v}" for k, v in summary.unmapped.items())
        )
        if not any(n for *_, n in summary.classes):
            console.print(
                f"[bold]warning:[/bold] no annotation has a {summary.taxonomy} class: every AP "
                "would be 0; re-ingest with --taxonomy (e.g. lyft for Lyft tables)"
            )
    warnings = ds.manifest.get("warnings") or {}
    if warnings:
        console.print(f"ingestion warnings: {json.dumps(warnings, sort_keys=True)}")


@app.command()
def evaluate(
    submission: Annotated[Path, typer.Argument(
        help="nuScenes detection submission JSON (AV2 presets: an AV2 detection feather).")],
    dataset: Annotated[str | None, typer.Option(help="Dataset name in the store.")] = None,
    split: Annotated[str | None, typer.Option(
        help="Split to evaluate, e.g. val or mini_val.")] = None,
    preset: Annotated[str, typer.Option(
        help="Evaluation preset: nuscenes, lt3d, av2 or av2-lt3d.")] = "lt3d",
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("eval"),
    store: StoreOpt = None,
    confusion: Annotated[bool, typer.Option(help="Confusion within superclasses.")] = False,
    by_distance: Annotated[bool, typer.Option(help="AP per ego-distance bin.")] = False,
    by_visibility: Annotated[bool, typer.Option(help="Recall per visibility level.")] = False,
    by_superclass: Annotated[bool, typer.Option(help="Recall per superclass.")] = False,
    per_box: Annotated[bool, typer.Option(
        "--per-box/--no-per-box",
        help="Also write the per-box tables eval_detections/eval_gt.parquet (for SQL).")] = False,
    gt: Annotated[Path | None, typer.Option(
        help="AV2 presets: ground-truth box feather (instead of --dataset/--split).")] = None,
    av2_root: Annotated[Path | None, typer.Option(
        help="AV2 presets with --gt: av2's dataset_dir (log folders with map/ and poses).")] = None,
    roi: Annotated[bool, typer.Option(
        "--roi/--no-roi", help="AV2 presets: evaluate only boxes in the map's ROI.")] = True,
    compat: Annotated[str | None, typer.Option(
        help="av2-lt3d: 'upstream' reproduces av2 0.3.4's evaluate_hierarchy.")] = None,
    train_counts: Annotated[Path | None, typer.Option(
        help="av2-lt3d: JSON of category -> train-split box count (the Many/Medium/Few groups)."
    )] = None,
    train_dataset: Annotated[str | None, typer.Option(
        help="av2-lt3d: an AV2 dataset in the store whose train logs give the groups.")] = None,
) -> None:
    """Evaluate a submission: metrics_summary.json and curves (--per-box: per-box tables)."""
    from lt3d.metrics.presets import preset_kind
    from lt3d.metrics.run import run_evaluate

    try:
        kind = preset_kind(preset)
    except LT3DError as exc:
        raise _fail(exc) from None
    if kind == "av2":
        _evaluate_av2(submission, preset, out, dataset=dataset, split=split, store=store,
                      gt=gt, av2_root=av2_root, roi=roi, compat=compat, per_box=per_box,
                      train_counts=train_counts, train_dataset=train_dataset)
        return
    if (gt is not None or av2_root is not None or compat is not None or not roi
            or train_counts is not None or train_dataset is not None):
        raise _fail(LT3DError(f"preset {preset}: --gt, --av2-root, --no-roi, --compat, "
                              "--train-counts and --train-dataset are options of the AV2 "
                              "presets (av2, av2-lt3d)"))
    if dataset is None or split is None:
        raise _fail(LT3DError(f"preset {preset}: --dataset and --split are required"))

    flags = {
        "confusion": confusion,
        "distance": by_distance,
        "visibility": by_visibility,
        "superclass": by_superclass,
    }
    try:
        res = run_evaluate(
            submission, dataset, split, preset, out, store, tuple(k for k, v in flags.items() if v),
            per_box=per_box,
        )
    except LT3DError as exc:
        raise _fail(exc) from None
    s = res.summary
    console.print(
        f"preset {res.preset.name} v{res.preset.version} ({res.preset.config_hash()}): "
        f"mAP {s['mean_ap']:.4f}  NDS {s['nd_score']:.4f}  ({s['eval_time']:.2f} s)"
    )
    if "hierarchy" in s:
        h = s["hierarchy"]
        g = s["groups"]
        console.print(
            "mAP_H  "
            + "  ".join(f"{k} {v['mean_ap']:.4f}" for k, v in h.items())
            + "   groups LCA0  "
            + "  ".join(f"{k} {g[k]['LCA0']:.4f}" for k in g)
        )
    console.print(f"written to {out}")


def _evaluate_av2(submission: Path, preset: str, out: Path, *, dataset: str | None,
                  split: str | None, store: Path | None, gt: Path | None,
                  av2_root: Path | None, roi: bool, compat: str | None, per_box: bool,
                  train_counts: Path | None, train_dataset: str | None) -> None:
    """``lt3d evaluate`` under an AV2 preset: run it, print av2's rounded table."""
    from lt3d.metrics.av2.run import load_train_counts, run_evaluate_av2

    if compat not in (None, "upstream"):
        raise _fail(LT3DError(f"--compat: expected 'upstream', got {compat!r}"))
    try:
        counts = load_train_counts(train_counts) if train_counts is not None else None
        _res, s = run_evaluate_av2(submission, preset, out, dataset=dataset, split=split,
                                  store=store, gt=gt, av2_root=av2_root, roi=roi,
                                  compat=compat == "upstream", per_box=per_box,
                                  train_counts=counts, train_dataset=train_dataset)
    except LT3DError as exc:
        raise _fail(exc) from None
    table = Table(title=f"preset {s['preset']} v{s['version']} ({s['config_hash']}), "
                        f"ROI {'on' if s['roi'] else 'off'}")
    table.add_column("category")
    for k in ("AP", "ATE", "ASE", "AOE", "CDS"):
        table.add_column(k, justify="right")
    rows = {**s["rounded"]["categories"], "AVERAGE_METRICS": s["rounded"]["average"]}
    for cat, row in rows.items():
        table.add_row(cat, *(f"{row[k]:.3f}" for k in ("AP", "ATE", "ASE", "AOE", "CDS")))
    console.print(table)
    if "hierarchy" in s:
        console.print("mAP_H  " + "  ".join(
            f"{k} {v['mean_ap']:.4f}" for k, v in s["hierarchy"].items()
            if v.get("mean_ap") is not None))
        if s.get("groups"):
            console.print("groups LCA0  " + "  ".join(
                f"{g} {v['LCA0']:.4f}" for g, v in s["groups"].items() if "LCA0" in v)
                + f"   ({s['groups_source']})")
        for w in s.get("warnings", []):
            console.print(f"note: {w}")
    console.print(f"({s['eval_time']:.2f} s) written to {out}")


@app.command()
def detect(
    detector: Annotated[str, typer.Argument(help="Registered detector, e.g. sim-lidar.")],
    dataset: Annotated[str, typer.Option(help="Dataset name in the store.")],
    split: Annotated[str, typer.Option(help="Split to run on.")],
    store: StoreOpt = None,
    seed: Annotated[int, typer.Option(help="Seed of the simulated detectors.")] = 0,
    param: Annotated[
        list[str] | None, typer.Option("--set", help="Override a profile parameter: KEY=JSON.")
    ] = None,
    key_out: Annotated[
        Path | None, typer.Option(help="Also write the cache key to this file.")
    ] = None,
    force: Annotated[bool, typer.Option(
        "--force", help="Recompute even when the result is stored.")] = False,
    weights: Annotated[Path | None, typer.Option(
        help="Checkpoint folder of a learned detector (default: its shipped one).")] = None,
    model: Annotated[Path | None, typer.Option(
        help="Model spec TOML of a user's model (onnx-2d, torchscript-2d, torchvision-2d).")
    ] = None,
) -> None:
    """Run a detector over a split into the detection cache (scene by scene, resumable)."""
    from rich.progress import Progress

    from lt3d.detectors.registry import get_detector
    from lt3d.detectors.run import run_detector
    from lt3d.io.store import Store

    overrides = {}
    for item in param or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise _fail(LT3DError(f"--set: expected KEY=VALUE, got {item!r}"))
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    for opt, path in (("weights", weights), ("model", model)):
        if path is not None:
            overrides[opt] = str(path)
    try:
        from lt3d.detectors.sim import TAXONOMY, detector_params, taxonomy_of_dataset

        reg = get_detector(detector)
        st = Store(store)
        known = dataset in st.list_datasets()
        taxonomy = taxonomy_of_dataset(st.open_dataset(dataset)) if known else TAXONOMY
        # checked (against the dataset taxonomy's profile) before anything is read or written
        detector_params(reg, overrides, taxonomy, label="--set")
        ds = st.open_dataset(dataset)
        n = sum(1 for s in ds.read("scenes").column("splits").to_pylist() if split in s)
        with Progress(console=err_console, transient=True) as progress:
            task = progress.add_task(f"{detector} on {dataset}/{split}", total=n)
            entry = run_detector(detector, dataset, split, store, seed=seed,
                                 overrides=overrides,
                                 on_scene=lambda _s: progress.advance(task), force=force)
    except (LT3DError, ValueError) as exc:
        raise _fail(exc) from None
    label = " (SIMULATED)" if reg.simulated else ""
    console.print(f"{detector}{label}: {entry.status}, key {entry.key}, {entry.rows} rows")
    if key_out is not None:
        key_out.parent.mkdir(parents=True, exist_ok=True)
        key_out.write_text(entry.key + "\n")


@app.command("evaluate-2d")
def evaluate_2d_cmd(
    key: Annotated[str, typer.Argument(help="Cache key of 2D detections.")],
    dataset: Annotated[str, typer.Option(help="Dataset name in the store.")],
    split: Annotated[str, typer.Option(help="Split to evaluate.")],
    store: StoreOpt = None,
    out: Annotated[Path | None, typer.Option(help="Write the result as JSON here.")] = None,
    json_strict: JsonStrictOpt = False,
) -> None:
    """COCO 2D mAP of camera detections against the projected 3D GT."""
    from lt3d.detections.cache import DetectionCache
    from lt3d.io.store import Store
    from lt3d.metrics.eval2d import evaluate_2d

    try:
        st = Store(store)
        cache = DetectionCache(st)
        entry = cache.get(key)
        if entry.table != "detections_2d":
            raise LT3DError(f"{key}: expected 2D detections, got {entry.table}")
        res = evaluate_2d(st.open_dataset(dataset), split, cache.open(entry.key), entry.taxonomy)
    except LT3DError as exc:
        raise _fail(exc) from None
    t = Table(title=f"2D detection AP of {entry.key} on {dataset}/{split} (projected 3D GT)")
    for c in ("class", "GT", "AP", "AP50"):
        t.add_column(c, justify="left" if c == "class" else "right")
    for c in res.classes:
        if res.num_gt[c]:
            t.add_row(c, str(res.num_gt[c]), f"{res.ap[c]:.3f}", f"{res.ap50[c]:.3f}")
    console.print(t)
    console.print(f"mAP {res.map:.4f}  mAP50 {res.map50:.4f}")
    if out is not None:
        out.write_text(json_text(res.as_dict(), strict=json_strict, indent=2) + "\n")


@app.command()
def fuse(
    method: Annotated[str, typer.Argument(help="mmlf, mmlf-reference, mmf, agreement-only, ...")],
    dataset: Annotated[str, typer.Option(help="Dataset name in the store.")],
    split: Annotated[str, typer.Option(help="Split.")],
    lidar: Annotated[str, typer.Option(help="Cache key of the LiDAR 3D detections.")],
    camera: Annotated[
        str | None, typer.Option(help="Cache key of the 2D (or, for mmf, camera 3D) detections.")
    ] = None,
    store: StoreOpt = None,
    param: Annotated[list[str] | None, typer.Option(
        "--set", help="Override a fusion parameter: KEY=VALUE (VALUE as JSON, else a string; "
                      "TABLE.CLASS=VALUE for one class of a per-class table, e.g. "
                      "factor.child=3.0). Repeatable; applied after --params.")] = None,
    params_file: Annotated[Path | None, typer.Option(
        "--params", help="TOML file of parameter overrides (the keys of the preset files, "
                         "per-class tables as [factor] etc.).")] = None,
    calibration: Annotated[str | None, typer.Option(
        help="Calibration artifact (key or JSON path) of METHOD: its parameters are applied "
             "first, then --params and --set.")] = None,
    key_out: Annotated[Path | None, typer.Option(help="Write the fused key here.")] = None,
    force: Annotated[bool, typer.Option(
        "--force", help="Recompute even when the result is stored.")] = False,
) -> None:
    """Fuse cached LiDAR detections with camera detections into a new cache entry.

    Parameter overrides are checked against the preset's parameter schema before anything is
    read: an unknown key or a bad value exits 2 naming the key.
    """
    from lt3d.fusion.params import check_overrides, load_params_file, merge_overrides, parse_set
    from lt3d.fusion.run import run_fuse

    try:
        from_file = load_params_file(params_file) if params_file is not None else {}
        if params_file is not None:
            check_overrides(method, from_file, origin=str(params_file))
        from_set = parse_set(param or [])
        check_overrides(method, from_set)
        overrides = merge_overrides(from_file, from_set)
        check_overrides(method, overrides, origin="--params/--set")
        entry = run_fuse(method, dataset, split, lidar, camera, store,
                         params=overrides or None, calibration=calibration, force=force)
    except (LT3DError, ValueError) as exc:
        raise _fail(exc) from None
    console.print(f"fused-{method}: {entry.status}, key {entry.key}, {entry.rows} rows"
                  f" (scores in {entry.score_domain})")
    if key_out is not None:
        key_out.parent.mkdir(parents=True, exist_ok=True)
        key_out.write_text(entry.key + "\n")


@app.command("noise-study")
def noise_study_cmd(
    dataset: Annotated[str, typer.Option(help="Dataset name in the store.")],
    split: Annotated[str, typer.Option(help="Split.")],
    lidar: Annotated[str, typer.Option(help="Cache key of the LiDAR detections.")],
    camera: Annotated[str, typer.Option(help="Cache key of the 2D detections.")],
    method: Annotated[str, typer.Option(help="Late-fusion method.")] = "mmlf",
    seed: Annotated[int, typer.Option(help="Seed of the calibration errors.")] = 0,
    store: StoreOpt = None,
) -> None:
    """Late-fusion mAP under camera calibration noise (translation, yaw/pitch/roll)."""
    from lt3d.fusion.noise import noise_study

    try:
        rows = noise_study(dataset, split, lidar, camera, store, method=method, seed=seed)
    except (LT3DError, ValueError) as exc:
        raise _fail(exc) from None
    t = Table(title=f"{method} under calibration noise ({dataset}/{split}, seed {seed})")
    for c in ("translation sigma", "rotation sigma", "All", "Many", "Medium", "Few", "NDS"):
        t.add_column(c, justify="right")
    for r in rows:
        t.add_row(f"{r.translation_sigma_m:.2f} m", f"{r.rotation_sigma_deg:.0f} deg",
                  *(f"{100 * r.groups[g]:.1f}" for g in ("All", "Many", "Medium", "Few")),
                  f"{100 * r.nd_score:.1f}")
    console.print(t)
