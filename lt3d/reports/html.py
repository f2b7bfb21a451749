"""``lt3d report RUN``: one recorded run as a self-contained HTML page and its Markdown twin.

A page is ``report.html`` (CSS inline, every figure a base64 PNG data URI, no external
reference) and ``report.md`` (the same sections, the figures as files in ``figures/``), built in
a temporary folder beside its folder and renamed into place, so it is visible complete or not at
all. The same store gives the same bytes: figures are rendered without metadata at fixed sizes,
and the only times shown are the run's recorded start and end.

**One page per run, the figures shared.** Almost everything a report shows depends only on the
run's evaluations (and its ablation): the tables, the figures, the gallery. Only the run's facts
(its id, status, start and end, code version, error) and its stage table belong to the run. So
the benchmark's ``report`` stage (keyed by the evaluations, cached like every stage) renders
the shared part once into ``<store>/reports/<key>/``: ``report.json`` (the document, with a
placeholder where the run's facts and stages go), ``figures/`` and a page of that shared part
that names no run (:func:`write_shared_report`). When the run ends, after its status and end
time are recorded, :meth:`lt3d.pipeline.benchmark.BenchmarkRun.finish` renders the run's own
page into ``<store>/runs/<run_id>/`` from the shared document and the run's registry row
(:func:`write_run_report`: no figure is drawn again) and records it as the run's
``report_path``. A cached re-run therefore gets its own page, with its own status, times and
stages, and no page claims to describe a run it does not. ``lt3d report RUN`` renders the whole
page of one run directly (:func:`write_report`; default ``<store>/runs/<run_id>/``); for a
finished run it has the bytes of the run's own page.

Sections (``<section id=...>``), and where their data comes from:

1. ``method-table``: the run's header (``runs`` row, ``run_stages``) and, per method, All / Many
   / Medium / Few mAP at LCA 0, mAP_H at LCA 1 and 2 (All) and NDS of the ``lt3d`` preset, and
   mAP and NDS of every other preset the run evaluated (the official ``nuscenes`` one)
   (``run_metrics``: ``group_map``, ``map`` and ``nds``); a group with no GT in the evaluated
   split is ``n/a`` (its mean is 0 by the devkit's convention, which says nothing). The column
   ``detections`` says whether the method's detections come from a simulated detector.
2. ``class-histogram``: GT boxes per class in the evaluated split (``eval_gt.parquet`` of the
   first method's evaluation; else the dataset's annotations of the split), log scale.
3. ``ap-per-class``: per-class AP (``ap_mean`` at LCA 0) of every method, with the GT count.
4. ``pr-curves``: 101-point PR curves at LCA 0 and 2 m (``metrics_details.parquet``) of the most
   frequent Many class and the two most frequent Few classes with GT.
5. ``confusion``: row-normalised confusion within each superclass
   (``breakdown_confusion.parquet``) of the fused method and of LiDAR only.
6. ``distance-visibility``: mAP per ego-distance bin (``breakdown_distance.parquet``: 10 m bins
   over each class's evaluation range, and the full range; the mean over the classes with GT
   in the bin), the fused method's AP per class and bin, and recall per visibility level
   (``breakdown_visibility.parquet``, all classes).
7. ``ablation``: the rows of the run's ``ablate`` stage, else of ``lt3d ablate --out
   <store>/ablation/<run_id>.json`` when that file exists (read when the section is built: by
   the report stage, or by ``lt3d report RUN``); otherwise the section says so and shows the
   run's own methods in ablation order.
8. ``gallery``: samples where fusion relabelled, removed or suppressed a LiDAR box
   (:mod:`lt3d.reports.gallery`); each figure carries where its labels and legend are
   (``data-layout``).

The fused method (confusion, per-class distance table) comes from the run's config: its first
calibrated fusion method, else its last fusion method (``fusion.methods``) that is not the LiDAR
detections as they are. A SIMULATED banner heads the page whenever a detector entry behind any
method (a fused entry's inputs included) or of the run is simulated (its cache manifest's
``notes.simulated`` or ``inputs.detector.config.simulated``).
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
from lt3d.pipeline.summary import is_av2_summary, preset_info
from lt3d.reports import gallery, plots
from lt3d.reports.sensors import NO_IMAGES, has_images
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
#: Columns of each preset besides the ``lt3d`` one: ``<preset> mAP``, ``<preset> NDS``.
OTHER_PRESET_COLUMNS = ("mAP", "NDS")
PRESET_LABELS = {"nuscenes": "nuScenes", "lt3d": "LT3D"}
NO_ABLATION = "No ablation recorded for this run"
SIMULATED = "SIMULATED"
NO_GT = "no GT"
PR_THRESHOLD_M = 2.0
#: The document file of a shared report folder.
DOCUMENT = "report.json"
DOCUMENT_VERSION = 1
#: Where the benchmark puts each run's own page: ``<store>/runs/<run_id>/``.
RUN_PAGES = "runs"


def preset_label(preset: str) -> str:
    """How a preset is named in column headers (``nuScenes``)."""
    return PRESET_LABELS.get(preset, preset)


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
    """A PNG figure; ``name`` is its file name (without ``.png``) in ``figures/``.

    ``layout``: where its plot, legend and labels are (:meth:`plots.FigureLayout.as_dict`), put
    on the HTML ``<figure>`` as ``data-layout``.
    """

    name: str
    png: bytes
    alt: str
    caption: str = ""
    layout: Mapping[str, Any] | None = None


@dataclass(frozen=True)
class RunPart:
    """Where a run's own blocks go: ``facts`` (its header) or ``stages`` (its stage table).

    ``context``: what the header takes from the evaluations when the run row lacks it (dataset,
    fingerprint, split, presets).
    """

    part: str
    context: tuple[tuple[str, str], ...] = ()


Block = Text | Facts | Table | Image | RunPart


@dataclass
class Section:
    """A section: its id, ``<h2>`` title and blocks."""

    id: str
    title: str
    blocks: list[Block] = field(default_factory=list)


@dataclass
class Document:
    """A report: its banner (paragraphs, empty for none) and sections."""

    banner: tuple[str, ...]
    sections: list[Section]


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
        """``<name>.parquet`` of the evaluation (validated), or None when absent.

        An AV2 preset's evaluation writes its per-box tables in its own layout: a table that is
        not the lt3d one of that name counts as absent there (the sections say so).
        """
        path = self.eval_dir / f"{name}.parquet"
        if not path.is_file():
            return None
        if self.summary is not None and is_av2_summary(self.summary):
            try:
                return read_table(path, name)
            except LT3DError:
                return None
        return read_table(path, name)


class _Metrics:
    """The run's ``run_metrics`` rows of one preset, by key.

    ``av2``: the preset is an AV2 one (its rows have ``cds``, no ``nds``;
    :func:`lt3d.pipeline.registry.flatten_av2_summary`).
    """

    def __init__(self, table: pa.Table, preset: str) -> None:
        self.values: dict[tuple[Any, ...], float] = {}
        for r in table.filter(pc.field("preset") == preset).to_pylist():
            key = (r["method"], r["metric"], r["class_name"], r["group_name"], r["lca"],
                   r["dist_th_m"])
            self.values[key] = float(r["value"])
        metrics = {k[1] for k in self.values}
        self.av2 = "cds" in metrics and "nds" not in metrics

    def get(self, method: str, metric: str, *, cls: str | None = None, group: str | None = None,
            lca: int | None = None, dist: float | None = None) -> float:
        return self.values.get((method, metric, cls, group, lca, dist), float("nan"))

    def method_row(self, method: str, empty: frozenset[str] = frozenset()) -> tuple[float, ...]:
        """All, Many, Medium, Few (LCA 0), All at LCA 1 and 2, NDS.

        The groups in ``empty`` (no GT) are NaN (undefined).
        """
        groups = tuple(float("nan") if g in empty else self.get(method, "group_map", group=g,
                                                                  lca=0) for g in GROUPS)
        if self.av2:  # All: av2's mean AP; LCA 1 and 2: the hierarchy's means; CDS for NDS
            return (self._group_or_map(method, 0), *groups, self._group_or_map(method, 1),
                    self._group_or_map(method, 2), self.get(method, "cds", lca=0))
        return (self.get(method, "group_map", group="All", lca=0), *groups,
                self.get(method, "group_map", group="All", lca=1),
                self.get(method, "group_map", group="All", lca=2),
                self.get(method, "nds"))

    def _group_or_map(self, method: str, lca: int) -> float:
        v = self.get(method, "group_map", group="All", lca=lca)
        return v if math.isfinite(v) else self.get(method, "map", lca=lca)

    def official_row(self, method: str) -> tuple[float, float]:
        """The preset's mean AP and NDS (CDS for an AV2 preset)."""
        if self.av2:
            return self.get(method, "map", lca=0), self.get(method, "cds", lca=0)
        return self.get(method, "map", lca=0), self.get(method, "nds")


@dataclass(frozen=True)
class Provenance:
    """Whether a detection entry comes from simulated detectors.

    Attributes:
        status: ``SIMULATED`` (some detector behind it is), ``not simulated`` (none is, every
            entry found) or ``unknown`` (an entry behind it is not in the cache).
        simulated: the names of the simulated detectors behind it.
        missing: the keys not found.
    """

    status: str
    simulated: tuple[str, ...] = ()
    missing: tuple[str, ...] = ()


def provenance(store: Store, keys: Sequence[str]) -> Provenance:
    """Whether the detection entries ``keys``, or any entry they were made from, are simulated.

    An entry is simulated when its manifest says so (``notes.simulated`` or
    ``inputs.detector.config.simulated``); a fused entry's inputs are the entries its config or
    notes name (``lidar``, ``camera``), followed recursively.
    """
    from lt3d.detections.cache import DetectionCache

    cache = DetectionCache(store)
    todo = list(keys)
    seen: set[str] = set()
    sims: set[str] = set()
    missing: set[str] = set()
    while todo:
        key = todo.pop()
        if key in seen:
            continue
        seen.add(key)
        try:
            if not cache.has(key):
                missing.add(key)
                continue
            manifest = cache.get(key, check=False).manifest
        except (LT3DError, OSError, ValueError):
            missing.add(key)
            continue
        notes = manifest.get("notes") or {}
        detector = (manifest.get("inputs") or {}).get("detector") or {}
        config = detector.get("config") or {}
        if notes.get("simulated") or config.get("simulated"):
            sims.add(str(detector.get("name") or key))
        for role in ("lidar", "camera", "camera_2d", "camera_3d"):
            for src in (config, notes):
                ref = src.get(role) if isinstance(src, Mapping) else None
                if isinstance(ref, str) and ref:
                    todo.append(ref)
    status = SIMULATED if sims else "unknown" if missing else "not simulated"
    return Provenance(status, tuple(sorted(sims)), tuple(sorted(missing)))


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
    others: dict[str, _Metrics] = field(default_factory=dict)
    summaries: dict[str, Mapping[str, Any]] = field(default_factory=dict)

    @property
    def run_id(self) -> str:
        return str(self.run["run_id"])

    @property
    def summary(self) -> Mapping[str, Any]:
        """The first method's metrics_summary.json (empty when none is readable)."""
        return next((m.summary for m in self.methods if m.summary is not None), None) or {}

    @property
    def config(self) -> Mapping[str, Any]:
        """The run's config (empty when it is not a benchmark config)."""
        try:
            doc = json.loads(self.run.get("config_json") or "{}")
        except ValueError:
            return {}
        return doc if isinstance(doc, dict) else {}

    @property
    def dataset(self) -> str | None:
        """The run's dataset: recorded at the run's end, else the evaluations' dataset."""
        got = self.run.get("dataset") or self.summary.get("dataset", {}).get("name")
        return str(got) if got else None

    @property
    def evaluate_split(self) -> str | None:
        got = self.run.get("evaluate_split") or self.summary.get("dataset", {}).get("split")
        return str(got) if got else None

    @property
    def detector_keys(self) -> dict[str, str]:
        """Role -> cache key of the evaluated split's detections.

        From the run's record (``{role: key}``, or the benchmark's ``{slot: key}`` with slots
        ``detect:<role>:<split>``), else from its ``detect`` stages.
        """
        raw = self.run.get("detector_keys")
        recorded: dict[str, str] = dict(json.loads(raw)) if raw else {
            s["slot"]: s["key"] for s in self.run["stages"] if s["stage"] == "detect"
            and s["key"]}
        split = self.evaluate_split
        out: dict[str, str] = {}
        for name, key in recorded.items():
            parts = name.split(":")
            if parts[0] == "detect" and len(parts) >= 2:
                if len(parts) >= 3 and split and parts[2] != split:
                    continue
                out[parts[1]] = str(key)
            else:
                out[name] = str(key)
        return out

    def _kinds(self) -> dict[str, str]:
        """Method -> fusion kind (``identity``, ``late``, ``mmf``) of the config's methods."""
        from lt3d.fusion.params import resolve_params

        out: dict[str, str] = {}
        for m in (self.config.get("fusion") or {}).get("methods") or ():
            try:
                out[str(m)] = resolve_params(str(m)).method
            except LT3DError:
                continue
        return out

    def lidar_method(self) -> MethodData | None:
        lidar_key = self.detector_keys.get("lidar")
        kinds = self._kinds()
        for m in self.methods:
            if (m.method == LIDAR_METHOD or kinds.get(m.method) == "identity"
                    or m.detections_key == lidar_key):
                return m
        return None

    def fused_method(self) -> MethodData | None:
        """The config's first calibrated fusion method, else its last fusion method."""
        lidar = self.lidar_method()
        rest = {m.method: m for m in self.methods if m is not lidar}
        fusion = self.config.get("fusion") or {}
        kinds = self._kinds()
        ranked = [str(m) for m in fusion.get("calibrate") or ()]
        ranked += [m for m in reversed([str(m) for m in fusion.get("methods") or ()])
                   if kinds.get(m) != "identity"]
        for name in ranked:
            if name in rest:
                return rest[name]
        return next(iter(rest.values()), None)

    def empty_groups(self) -> frozenset[str]:
        """The frequency groups with no GT in the evaluated split."""
        return frozenset(g for g in GROUPS if not any(
            self.counts.get(c, 0) for c, cg in self.groups.items() if cg == g))

    def display_classes(self) -> list[str]:
        """Classes by group (Many, Medium, Few, none), then by GT count, then name."""
        rank = {g: i for i, g in enumerate(GROUPS)}
        return sorted(self.classes, key=lambda c: (rank.get(self.groups.get(c, ""), len(rank)),
                                                   -self.counts.get(c, 0), c))


def _presets(row: Mapping[str, Any]) -> list[str]:
    """The run's presets: ``lt3d`` first when evaluated, then the config's order, then names."""
    have = {m["preset"] for m in row["methods"]}
    try:
        order = [str(p) for p in (json.loads(row.get("config_json") or "{}").get("evaluation")
                                  or {}).get("presets") or ()]
    except (ValueError, AttributeError):
        order = []
    ranked = [PRESET, *order, *sorted(have)]
    return [p for p in dict.fromkeys(ranked) if p in have]


def preset_kind_of(m: Mapping[str, Any]) -> str:
    """The kind (``nuscenes`` or ``av2``) of a run method's preset; ``nuscenes`` if unknown."""
    from lt3d.metrics.presets import preset_kind

    try:
        return preset_kind(str(m["preset"]))
    except LT3DError:
        return "nuscenes"


def _method_data(store: Store, m: Mapping[str, Any]) -> MethodData:
    d = store.root / "evaluations" / m["evaluation_key"]
    s = d / "metrics_summary.json"
    return MethodData(m["method"], m["detections_key"], m["evaluation_key"], d,
                      json.loads(s.read_text()) if s.is_file() else None)


def _load_run(store: Store, run: str) -> _Run:
    reg = Registry(store)
    row = reg.run(run)
    presets = _presets(row)
    if not presets:
        raise InputError(f"run {row['run_id']} has no evaluated method", record=row["run_id"],
                         field="run_methods")
    preset = presets[0]
    av2_run = any(preset_kind_of(m) == "av2" for m in row["methods"])
    note = "" if preset == PRESET or av2_run else (
        f"The run has no {PRESET!r} evaluation; the tables show preset {preset!r}.")
    methods = [_method_data(store, m) for m in row["methods"] if m["preset"] == preset]
    summaries: dict[str, Mapping[str, Any]] = {}
    for p in presets:
        for m in row["methods"]:
            if m["preset"] == p:
                got = _method_data(store, m).summary
                if got is not None:
                    summaries[p] = got
                    break
    summary = next((m.summary for m in methods if m.summary is not None), None)
    if summary is not None and is_av2_summary(summary):
        classes, groups = _av2_classes(summary)
    else:
        classes = list(summary["mean_dist_aps"]) if summary else []
        groups = {}
        for g in GROUPS:
            for c in (summary or {}).get("groups", {}).get(g, {}).get("classes", []):
                groups[str(c)] = g
    table = reg.metrics(row["run_id"])
    metrics = _Metrics(table, preset)
    others = {p: _Metrics(table, p) for p in presets[1:]}
    if not classes:
        classes = sorted({k[2] for k in metrics.values if k[1] == "ap_mean" and k[2]})
    counts, source = _gt_counts(store, row, methods, classes)
    return _Run(store, row, preset, note, methods, metrics, classes, groups, counts, source,
                others, summaries)


def _av2_classes(summary: Mapping[str, Any]) -> tuple[list[str], dict[str, str]]:
    """An AV2 summary's categories (in av2-lt3d order) and their frequency groups.

    The groups where the summary lists them (``groups[G]["classes"]``, or ``group_of[C]`` as
    the ``av2-lt3d`` evaluation writes them from the train logs' counts), else none: av2's own
    preset has no groups.
    """
    from lt3d.taxonomy import load_taxonomy

    cats = [str(c) for c in summary["categories"]]
    order = {c: i for i, c in enumerate(load_taxonomy("av2-lt3d").classes)}
    classes = sorted(cats, key=lambda c: (order.get(c, len(order)), c))
    groups: dict[str, str] = {}
    raw = summary.get("groups") or {}
    for g in GROUPS:
        entry = raw.get(g)
        if isinstance(entry, Mapping):
            for c in entry.get("classes") or ():
                groups[str(c)] = g
    for c, g in (summary.get("group_of") or {}).items():
        if g in GROUPS and g in raw:
            groups.setdefault(str(c), str(g))
    return classes, groups


def _gt_counts(store: Store, row: Mapping[str, Any], methods: Sequence[MethodData],
               classes: Sequence[str]) -> tuple[dict[str, int], str]:
    """GT boxes per class: the evaluated GT, else the dataset's annotations of the split."""
    for m in methods:
        if m.summary is not None and is_av2_summary(m.summary):
            got = _av2_gt_counts(m, classes)
            if got is not None:
                return got, (f"eval_gt.parquet of {m.method} (GT kept by the "
                             f"{preset_info(m.summary).get('name')} filters)")
            continue
        gt = m.table("eval_gt")
        if gt is not None and "class_name" in gt.column_names:
            names = gt.column("class_name").to_numpy(zero_copy_only=False)
            got = _count(names, classes)
            preset = preset_info(m.summary or {}).get("name", PRESET)
            return got, f"eval_gt.parquet of {m.method} (GT kept by the {preset} filters)"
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


def _av2_gt_counts(m: MethodData, classes: Sequence[str]) -> dict[str, int] | None:
    """The evaluated GT per class of an AV2 evaluation (its per-box ``eval_gt.parquet``)."""
    import pyarrow.parquet as pq

    path = m.eval_dir / "eval_gt.parquet"
    if not path.is_file():
        return None
    try:
        gt = pq.read_table(path, columns=["category", "is_evaluated"])
    except (OSError, ValueError, KeyError, pa.ArrowException):
        return None
    kept = gt.filter(gt.column("is_evaluated"))
    return _count(kept.column("category").to_numpy(zero_copy_only=False), classes)


def _count(names: Any, classes: Sequence[str]) -> dict[str, int]:
    uniq, n = np.unique(np.asarray(names, dtype=object).astype(str), return_counts=True)
    got = dict(zip(uniq.tolist(), n.tolist(), strict=True))
    return {c: int(got.get(c, 0)) for c in classes}


# -- the run's own blocks ------------------------------------------------------------------------
def _run_context(r: _Run) -> tuple[tuple[str, str], ...]:
    """What the run header takes from the evaluations (see :class:`RunPart`)."""
    ds = r.summary.get("dataset", {})
    presets = []
    for p in [r.preset, *r.others]:
        info = preset_info(r.summaries.get(p, {}))
        presets.append(f"{p} v{info.get('version', '?')} (hash {info.get('config_hash', 'n/a')})")
    return (("dataset", str(ds.get("name") or "")), ("fingerprint", str(ds.get("fingerprint")
                                                                        or "")),
            ("split", str(ds.get("split") or "")), ("presets", "; ".join(presets)))


def run_blocks(part: RunPart, run: Mapping[str, Any]) -> list[Block]:
    """The run's own blocks for a placeholder: its header facts or its stage table."""
    if part.part == "stages":
        stages = tuple((str(s["seq"]), s["stage"], s["slot"], s["status"], s["reason"],
                        f"{s['seconds']:.2f}", s["key"] or "") for s in run["stages"])
        if not stages:
            return [Text("No stage recorded for this run.")]
        return [Table(("#", "stage", "slot", "status", "reason", "seconds", "key"), stages,
                      "Stages of the run, in order.", "stages")]
    ctx = dict(part.context)
    fp = str(run.get("fingerprint") or ctx.get("fingerprint") or "n/a")
    dataset = run.get("dataset") or ctx.get("dataset") or "n/a"
    ended = run.get("ended_at")
    facts = [
        ("run id", str(run["run_id"])),
        ("status", str(run.get("status"))),
        ("config", f"{run.get('config_name')} (hash {run.get('config_hash')})"),
        ("code version", str(run.get("code_version"))),
        ("dataset", f"{dataset} (fingerprint {fp[:16]})"),
        ("splits", f"calibrate {run.get('calibrate_split') or 'n/a'},"
                   f" evaluate {run.get('evaluate_split') or ctx.get('split') or 'n/a'}"),
        ("presets", ctx.get("presets") or "n/a"),
        ("started", _when(run.get("started_at"))),
        ("ended", _when(ended) if ended else "not yet (running)"),
    ]
    raw = run.get("detector_keys")
    keys: dict[str, str] = dict(json.loads(raw)) if raw else {
        s["slot"]: s["key"] for s in run["stages"] if s["stage"] == "detect" and s["key"]}
    for name, key in sorted(keys.items()):
        parts = name.split(":")
        label = (f"{parts[1]} ({parts[2]})" if parts[0] == "detect" and len(parts) >= 3
                 else parts[1] if parts[0] == "detect" and len(parts) == 2 else name)
        facts.append((f"detector {label}", str(key)))
    if run.get("error"):
        facts.append(("error", str(run["error"])))
    return [Facts(tuple(facts))]


def _for_run(sections: Sequence[Section], run: Mapping[str, Any]) -> list[Section]:
    """The sections with the run's own blocks in place of the placeholders."""
    out = []
    for s in sections:
        blocks: list[Block] = []
        for b in s.blocks:
            blocks.extend(run_blocks(b, run) if isinstance(b, RunPart) else [b])
        out.append(Section(s.id, s.title, blocks))
    return out


SHARED_NOTE = ("This page is the part of the report that every run with these evaluations"
               " shares; it describes no run. Each run's own page, with its status, start and"
               " end and its stages, is <store>/runs/<run_id>/report.html.")


def _shared(sections: Sequence[Section]) -> list[Section]:
    """The sections with a note in place of the run's blocks (the shared folder's page)."""
    out = []
    for s in sections:
        blocks: list[Block] = []
        for b in s.blocks:
            if isinstance(b, RunPart):
                if b.part == "facts":
                    blocks.append(Text(SHARED_NOTE))
            else:
                blocks.append(b)
        out.append(Section(s.id, s.title, blocks))
    return out


# -- sections ------------------------------------------------------------------------------------
def _banner(r: _Run, prov: Mapping[str, Provenance]) -> tuple[str, ...]:
    """The SIMULATED banner's paragraphs (none when no input is simulated)."""
    run_prov = provenance(r.store, sorted(set(r.detector_keys.values())))
    names = sorted({n for p in [*prov.values(), run_prov] for n in p.simulated})
    if not names:
        return ()
    methods = [m for m, p in prov.items() if p.status == SIMULATED]
    return (f"{SIMULATED}: the detections of this run come from simulated detectors"
            f" ({', '.join(names)}), driven by the ground truth and a seed. The numbers exercise"
            " the pipeline; they are not the results of any real detector."
            + (f" Methods built on them: {', '.join(methods)}." if methods else ""),)


def _method_section(r: _Run, prov: Mapping[str, Provenance]) -> list[Block]:
    blocks: list[Block] = [RunPart("facts", _run_context(r))]
    if r.preset_note:
        blocks.append(Text(r.preset_note))
    empty = r.empty_groups()
    others = list(r.others)
    av2 = r.metrics.av2
    cols = ("method", "detections", *_method_columns(av2),
            *(f"{preset_label(p)} {c}" for p in others
              for c in _other_columns(r.others[p].av2)))
    rows = tuple((m.method, prov[m.method].status,
                  *(pct(v) for v in r.metrics.method_row(m.method, empty)),
                  *(pct(v) for p in others for v in r.others[p].official_row(m.method)))
                 for m in r.methods)
    caption = (f"mAP in percent: All / Many / Medium / Few at LCA 0 and hierarchical mAP (All)"
               f" at LCA 1 and 2, preset {r.preset}; "
               + ("CDS: av2's composite detection score (mean over the categories)."
                  if av2 else "NDS over the preset's classes."))
    for p in others:
        if r.others[p].av2:
            caption += (f" {preset_label(p)} mAP / CDS: av2's mean AP and CDS of preset {p}"
                        + (" (the official Argoverse 2 detection evaluation, 26 classes)."
                           if p == "av2" else "."))
            continue
        caption += (f" {preset_label(p)} mAP / NDS: the mean AP and NDS of preset {p}"
                    + (" (the official nuScenes detection protocol, 10 classes)."
                       if p == "nuscenes" else "."))
    if empty and av2 and not r.groups:
        caption += (" n/a: Many / Medium / Few are undefined: av2-lt3d takes them from the"
                    " train split's class counts, which this run's dataset does not hold.")
    elif empty and av2:
        caption += (f" n/a: {', '.join(g for g in GROUPS if g in empty)}: no class with GT in"
                    " the evaluated split is in the group (av2-lt3d's groups come from the"
                    " train split's class counts).")
    elif empty:
        caption += (f" n/a: {', '.join(g for g in GROUPS if g in empty)} has no GT in the"
                    " evaluated split (its mean would be 0 by the devkit's convention).")
    caption += (f" detections: {SIMULATED} when a detector behind the method is simulated.")
    blocks.append(Table(cols, rows, caption, "methods"))
    labels = [f"{c}\n({NO_GT})" if c in empty else c for c in METHOD_COLUMNS[:6]]
    series = {m.method: list(r.metrics.method_row(m.method, empty)[:6]) for m in r.methods}
    blocks.append(Image("methods", plots.method_bars(labels, series),
                        "mAP per frequency group and method"))
    blocks.append(RunPart("stages"))
    return blocks


def _method_columns(av2: bool) -> tuple[str, ...]:
    """:data:`METHOD_COLUMNS`, with CDS for NDS under an AV2 preset."""
    return tuple("CDS" if av2 and c == "NDS" else c for c in METHOD_COLUMNS)


def _other_columns(av2: bool) -> tuple[str, ...]:
    """:data:`OTHER_PRESET_COLUMNS`, with CDS for NDS for an AV2 preset."""
    return tuple("CDS" if av2 and c == "NDS" else c for c in OTHER_PRESET_COLUMNS)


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


def _bin_order(b: tuple[float, float]) -> tuple[bool, float, float]:
    return (math.isinf(b[1]), b[0], b[1])


def _class_ranges(r: _Run) -> dict[str, float]:
    """The preset's evaluation range per class (from the summary's ``cfg``, else the preset)."""
    got = (r.summary.get("cfg") or {}).get("class_range") or {}
    if got:
        return {str(c): float(v) for c, v in got.items()}
    from lt3d.metrics.presets import load_preset

    try:
        return load_preset(r.preset).class_range()
    except LT3DError:
        return {}


def _distance_section(r: _Run) -> list[Block]:
    blocks: list[Block] = []
    dist = {m.method: m.table("breakdown_distance") for m in r.methods}
    have = {k: v for k, v in dist.items() if v is not None}
    if have:
        first = next(iter(have.values()))
        bins = sorted(set(zip(first.column("bin_lo_m").to_pylist(),
                              first.column("bin_hi_m").to_pylist(), strict=True)),
                      key=_bin_order)
        series: dict[str, list[float]] = {}
        gts: list[int] = []
        n_classes: list[int] = []
        for method, t in have.items():
            vals = []
            gts, n_classes = [], []
            for lo, hi in bins:
                sub = t.filter((pc.field("bin_lo_m") == lo) & (pc.field("bin_hi_m") == hi))
                ngt = sub.column("num_gt").to_numpy()
                ap = sub.column("ap").to_numpy()
                vals.append(float(ap[ngt > 0].mean()) if (ngt > 0).any() else float("nan"))
                gts.append(int(ngt.sum()))
                n_classes.append(int(sub.num_rows))
            series[method] = vals
        labels = [_bin_label(lo, hi) for lo, hi in bins]
        ranges = _class_ranges(r)
        by_range: dict[float, list[str]] = {}
        for c in r.classes:
            if c in ranges:
                by_range.setdefault(ranges[c], []).append(c)
        blocks.append(Text(
            "Ego-distance bins of 10 m over each class's evaluation range (the preset's class"
            " range, beyond which the evaluation keeps no box), and the whole range (all); a bin"
            " covers the classes whose range reaches into it. Class ranges: " + "; ".join(
                f"{v:g} m: {', '.join(cs)}" for v, cs in sorted(by_range.items(), reverse=True))
            + "."))
        blocks.append(Image("ap-by-distance", plots.breakdown_bars(
            labels, series, "mAP (%) over classes with GT in the bin", "AP by ego distance",
            [f"{n} GT" for n in gts]), "AP by distance bin"))
        blocks.append(Table(("bin", "classes", "GT", *series), tuple(
            (lab, str(k), str(n), *(pct(series[m][i]) for m in series))
            for i, (lab, k, n) in enumerate(zip(labels, n_classes, gts, strict=True))),
            "mAP (%) per ego-distance bin: GT and predictions both restricted to the bin; mean"
            " AP over the thresholds (LCA 0) of the classes with GT in the bin. classes: the"
            " classes evaluated in the bin (their range reaches into it); n/a: no GT in the"
            " bin.", "distance"))
        fused = r.fused_method()
        shown = fused.method if fused is not None and fused.method in have else next(iter(have))
        t = have[shown]
        cells = {(lo, hi, c): (int(n), float(a)) for lo, hi, c, n, a in zip(
            t.column("bin_lo_m").to_pylist(), t.column("bin_hi_m").to_pylist(),
            t.column("class_name").to_pylist(), t.column("num_gt").to_pylist(),
            t.column("ap").to_pylist(), strict=True)}
        rows = []
        for c in r.display_classes():
            row = [c, f"{ranges[c]:g}" if c in ranges else "n/a"]
            for lo, hi in bins:
                got = cells.get((lo, hi, c))
                row.append("-" if got is None else pct(got[1]) if got[0] > 0 else "n/a")
            rows.append(tuple(row))
        blocks.append(Table(("class", "range (m)", *labels), tuple(rows),
                            f"AP (%) of {shown} per class and ego-distance bin (LCA 0, mean over"
                            " the thresholds); -: the bin lies beyond the class's range; n/a: no"
                            " GT of the class in the bin.", "distance-classes"))
    lacking = [k for k, v in dist.items() if v is None]
    if lacking:
        blocks.append(Text("No distance breakdown recorded for " + ", ".join(lacking)
                           + " (breakdown_distance.parquet is missing in the evaluation)."))
    return blocks


def _distance_visibility_section(r: _Run) -> list[Block]:
    blocks = _distance_section(r)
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


def _no_gt(values: tuple[float, ...], empty: frozenset[str]) -> tuple[float, ...]:
    """An ablation row (METHOD_COLUMNS) with the groups without GT undefined."""
    return tuple(float("nan") if c in empty else v
                 for c, v in zip(METHOD_COLUMNS, values, strict=True))


def _ablation_section(r: _Run) -> list[Block]:
    path = ablation_file(r.store, r.run_id, r.run.get("stages") or ())
    cols = ("row", *METHOD_COLUMNS)
    empty = r.empty_groups()
    if path.is_file():
        rows = [(name, _no_gt(vals, empty)) for name, vals in _read_ablation(path)]
        blocks: list[Block] = [Text(
            f"From {path.name} (the run's ablate stage, or lt3d ablate --out). Its calibrated "
            "rows are tuned on the evaluated split itself, as the paper's ablation is; the "
            "method table's MMLF is calibrated on the calibrate split.")]
    else:
        present = {m.method for m in r.methods}
        rows = [(name, r.metrics.method_row(method, empty))
                for method, name in _ABLATION_ORDER.items() if method in present]
        blocks = [Text(
            f"{NO_ABLATION} (no ablate stage, and no ablation/<run_id>.json of the run in the"
            " store; `lt3d ablate ... --out <store>/ablation/<run_id>.json` writes one, which"
            " `lt3d report RUN` then shows)." + (
                " The rows below are the run's own evaluated methods in ablation order; the"
                " calibration rows (+ calibration, + probabilistic fusion) need `lt3d ablate`."
                if rows else ""))]
    if rows:
        blocks.append(Table(cols, tuple((name, *(pct(v) for v in vals)) for name, vals in rows),
                            "mAP in percent, as the method table" + (
                                f" (n/a: {', '.join(g for g in GROUPS if g in empty)} has no GT"
                                " in the evaluated split)." if empty else "."), "ablation"))
        blocks.append(Image("ablation", plots.ablation_bars(
            [n for n, _ in rows], METHOD_COLUMNS, [v for _, v in rows]), "ablation rows"))
    grid = path.with_name(f"{path.stem}-grid.json")
    if path.is_file() and grid.is_file():
        blocks.append(Text(
            "The camera detector x matching grid (the paper's 2D vs 3D camera detectors, "
            "image-plane vs 3D matching), All / Many / Medium / Few mAP (LCA 0)."))
        blocks.append(Table(("camera detector", "matching", "method", "All", "Many", "Medium",
                             "Few"), _read_grid(grid, empty), "mAP in percent.",
                            "matching-grid"))
    return blocks


def _read_grid(path: Path, empty: frozenset[str] = frozenset()) -> tuple[tuple[str, ...], ...]:
    try:
        doc = json.loads(path.read_text())
        return tuple((str(c["detector"]), str(c["matching"]), str(c["method"]),
                      *(pct(float("nan") if k.capitalize() in empty else float(c[k]))
                        for k in ("all", "many", "medium", "few")))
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
    sensors = ds.read("sensors")
    images = has_images(ds.dataroot, sensors)
    examples = gallery.build_gallery(cache.open(lidar_key), fused, ds.read("samples"),
                                     sensors, ann, column, ds.dataroot, max_examples, images)
    if not examples:
        return [Text("Fusion changed no LiDAR box of this run (nothing relabelled, removed or"
                     " suppressed).")]
    blocks: list[Block] = [] if images else [Text(
        f"{NO_IMAGES.capitalize()} (its tables come without sensor files): each example"
        " is drawn in BEV only.")]
    blocks += [Text(
        "LiDAR boxes that fusion relabelled, removed or suppressed (score at most"
        f" {gallery.SUPPRESS_RATIO:g} times the LiDAR score), one per sample, in a fixed order."
        " In the images, 3D boxes are drawn as their projected 2D boxes (what late fusion"
        f" compares with the 2D detections); boxes scoring under {gallery.MIN_SCORE:g} are not"
        " drawn. The BEV is the ego frame (x forward, up).")]
    for i, ex in enumerate(examples, start=1):
        stem = f"gallery-{i:02d}-{ex.event.kind}-{_slug(ex.event.method)}"
        if ex.camera_png is not None:
            blocks.append(Image(f"{stem}-camera", ex.camera_png, f"example {i}: camera",
                                f"{i}. {ex.caption}", ex.camera_layout.as_dict()
                                if ex.camera_layout is not None else None))
        blocks.append(Image(f"{stem}-bev", ex.bev_png, f"example {i}: BEV",
                            "" if ex.camera_png is not None else f"{i}. {ex.caption}",
                            ex.bev_layout.as_dict() if ex.bev_layout is not None else None))
    return blocks


def build_document(store: Store | str | Path | None, run: str, max_examples: int = 6
                   ) -> tuple[dict[str, Any], Document]:
    """The run's registry row and its report document.

    The document holds the sections of :data:`SECTIONS`, with :class:`RunPart` placeholders
    where the run's own blocks go.
    """
    st = store if isinstance(store, Store) else Store(store)
    r = _load_run(st, run)
    prov = {m.method: provenance(st, [m.detections_key]) for m in r.methods}
    build = {
        "method-table": lambda: _method_section(r, prov),
        "class-histogram": lambda: _histogram_section(r),
        "ap-per-class": lambda: _ap_section(r),
        "pr-curves": lambda: _pr_section(r),
        "confusion": lambda: _confusion_section(r),
        "distance-visibility": lambda: _distance_visibility_section(r),
        "ablation": lambda: _ablation_section(r),
        "gallery": lambda: _gallery_section(r, max_examples),
    }
    sections = [Section(sid, title, build[sid]()) for sid, title in SECTIONS]
    return r.run, Document(_banner(r, prov), sections)


def build_sections(store: Store | str | Path | None, run: str,
                   max_examples: int = 6) -> tuple[str, list[Section]]:
    """The run id and the report's sections, the run's own blocks in place."""
    row, doc = build_document(store, run, max_examples)
    return str(row["run_id"]), _for_run(doc.sections, row)


# -- the document as data ------------------------------------------------------------------------
def _block_json(b: Block) -> dict[str, Any]:
    if isinstance(b, Text):
        return {"type": "text", "text": b.text}
    if isinstance(b, Facts):
        return {"type": "facts", "items": [list(i) for i in b.items]}
    if isinstance(b, Table):
        return {"type": "table", "columns": list(b.columns), "rows": [list(r) for r in b.rows],
                "caption": b.caption, "table_id": b.table_id}
    if isinstance(b, Image):
        return {"type": "image", "name": b.name, "alt": b.alt, "caption": b.caption,
                "layout": b.layout}
    return {"type": "run", "part": b.part, "context": [list(i) for i in b.context]}


def _block_from(d: Mapping[str, Any], figures: Path) -> Block:
    kind = d["type"]
    if kind == "text":
        return Text(str(d["text"]))
    if kind == "facts":
        return Facts(tuple((str(k), str(v)) for k, v in d["items"]))
    if kind == "table":
        return Table(tuple(d["columns"]), tuple(tuple(r) for r in d["rows"]), d["caption"],
                     d["table_id"])
    if kind == "image":
        return Image(d["name"], (figures / f"{d['name']}.png").read_bytes(), d["alt"],
                     d["caption"], d.get("layout"))
    if kind == "run":
        return RunPart(str(d["part"]), tuple((str(k), str(v)) for k, v in d["context"]))
    raise ValueError(f"unknown block type {kind!r}")


def document_json(doc: Document) -> str:
    """The document as JSON (figures by name; the PNGs are in ``figures/``)."""
    return json.dumps({"version": DOCUMENT_VERSION, "banner": list(doc.banner), "sections": [
        {"id": s.id, "title": s.title, "blocks": [_block_json(b) for b in s.blocks]}
        for s in doc.sections]}, indent=1, sort_keys=True) + "\n"


def read_document(folder: Path) -> Document:
    """The document of a shared report folder (:func:`write_shared_report`).

    Raises:
        InputError: no readable document there.
    """
    path = Path(folder) / DOCUMENT
    try:
        data = json.loads(path.read_text())
        if data.get("version") != DOCUMENT_VERSION:
            raise ValueError(f"version {data.get('version')}, expected {DOCUMENT_VERSION}")
        return Document(tuple(data["banner"]), [
            Section(s["id"], s["title"], [_block_from(b, path.parent / "figures")
                                          for b in s["blocks"]]) for s in data["sections"]])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"expected a report document ({exc})", file=str(path)) from None


# -- rendering -----------------------------------------------------------------------------------
_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2rem auto;
       max-width: 1250px; padding: 0 1rem; color: #222; background: #fff; }
h1 { font-size: 1.6rem; margin-bottom: 0.2rem; }
h2 { font-size: 1.25rem; border-bottom: 2px solid #ddd; padding-bottom: 0.2rem;
     margin-top: 2.2rem; }
nav a { margin-right: 0.8rem; }
.banner { background: #fff3cd; border: 2px solid #d39e00; color: #5c4400; padding: 0.6rem 1rem;
          margin: 0.8rem 0; font-size: 0.95rem; max-width: 1000px; }
.banner strong { color: #8a1c00; letter-spacing: 0.05em; }
table { border-collapse: collapse; margin: 0.8rem 0; font-size: 0.88rem; }
th, td { border: 1px solid #ccc; padding: 0.25rem 0.55rem; text-align: left; }
th { background: #f3f3f3; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
td.sim { color: #8a1c00; font-weight: 600; }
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
  imgs.forEach(function (im) {
    im.setAttribute("data-natural", im.naturalWidth + "x" + im.naturalHeight);
  });
  document.body.setAttribute("data-images", String(imgs.length));
  document.body.setAttribute("data-images-ok", ok ? "true" : "false");
});
""".strip()

_NUM = re.compile(r"^(-?[0-9.]+|n/a)$")


def _cell(j: int, v: str) -> str:
    e = html.escape
    if j and _NUM.match(v):
        return f'<td class="num">{e(v)}</td>'
    if v == SIMULATED:
        return f'<td class="sim">{e(v)}</td>'
    return f"<td>{e(v)}</td>"


def _html_block(b: Block) -> str:
    e = html.escape
    if isinstance(b, Text):
        return f"<p>{e(b.text)}</p>"
    if isinstance(b, Facts):
        items = "".join(f"<dt>{e(k)}</dt><dd>{e(v)}</dd>" for k, v in b.items)
        return f"<dl>{items}</dl>"
    if isinstance(b, Table):
        head = "".join(f"<th>{e(c)}</th>" for c in b.columns)
        body = "".join("<tr>" + "".join(_cell(j, v) for j, v in enumerate(row)) + "</tr>"
                       for row in b.rows)
        ident = f' id="table-{e(b.table_id)}"' if b.table_id else ""
        cap = f"<caption>{e(b.caption)}</caption>" if b.caption else ""
        return f"<table{ident}>{cap}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
    if isinstance(b, RunPart):
        raise ValueError("a run placeholder left in the sections (see _for_run)")
    data = base64.b64encode(b.png).decode("ascii")
    cap = f"<figcaption>{e(b.caption)}</figcaption>" if b.caption else ""
    layout = (f' data-layout="{e(json.dumps(b.layout, sort_keys=True))}"'
              if b.layout is not None else "")
    return (f'<figure id="figure-{e(b.name)}"{layout}><img src="data:image/png;base64,{data}"'
            f' alt="{e(b.alt)}">{cap}</figure>')


def render_html(title: str, sections: Sequence[Section], banner: Sequence[str] = ()) -> str:
    """The self-contained page (``banner``: the SIMULATED banner's paragraphs)."""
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
    ]
    for text in banner:
        head, sep, tail = text.partition(": ")
        body = f"<strong>{e(head)}</strong>{e(sep)}{e(tail)}" if sep else e(text)
        parts.append(f'<div class="banner" id="banner-simulated" role="alert">{body}</div>')
    parts.append(f"<nav>{nav}</nav>")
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
    if isinstance(b, RunPart):
        raise ValueError("a run placeholder left in the sections (see _for_run)")
    out = f"![{b.alt}](figures/{b.name}.png)"
    return out + (f"\n\n*{b.caption}*" if b.caption else "")


def render_markdown(title: str, sections: Sequence[Section], banner: Sequence[str] = ()) -> str:
    """The Markdown twin (figures referenced as ``figures/<name>.png``)."""
    parts = [f"# {title}", ""]
    for text in banner:
        head, sep, tail = text.partition(": ")
        parts += [f"> **{head}**{sep}{tail}" if sep else f"> {text}", ""]
    for s in sections:
        parts += [f"## {s.title}", "", f'<a id="{s.id}"></a>', ""]
        for b in s.blocks:
            parts += [_md_block(b), ""]
    return "\n".join(parts)


def run_title(run_id: str) -> str:
    """The title of a run's page."""
    return f"lt3d report: run {run_id}"


def _write(st: Store, out: Path, title: str, sections: Sequence[Section],
           banner: Sequence[str], document: Document | None = None, *,
           record: bool = True) -> ReportPaths:
    """Write a page (and, with ``document``, the shared document) into ``out``, whole."""
    names = [b.name for s in sections for b in s.blocks if isinstance(b, Image)]
    if len(set(names)) != len(names):
        raise ValueError(f"figure names: expected unique names, got {names}")
    # one writer per report folder (``lt3d gc`` leaves a held folder's staging alone)
    with st.lock("report", out.name), staged_dir(out, record=record) as tmp:
        (tmp / "figures").mkdir(parents=True)
        for s in sections:
            for b in s.blocks:
                if isinstance(b, Image):
                    (tmp / "figures" / f"{b.name}.png").write_bytes(b.png)
        if document is not None:
            (tmp / DOCUMENT).write_text(document_json(document), encoding="utf-8")
        (tmp / "report.html").write_text(render_html(title, sections, banner), encoding="utf-8")
        (tmp / "report.md").write_text(render_markdown(title, sections, banner),
                                       encoding="utf-8")
    return ReportPaths(out / "report.html", out / "report.md", out / "figures")


def write_report(store: Store | str | Path | None, run_id: str, out_dir: str | Path | None = None,
                 *, max_examples: int = 6) -> ReportPaths:
    """Write the whole report of a run (module docstring); ``run_id`` as :meth:`Registry.resolve`.

    Args:
        store: the store (or its root).
        run_id: a run id, unique prefix, ``latest`` or ``latest~N``.
        out_dir: the report folder (default ``<store>/runs/<run_id>``, the run's page);
            replaced whole.
        max_examples: the most gallery examples.

    Returns:
        The paths written.

    Raises:
        UnknownName: no such run.
        InputError: the run has no evaluation, or a file it names is malformed.
    """
    st = store if isinstance(store, Store) else Store(store)
    row, doc = build_document(st, run_id, max_examples)
    rid = str(row["run_id"])
    out = Path(out_dir) if out_dir is not None else run_page_dir(st, rid)
    return _write(st, out, run_title(rid), _for_run(doc.sections, row), doc.banner)


def write_shared_report(store: Store | str | Path | None, run_id: str, out_dir: str | Path, *,
                        max_examples: int = 6) -> ReportPaths:
    """Write the shared part of a run's report into ``out_dir`` (the ``report`` stage's artifact).

    ``report.json`` (the document, the run's own blocks as placeholders), ``figures/`` and a
    page of the shared part that describes no run (module docstring). The caller commits the
    folder's file record (the stage writes into its own staging folder).
    """
    st = store if isinstance(store, Store) else Store(store)
    _, doc = build_document(st, run_id, max_examples)
    out = Path(out_dir)
    title = f"lt3d report {out.name}: the part every run with these evaluations shares"
    return _write(st, out, title, _shared(doc.sections), doc.banner, doc)


def run_page_dir(store: Store, run_id: str) -> Path:
    """Where a run's own page goes: ``<store>/runs/<run_id>/``."""
    return store.root / RUN_PAGES / run_id


def write_run_report(store: Store | str | Path | None, run_id: str, shared_dir: str | Path,
                     out_dir: str | Path | None = None) -> ReportPaths:
    """Write a run's own page from a shared report folder and the run's registry row.

    No figure is drawn: the figures and tables are the shared document's; the run's header
    (status, start, end, error) and stages are read from the registry now.

    Args:
        store: the store (or its root).
        run_id: the run (as :meth:`Registry.resolve`).
        shared_dir: the report stage's folder (:func:`write_shared_report`).
        out_dir: the page's folder (default :func:`run_page_dir`); replaced whole.

    Raises:
        InputError: ``shared_dir`` holds no report document.
    """
    st = store if isinstance(store, Store) else Store(store)
    with st.lock("report", Path(shared_dir).name, shared=True):
        doc = read_document(Path(shared_dir))
    row = Registry(st).run(run_id)
    rid = str(row["run_id"])
    out = Path(out_dir) if out_dir is not None else run_page_dir(st, rid)
    return _write(st, out, run_title(rid), _for_run(doc.sections, row), doc.banner,
                  record=True)


def has_document(folder: str | Path) -> bool:
    """Whether a report folder holds a shared document (a page can be rendered from it)."""
    return (Path(folder) / DOCUMENT).is_file()

