"""``lt3d report RUN``: one recorded run as a self-contained HTML page and its Markdown twin.

Written to ``<store>/reports/<run_id>/`` (or ``out_dir``): ``report.html`` (CSS inline, every
figure a base64 PNG data URI, no external reference), ``report.md`` (the same sections, the
figures as files in ``figures/``). The folder is built in a temporary folder beside it and
renamed into place, so a report is visible complete or not at all. The same store gives the same
bytes: figures are rendered without metadata at fixed sizes, and the only times shown are the
run's recorded start and end.

Sections (``<section id=...>``), and where their data comes from:

1. ``method-table``: the run's header (``runs`` row, ``run_stages``) and, per method of the
   ``lt3d`` preset, All / Many / Medium / Few mAP at LCA 0, mAP_H at LCA 1 and 2 (All) and NDS
   (``run_metrics``: ``group_map`` and ``nds``).
2. ``class-histogram``: GT boxes per class in the evaluated split (``eval_gt.parquet`` of the
   first method's evaluation; else the dataset's annotations of the split), log scale.
3. ``ap-per-class``: per-class AP (``ap_mean`` at LCA 0) of every method, with the GT count.
4. ``pr-curves``: 101-point PR curves at LCA 0 and 2 m (``metrics_details.parquet``) of the most
   frequent Many class and the two most frequent Few classes with GT.
5. ``confusion``: row-normalised confusion within each superclass
   (``breakdown_confusion.parquet``) of the fused method and of LiDAR only.
6. ``distance-visibility``: mAP per ego-distance bin (``breakdown_distance.parquet``; the mean
   over the classes with GT in the bin) and recall per visibility level
   (``breakdown_visibility.parquet``, all classes).
7. ``ablation``: the rows of ``lt3d ablate --out <store>/ablation/<run_id>.json`` when that file
   exists; otherwise the section says so and shows the run's own methods in ablation order.
8. ``gallery``: samples where fusion relabelled, removed or suppressed a LiDAR box
   (:mod:`lt3d.reports.gallery`).
"""

from __future__ import annotations

import base64
import html
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.errors import InputError, LT3DError
from lt3d.io.parquet import read_table
from lt3d.io.store import Store, in_split, staged_dir
from lt3d.pipeline.registry import Registry
from lt3d.reports import gallery, plots
from lt3d.taxonomy import GROUPS
from lt3d.typing import NDArrayF64, NDArrayI64

PRESET = "lt3d"
LIDAR_METHOD = "lidar-only"
SECTIONS = (
    ("method-table", "Methods and run"),
    ("class-histogram", "GT boxes per class"),
    ("ap-per-class", "AP per class"),
    ("pr-curves", "Precision-recall curves"),
    ("confusion", "Confusion within superclasses"),
    ("distance-visibility", "AP by distance and recall by visibility"),
    ("ablation", "Ablation"),
    ("gallery", "Gallery: where fusion changed a LiDAR box"),
)
METHOD_COLUMNS = ("All", "Many", "Medium", "Few", "mAP_H LCA1", "mAP_H LCA2", "NDS")
NO_ABLATION = "No ablation recorded for this run"
PR_THRESHOLD_M = 2.0


# -- the document model --------------------------------------------------------------------------
@dataclass(frozen=True)
class Text:
    """A paragraph."""

    text: str


@dataclass(frozen=True)
class Facts:
    """A definition list of (name, value)."""

    items: tuple[tuple[str, str], ...]


@dataclass(frozen=True)
class Table:
    """A table of formatted cells (numeric columns are right-aligned)."""

    columns: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    caption: str = ""
    table_id: str = ""


@dataclass(frozen=True)
class Image:
    """A PNG figure; ``name`` is its file name (without ``.png``) in ``figures/``."""

    name: str
    png: bytes
    alt: str
    caption: str = ""


Block = Text | Facts | Table | Image


@dataclass
class Section:
    """A section: its id, ``<h2>`` title and blocks."""

    id: str
    title: str
    blocks: list[Block] = field(default_factory=list)


@dataclass(frozen=True)
class ReportPaths:
    """Where a report was written.

    Attributes:
        html: the self-contained page.
        markdown: its Markdown twin.
        figures_dir: the Markdown twin's figures.
    """

    html: Path
    markdown: Path
    figures_dir: Path


# -- formatting ----------------------------------------------------------------------------------
def pct(v: float | None) -> str:
    """A value in [0, 1] as a percentage with one decimal; ``n/a`` when undefined."""
    return f"{100 * v:.1f}" if v is not None and math.isfinite(v) else "n/a"


def _when(t: Any) -> str:
    return t.isoformat(timespec="seconds") if isinstance(t, datetime) else "n/a"


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


# -- inputs --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MethodData:
    """One evaluated method of the run: its registry row and its evaluation folder."""

    method: str
    detections_key: str
    evaluation_key: str
    eval_dir: Path
    summary: Mapping[str, Any] | None

    def table(self, name: str) -> pa.Table | None:
        """``<name>.parquet`` of the evaluation (validated), or None when absent."""
        path = self.eval_dir / f"{name}.parquet"
        return read_table(path, name) if path.is_file() else None


class _Metrics:
    """The run's ``run_metrics`` rows of one preset, by key."""

    def __init__(self, table: pa.Table, preset: str) -> None:
        self.values: dict[tuple[Any, ...], float] = {}
        for r in table.filter(pc.field("preset") == preset).to_pylist():
            key = (r["method"], r["metric"], r["class_name"], r["group_name"], r["lca"],
                   r["dist_th_m"])
            self.values[key] = float(r["value"])

    def get(self, method: str, metric: str, *, cls: str | None = None, group: str | None = None,
            lca: int | None = None, dist: float | None = None) -> float:
        return self.values.get((method, metric, cls, group, lca, dist), float("nan"))

    def method_row(self, method: str) -> tuple[float, ...]:
        """All, Many, Medium, Few (LCA 0), All at LCA 1 and 2, NDS."""
        return (*(self.get(method, "group_map", group=g, lca=0) for g in ("All", *GROUPS)),
                self.get(method, "group_map", group="All", lca=1),
                self.get(method, "group_map", group="All", lca=2),
                self.get(method, "nds"))


@dataclass
class _Run:
    store: Store
    run: dict[str, Any]
    preset: str
    preset_note: str
    methods: list[MethodData]
    metrics: _Metrics
    classes: list[str]
    groups: dict[str, str]
    counts: dict[str, int]
    count_source: str

    @property
    def run_id(self) -> str:
        return str(self.run["run_id"])

    @property
    def summary(self) -> Mapping[str, Any]:
        """The first method's metrics_summary.json (empty when none is readable)."""
        return next((m.summary for m in self.methods if m.summary is not None), None) or {}

    @property
    def dataset(self) -> str | None:
        """The run's dataset: recorded at the run's end, else the evaluations' dataset."""
        got = self.run.get("dataset") or self.summary.get("dataset", {}).get("name")
        return str(got) if got else None

    @property
    def detector_keys(self) -> dict[str, str]:
        """Role -> cache key: recorded at the run's end, else from its ``detect`` stages."""
        raw = self.run.get("detector_keys")
        if raw:
            return dict(json.loads(raw))
        return {s["slot"].split(":")[1]: s["key"] for s in self.run["stages"]
                if s["stage"] == "detect" and s["key"] and s["slot"].count(":") >= 1}

    def lidar_method(self) -> MethodData | None:
        lidar_key = self.detector_keys.get("lidar")
        for m in self.methods:
            if m.method == LIDAR_METHOD or m.detections_key == lidar_key:
                return m
        return None

    def fused_method(self) -> MethodData | None:
        lidar = self.lidar_method()
        rest = [m for m in self.methods if m is not lidar]
        for m in rest:
            if m.method == "mmlf":
                return m
        return rest[0] if rest else None

    def display_classes(self) -> list[str]:
        """Classes by group (Many, Medium, Few, none), then by GT count, then name."""
        rank = {g: i for i, g in enumerate(GROUPS)}
        return sorted(self.classes, key=lambda c: (rank.get(self.groups.get(c, ""), len(rank)),
                                                   -self.counts.get(c, 0), c))


def _load_run(store: Store, run: str) -> _Run:
    reg = Registry(store)
    row = reg.run(run)
    presets = sorted({m["preset"] for m in row["methods"]})
    if not presets:
        raise InputError(f"run {row['run_id']} has no evaluated method", record=row["run_id"],
                         field="run_methods")
    preset = PRESET if PRESET in presets else presets[0]
    note = "" if preset == PRESET else (
        f"The run has no {PRESET!r} evaluation; the tables show preset {preset!r}.")
    methods = []
    for m in row["methods"]:
        if m["preset"] != preset:
            continue
        d = store.root / "evaluations" / m["evaluation_key"]
        s = d / "metrics_summary.json"
        methods.append(MethodData(m["method"], m["detections_key"], m["evaluation_key"], d,
                                  json.loads(s.read_text()) if s.is_file() else None))
    summary = next((m.summary for m in methods if m.summary is not None), None)
    classes: list[str] = list(summary["mean_dist_aps"]) if summary else []
    groups: dict[str, str] = {}
    for g in GROUPS:
        for c in (summary or {}).get("groups", {}).get(g, {}).get("classes", []):
            groups[str(c)] = g
    metrics = _Metrics(reg.metrics(row["run_id"]), preset)
    if not classes:
        classes = sorted({k[2] for k in metrics.values if k[1] == "ap_mean" and k[2]})
    counts, source = _gt_counts(store, row, methods, classes)
    return _Run(store, row, preset, note, methods, metrics, classes, groups, counts, source)


def _gt_counts(store: Store, row: Mapping[str, Any], methods: Sequence[MethodData],
               classes: Sequence[str]) -> tuple[dict[str, int], str]:
    """GT boxes per class: the evaluated GT, else the dataset's annotations of the split."""
    for m in methods:
        gt = m.table("eval_gt")
        if gt is not None:
            names = gt.column("class_name").to_numpy(zero_copy_only=False)
            got = _count(names, classes)
            return got, f"eval_gt.parquet of {m.method} (GT kept by the {PRESET} filters)"
    meta = next((m.summary for m in methods if m.summary is not None), None) or {}
    dataset = row.get("dataset") or meta.get("dataset", {}).get("name")
    split = row.get("evaluate_split") or meta.get("dataset", {}).get("split")
    if dataset and split:
        try:
            ds = store.open_dataset(str(dataset))
        except LT3DError:
            return {c: 0 for c in classes}, "no evaluated GT and no dataset"
        samples = ds.read("samples", columns=["sample_token", "splits"])
        tokens = samples.filter(in_split(samples.column("splits"), str(split)))
        ann = ds.read("annotations", columns=["sample_token", "class_nuscenes_lt3d"])
        ann = ann.filter(pc.is_in(ann.column("sample_token"), tokens.column("sample_token")))
        names = ann.column("class_nuscenes_lt3d").drop_null().to_numpy(zero_copy_only=False)
        return _count(names, classes), f"annotations of {dataset} {split} (unfiltered)"
    return {c: 0 for c in classes}, "no evaluated GT and no dataset"


def _count(names: Any, classes: Sequence[str]) -> dict[str, int]:
    uniq, n = np.unique(np.asarray(names, dtype=object).astype(str), return_counts=True)
    got = dict(zip(uniq.tolist(), n.tolist(), strict=True))
    return {c: int(got.get(c, 0)) for c in classes}


# -- sections ------------------------------------------------------------------------------------
def _method_section(r: _Run) -> list[Block]:
    run = r.run
    summary = r.summary
    preset = summary.get("preset", {})
    ds = summary.get("dataset", {})
    fp = str(run.get("fingerprint") or ds.get("fingerprint", "n/a"))
    facts = [
        ("run id", r.run_id),
        ("status", str(run.get("status"))),
        ("config", f"{run.get('config_name')} (hash {run.get('config_hash')})"),
        ("code version", str(run.get("code_version"))),
        ("dataset", f"{r.dataset or 'n/a'} (fingerprint {fp[:16]})"),
        ("splits", f"calibrate {run.get('calibrate_split') or 'n/a'},"
                   f" evaluate {run.get('evaluate_split') or ds.get('split', 'n/a')}"),
        ("preset", f"{r.preset} v{preset.get('version', '?')}"
                   f" (hash {preset.get('config_hash', 'n/a')})"),
        ("started", _when(run.get("started_at"))),
        ("ended", _when(run.get("ended_at")) if run.get("ended_at") else "not yet (running)"),
    ]
    facts += [(f"detector {role}", key) for role, key in sorted(r.detector_keys.items())]
    if run.get("error"):
        facts.append(("error", str(run["error"])))
    blocks: list[Block] = [Facts(tuple(facts))]
    if r.preset_note:
        blocks.append(Text(r.preset_note))
    rows = tuple((m.method, *(pct(v) for v in r.metrics.method_row(m.method)))
                 for m in r.methods)
    blocks.append(Table(("method", *METHOD_COLUMNS), rows,
                        "mAP in percent: All / Many / Medium / Few at LCA 0; hierarchical mAP"
                        " (All) at LCA 1 and 2; NDS over the preset's classes.", "methods"))
    series = {m.method: list(r.metrics.method_row(m.method)[:6]) for m in r.methods}
    blocks.append(Image("methods", plots.method_bars(METHOD_COLUMNS[:6], series),
                        "mAP per frequency group and method"))
    stages = tuple((str(s["seq"]), s["stage"], s["slot"], s["status"], s["reason"],
                    f"{s['seconds']:.2f}", s["key"] or "") for s in run["stages"])
    if stages:
        blocks.append(Table(("#", "stage", "slot", "status", "reason", "seconds", "key"), stages,
                            "Stages of the run, in order.", "stages"))
    else:
        blocks.append(Text("No stage recorded for this run."))
    return blocks


def _histogram_section(r: _Run) -> list[Block]:
    order = sorted(r.classes, key=lambda c: (-r.counts.get(c, 0), c))
    png = plots.class_histogram(order, [r.counts.get(c, 0) for c in order],
                                [r.groups.get(c) for c in order],
                                f"GT boxes per class ({sum(r.counts.values())} in all)")
    return [Text(f"From {r.count_source}. Bars coloured by frequency group."),
            Image("class-histogram", png, "GT boxes per class, log scale")]


def _ap_section(r: _Run) -> list[Block]:
    classes = r.display_classes()
    series = {m.method: [r.metrics.get(m.method, "ap_mean", cls=c, lca=0) for c in classes]
              for m in r.methods}
    png = plots.ap_per_class(classes, [r.groups.get(c) for c in classes], series)
    rows = tuple((c, r.groups.get(c, "-"), str(r.counts.get(c, 0)),
                  *(pct(series[m.method][i]) for m in r.methods))
                 for i, c in enumerate(classes))
    return [Image("ap-per-class", png, "AP per class and method"),
            Table(("class", "group", "GT", *(m.method for m in r.methods)), rows,
                  "AP in percent (mean over the matching thresholds, LCA 0); a class without GT"
                  " scores 0.", "ap-per-class")]


def _pr_classes(r: _Run) -> list[str]:
    def top(group: str, n: int) -> list[str]:
        cs = [c for c in r.classes if r.groups.get(c) == group and r.counts.get(c, 0) > 0]
        return sorted(cs, key=lambda c: (-r.counts[c], c))[:n]

    chosen = top("Many", 1) + top("Few", 2)
    if not chosen:
        chosen = sorted((c for c in r.classes if r.counts.get(c, 0) > 0),
                        key=lambda c: (-r.counts[c], c))[:3]
    return chosen


def _pr_section(r: _Run) -> list[Block]:
    classes = _pr_classes(r)
    curves: dict[str, dict[str, tuple[Any, Any, float]]] = {c: {} for c in classes}
    missing = []
    for m in r.methods:
        details = m.table("metrics_details")
        if details is None:
            missing.append(m.method)
            continue
        sel = details.filter((pc.field("lca") == 0) & (pc.field("dist_th_m") == PR_THRESHOLD_M))
        for row in sel.filter(pc.is_in(pc.field("class_name"), pa.array(classes))).to_pylist():
            ap = r.metrics.get(m.method, "ap", cls=row["class_name"], lca=0, dist=PR_THRESHOLD_M)
            curves[row["class_name"]][m.method] = (np.asarray(row["recall"]),
                                                   np.asarray(row["precision"]), ap)
    blocks: list[Block] = []
    panels = [(f"{c} ({r.groups.get(c, '-')}, {r.counts.get(c, 0)} GT)", curves[c])
              for c in classes if curves[c]]
    if panels:
        blocks.append(Image("pr-curves", plots.pr_curves(panels), "precision-recall curves"))
        blocks.append(Text(f"101-point curves at LCA 0, threshold {PR_THRESHOLD_M} m; the legend"
                           " gives the AP at that threshold. Classes: the most frequent Many"
                           " class and the two most frequent Few classes with GT."))
    else:
        blocks.append(Text("No PR curve: no class with GT or no metrics_details.parquet."))
    if missing:
        blocks.append(Text(f"metrics_details.parquet missing for: {', '.join(missing)}."))
    return blocks


def _confusion_section(r: _Run) -> list[Block]:
    shown = [m for m in (r.fused_method(), r.lidar_method()) if m is not None]
    tables = {m.method: m.table("breakdown_confusion") for m in shown}
    have = {k: v for k, v in tables.items() if v is not None}
    if not have:
        return [Text("No confusion breakdown recorded (breakdown_confusion.parquet is missing in"
                     " the evaluations of " + ", ".join(tables) + ").")]
    first = next(iter(have.values()))
    supers = list(dict.fromkeys(first.column("superclass").to_pylist()))
    blocks: list[Block] = [Text(
        "Predictions matched within 2 m to GT of their superclass (greedy by score); rows are"
        " the GT class, normalised; cells give the counts. Methods: " + ", ".join(have) + ".")]
    for sup in supers:
        mats: dict[str, tuple[NDArrayF64, NDArrayI64]] = {}
        classes: list[str] = []
        for method, t in have.items():
            sub = t.filter(pc.field("superclass") == sup)
            classes = list(dict.fromkeys(sub.column("gt_class").to_pylist()))
            idx = {c: i for i, c in enumerate(classes)}
            k = len(classes)
            frac: NDArrayF64 = np.full((k, k), np.nan)
            count: NDArrayI64 = np.zeros((k, k), dtype=np.int64)
            g = np.array([idx[c] for c in sub.column("gt_class").to_pylist()], dtype=np.int64)
            p = np.array([idx[c] for c in sub.column("pred_class").to_pylist()], dtype=np.int64)
            frac[g, p] = sub.column("fraction").to_numpy()
            count[g, p] = sub.column("count").to_numpy()
            mats[method] = (frac, count)
        if classes:
            blocks.append(Image(f"confusion-{_slug(sup)}", plots.confusion(sup, classes, mats),
                                f"confusion within {sup}"))
    return blocks


def _bin_label(lo: float, hi: float) -> str:
    return "all" if math.isinf(hi) and lo == 0 else f"{lo:g}-{hi:g} m"


def _distance_visibility_section(r: _Run) -> list[Block]:
    blocks: list[Block] = []
    dist = {m.method: m.table("breakdown_distance") for m in r.methods}
    have = {k: v for k, v in dist.items() if v is not None}
    if have:
        first = next(iter(have.values()))
        bins = list(dict.fromkeys(zip(first.column("bin_lo_m").to_pylist(),
                                      first.column("bin_hi_m").to_pylist(), strict=True)))
        series: dict[str, list[float]] = {}
        gts: list[int] = []
        for method, t in have.items():
            vals = []
            gts = []
            for lo, hi in bins:
                sub = t.filter((pc.field("bin_lo_m") == lo) & (pc.field("bin_hi_m") == hi))
                ngt = sub.column("num_gt").to_numpy()
                ap = sub.column("ap").to_numpy()
                vals.append(float(ap[ngt > 0].mean()) if (ngt > 0).any() else float("nan"))
                gts.append(int(ngt.sum()))
            series[method] = vals
        labels = [_bin_label(lo, hi) for lo, hi in bins]
        blocks.append(Image("ap-by-distance", plots.breakdown_bars(
            labels, series, "mAP (%) over classes with GT in the bin", "AP by ego distance",
            [f"{n} GT" for n in gts]), "AP by distance bin"))
        blocks.append(Table(("bin", "GT", *series), tuple(
            (lab, str(n), *(pct(series[m][i]) for m in series))
            for i, (lab, n) in enumerate(zip(labels, gts, strict=True))),
            "mAP (%) per ego-distance bin: GT and predictions both restricted to the bin; mean"
            " AP over the thresholds (LCA 0) of the classes with GT in the bin.", "distance"))
    lacking = [k for k, v in dist.items() if v is None]
    if lacking:
        blocks.append(Text("No distance breakdown recorded for " + ", ".join(lacking)
                           + " (breakdown_distance.parquet is missing in the evaluation)."))
    vis = {m.method: m.table("breakdown_visibility") for m in r.methods}
    vhave = {k: v for k, v in vis.items() if v is not None}
    if vhave:
        levels: list[str] = []
        vseries: dict[str, list[float]] = {}
        counts: list[int] = []
        for method, t in vhave.items():
            sub = t.filter(pc.field("class_name") == "(all)")
            levels = [str(v) for v in sub.column("visibility_level").to_pylist()]
            vseries[method] = [float(v) for v in
                               sub.column("recall").to_numpy(zero_copy_only=False)]
            counts = [int(v) for v in sub.column("num_gt").to_pylist()]
        blocks.append(Image("recall-by-visibility", plots.breakdown_bars(
            levels, vseries, "recall (%) at 2 m, LCA 0", "Recall by visibility level",
            [f"{n} GT" for n in counts]), "recall by visibility level"))
        blocks.append(Table(("visibility", "GT", *vseries), tuple(
            (lvl, str(n), *(pct(vseries[m][i]) for m in vseries))
            for i, (lvl, n) in enumerate(zip(levels, counts, strict=True))),
            "Recall (%) of all classes per visibility level, at the TP threshold.",
            "visibility"))
    lacking = [k for k, v in vis.items() if v is None]
    if lacking:
        blocks.append(Text("No visibility breakdown recorded for " + ", ".join(lacking) + "."))
    return blocks


_ABLATION_KEYS = ("all", "many", "medium", "few", "map_h_lca1", "map_h_lca2", "nds")
_ABLATION_ORDER = {"lidar-only": "LiDAR only", "mmf": "+ MMF", "mmlf": "+ MMLF"}


def ablation_file(store: Store, run_id: str, stages: Sequence[Mapping[str, Any]] = ()) -> Path:
    """Where the report looks for a run's ablation.

    The artifact of the run's ``ablate`` stage (``<store>/ablation/<key>.json``) when it has
    one, else ``<store>/ablation/<run_id>.json`` (``lt3d ablate --out``).
    """
    for s in stages:
        if s.get("stage") == "ablate" and s.get("key"):
            return store.root / "ablation" / f"{s['key']}.json"
    return store.root / "ablation" / f"{run_id}.json"


def _read_ablation(path: Path) -> list[tuple[str, tuple[float, ...]]]:
    try:
        doc = json.loads(path.read_text())
        return [(str(row["name"]), tuple(float(row[k]) for k in _ABLATION_KEYS)) for row in doc]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"expected the rows of `lt3d ablate --out` ({exc})", file=str(path)
                         ) from None


def _ablation_section(r: _Run) -> list[Block]:
    path = ablation_file(r.store, r.run_id, r.run.get("stages") or ())
    cols = ("row", *METHOD_COLUMNS)
    if path.is_file():
        rows = _read_ablation(path)
        blocks: list[Block] = [Text(
            f"From {path.name} (the run's ablate stage, or lt3d ablate --out). Its calibrated "
            "rows are tuned on the evaluated split itself, as the paper's ablation is; the "
            "method table's MMLF is calibrated on the calibrate split.")]
    else:
        present = {m.method for m in r.methods}
        rows = [(name, r.metrics.method_row(method))
                for method, name in _ABLATION_ORDER.items() if method in present]
        blocks = [Text(
            f"{NO_ABLATION} (no {path.relative_to(r.store.root)} in the store; write one with"
            " `lt3d ablate ... --out` there)." + (
                " The rows below are the run's own evaluated methods in ablation order; the"
                " calibration rows (+ calibration, + probabilistic fusion) need `lt3d ablate`."
                if rows else ""))]
    if rows:
        blocks.append(Table(cols, tuple((name, *(pct(v) for v in vals)) for name, vals in rows),
                            "mAP in percent, as the method table.", "ablation"))
        blocks.append(Image("ablation", plots.ablation_bars(
            [n for n, _ in rows], METHOD_COLUMNS, [v for _, v in rows]), "ablation rows"))
    grid = path.with_name(f"{path.stem}-grid.json")
    if path.is_file() and grid.is_file():
        blocks.append(Text(
            "The camera detector x matching grid (the paper's 2D vs 3D camera detectors, "
            "image-plane vs 3D matching), All / Many / Medium / Few mAP (LCA 0)."))
        blocks.append(Table(("camera detector", "matching", "method", "All", "Many", "Medium",
                             "Few"), _read_grid(grid), "mAP in percent.", "matching-grid"))
    return blocks


def _read_grid(path: Path) -> tuple[tuple[str, ...], ...]:
    try:
        doc = json.loads(path.read_text())
        return tuple((str(c["detector"]), str(c["matching"]), str(c["method"]),
                      *(pct(float(c[k])) for k in ("all", "many", "medium", "few")))
                     for c in doc)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"expected the cells of the matching grid ({exc})", file=str(path)
                         ) from None


def _gallery_section(r: _Run, max_examples: int) -> list[Block]:
    from lt3d.detections.cache import DetectionCache

    lidar = r.lidar_method()
    lidar_key = r.detector_keys.get("lidar") or (lidar.detections_key if lidar else None)
    cache = DetectionCache(r.store)
    if lidar_key is None or not cache.has(lidar_key):
        return [Text("No gallery: the run's LiDAR detections are not in the cache.")]
    fused: list[gallery.FusedMethod] = []
    for m in r.methods:
        if m.detections_key == lidar_key or not cache.has(m.detections_key):
            continue
        notes = cache.get(m.detections_key).manifest.get("notes", {})
        if notes.get("lidar") != lidar_key:
            continue
        cam_key = notes.get("camera")
        cam = None
        if cam_key and cache.has(cam_key) and cache.get(cam_key).table == "detections_2d":
            cam = cache.open(cam_key)
        fused.append(gallery.FusedMethod(m.method, cache.open(m.detections_key), cam))
    if not fused:
        return [Text("No gallery: no method of the run fused the run's LiDAR detections.")]
    try:
        ds = r.store.open_dataset(str(r.dataset))
    except LT3DError as exc:
        return [Text(f"No gallery: {exc}.")]
    taxonomy = str(cache.get(lidar_key).taxonomy)
    ann = ds.read("annotations")
    column = f"class_{taxonomy.replace('-', '_')}"
    if column not in ann.column_names:
        column = "class_nuscenes_lt3d"
    examples = gallery.build_gallery(cache.open(lidar_key), fused, ds.read("samples"),
                                     ds.read("sensors"), ann, column, ds.dataroot, max_examples)
    if not examples:
        return [Text("Fusion changed no LiDAR box of this run (nothing relabelled, removed or"
                     " suppressed).")]
    blocks: list[Block] = [Text(
        "LiDAR boxes that fusion relabelled, removed or suppressed (score at most"
        f" {gallery.SUPPRESS_RATIO:g} times the LiDAR score), one per sample, in a fixed order."
        " In the images, 3D boxes are drawn as their projected 2D boxes (what late fusion"
        f" compares with the 2D detections); boxes scoring under {gallery.MIN_SCORE:g} are not"
        " drawn. The BEV is the ego frame (x forward, up).")]
    for i, ex in enumerate(examples, start=1):
        stem = f"gallery-{i:02d}-{ex.event.kind}-{_slug(ex.event.method)}"
        if ex.camera_png is not None:
            blocks.append(Image(f"{stem}-camera", ex.camera_png, f"example {i}: camera",
                                f"{i}. {ex.caption}"))
        blocks.append(Image(f"{stem}-bev", ex.bev_png, f"example {i}: BEV",
                            "" if ex.camera_png is not None else f"{i}. {ex.caption}"))
    return blocks


def build_sections(store: Store | str | Path | None, run: str,
                   max_examples: int = 6) -> tuple[str, list[Section]]:
    """The run id and the report's sections (the ids and titles of :data:`SECTIONS`)."""
    st = store if isinstance(store, Store) else Store(store)
    r = _load_run(st, run)
    build = {
        "method-table": lambda: _method_section(r),
        "class-histogram": lambda: _histogram_section(r),
        "ap-per-class": lambda: _ap_section(r),
        "pr-curves": lambda: _pr_section(r),
        "confusion": lambda: _confusion_section(r),
        "distance-visibility": lambda: _distance_visibility_section(r),
        "ablation": lambda: _ablation_section(r),
        "gallery": lambda: _gallery_section(r, max_examples),
    }
    return r.run_id, [Section(sid, title, build[sid]()) for sid, title in SECTIONS]


# -- rendering -----------------------------------------------------------------------------------
_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2rem auto;
       max-width: 1250px; padding: 0 1rem; color: #222; background: #fff; }
h1 { font-size: 1.6rem; margin-bottom: 0.2rem; }
h2 { font-size: 1.25rem; border-bottom: 2px solid #ddd; padding-bottom: 0.2rem;
     margin-top: 2.2rem; }
nav a { margin-right: 0.8rem; }
table { border-collapse: collapse; margin: 0.8rem 0; font-size: 0.88rem; }
th, td { border: 1px solid #ccc; padding: 0.25rem 0.55rem; text-align: left; }
th { background: #f3f3f3; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
caption { caption-side: bottom; font-size: 0.8rem; color: #555; text-align: left;
          padding-top: 0.3rem; }
dl { display: grid; grid-template-columns: max-content auto; gap: 0.15rem 1rem;
     font-size: 0.9rem; }
dt { font-weight: 600; }
dd { margin: 0; font-family: ui-monospace, monospace; }
figure { margin: 1rem 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { font-size: 0.82rem; color: #444; max-width: 1000px; }
p { max-width: 1000px; line-height: 1.4; }
""".strip()

_SCRIPT = """
window.addEventListener("load", function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.every(function (im) { return im.complete && im.naturalWidth > 0; });
  document.body.setAttribute("data-images", String(imgs.length));
  document.body.setAttribute("data-images-ok", ok ? "true" : "false");
});
""".strip()

_NUM = re.compile(r"^(-?[0-9.]+|n/a)$")


def _html_block(b: Block) -> str:
    e = html.escape
    if isinstance(b, Text):
        return f"<p>{e(b.text)}</p>"
    if isinstance(b, Facts):
        items = "".join(f"<dt>{e(k)}</dt><dd>{e(v)}</dd>" for k, v in b.items)
        return f"<dl>{items}</dl>"
    if isinstance(b, Table):
        head = "".join(f"<th>{e(c)}</th>" for c in b.columns)
        body = "".join(
            "<tr>" + "".join(
                f'<td class="num">{e(v)}</td>' if j and _NUM.match(v) else f"<td>{e(v)}</td>"
                for j, v in enumerate(row)) + "</tr>"
            for row in b.rows)
        ident = f' id="table-{e(b.table_id)}"' if b.table_id else ""
        cap = f"<caption>{e(b.caption)}</caption>" if b.caption else ""
        return f"<table{ident}>{cap}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
    data = base64.b64encode(b.png).decode("ascii")
    cap = f"<figcaption>{e(b.caption)}</figcaption>" if b.caption else ""
    return f'<figure><img src="data:image/png;base64,{data}" alt="{e(b.alt)}">{cap}</figure>'


def render_html(title: str, sections: Sequence[Section]) -> str:
    """The self-contained page."""
    e = html.escape
    nav = " ".join(f'<a href="#{s.id}">{e(s.title)}</a>' for s in sections)
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en">',
        '<head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{e(title)}</title>",
        f"<style>\n{_CSS}\n</style>",
        f"<script>\n{_SCRIPT}\n</script>",
        "</head>",
        "<body>",
        f"<h1>{e(title)}</h1>",
        f"<nav>{nav}</nav>",
    ]
    for s in sections:
        parts.append(f'<section id="{e(s.id)}">')
        parts.append(f"<h2>{e(s.title)}</h2>")
        parts.extend(_html_block(b) for b in s.blocks)
        parts.append("</section>")
    parts += ["</body>", "</html>", ""]
    return "\n".join(parts)


def _md_cell(v: str) -> str:
    return v.replace("|", "\\|").replace("\n", " ")


def _md_block(b: Block) -> str:
    if isinstance(b, Text):
        return b.text
    if isinstance(b, Facts):
        return "\n".join(f"- **{k}**: `{v}`" for k, v in b.items)
    if isinstance(b, Table):
        lines = ["| " + " | ".join(_md_cell(c) for c in b.columns) + " |",
                 "|" + "---|" * len(b.columns)]
        lines += ["| " + " | ".join(_md_cell(v) for v in row) + " |" for row in b.rows]
        if b.caption:
            lines += ["", f"*{b.caption}*"]
        return "\n".join(lines)
    out = f"![{b.alt}](figures/{b.name}.png)"
    return out + (f"\n\n*{b.caption}*" if b.caption else "")


def render_markdown(title: str, sections: Sequence[Section]) -> str:
    """The Markdown twin (figures referenced as ``figures/<name>.png``)."""
    parts = [f"# {title}", ""]
    for s in sections:
        parts += [f"## {s.title}", "", f'<a id="{s.id}"></a>', ""]
        for b in s.blocks:
            parts += [_md_block(b), ""]
    return "\n".join(parts)


def write_report(store: Store | str | Path | None, run_id: str, out_dir: str | Path | None = None,
                 *, max_examples: int = 6) -> ReportPaths:
    """Write the report of a run (module docstring); ``run_id`` as :meth:`Registry.resolve`.

    Args:
        store: the store (or its root).
        run_id: a run id, unique prefix, ``latest`` or ``latest~N``.
        out_dir: the report folder (default ``<store>/reports/<run_id>``); replaced whole.
        max_examples: the most gallery examples.

    Returns:
        The paths written.

    Raises:
        UnknownName: no such run.
        InputError: the run has no evaluation, or a file it names is malformed.
    """
    st = store if isinstance(store, Store) else Store(store)
    rid, sections = build_sections(st, run_id, max_examples)
    out = Path(out_dir) if out_dir is not None else st.root / "reports" / rid
    title = f"lt3d report: run {rid}"
    names = [b.name for s in sections for b in s.blocks if isinstance(b, Image)]
    if len(set(names)) != len(names):
        raise ValueError(f"figure names: expected unique names, got {names}")
    # one writer per report folder (``lt3d gc`` leaves a held folder's staging alone)
    with st.lock("report", out.name), staged_dir(out) as tmp:
        (tmp / "figures").mkdir(parents=True)
        for s in sections:
            for b in s.blocks:
                if isinstance(b, Image):
                    (tmp / "figures" / f"{b.name}.png").write_bytes(b.png)
        (tmp / "report.html").write_text(render_html(title, sections), encoding="utf-8")
        (tmp / "report.md").write_text(render_markdown(title, sections), encoding="utf-8")
    return ReportPaths(out / "report.html", out / "report.md", out / "figures")
