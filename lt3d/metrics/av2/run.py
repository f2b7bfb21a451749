"""``lt3d evaluate --preset av2|av2-lt3d``: AV2 detections against AV2 ground truth.

Inputs:

* the detections: an AV2 box file (feather or parquet, :mod:`lt3d.io.av2.boxes`), or with
  ``dataset`` a detections-cache key (its boxes taken to the ego frame of their sweeps by
  :func:`lt3d.detections.formats.av2.av2_table`);
* the ground truth, either ``gt`` (an AV2 box file, av2's ``gts``) with ``av2_root`` (av2's
  ``dataset_dir``: ``<root>/<log_id>/{map/, city_SE3_egovehicle.feather}``, needed when ROI
  filtering is on), or ``dataset`` and ``split`` (an ``lt3d ingest av2`` dataset: the split's
  logs in ``<dataset>/av2/annotations.parquet``, poses and maps beside it). With a dataset, a
  detection of a sweep that is not a sample of the split is refused.

As av2: ROI filtering needs the maps and poses of the GT's logs (without them av2 raises
``ValueError``; here an :class:`~lt3d.errors.InputError` names what is missing), and a detection
of a log without GT is an error when ROI filtering is on (av2: ``KeyError``), a plain false
positive when it is off.

Outputs (``out_dir``, committed as a whole like the nuScenes evaluation): ``metrics_summary.json``
(``categories[CAT] = {AP, ATE, ASE, AOE, CDS}`` and ``average``, unrounded; the same under
``rounded``; ``ap_by_threshold``; for ``av2-lt3d`` also ``hierarchy`` and ``groups``), and with
``per_box`` the tables ``eval_detections.parquet`` / ``eval_gt.parquet`` (the input rows' keys
with :class:`~lt3d.metrics.av2.official.Av2Result`'s per-box columns).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.errors import InputError
from lt3d.io.store import Store
from lt3d.metrics.av2.config import Av2Preset, load_av2_preset
from lt3d.metrics.av2.official import AVERAGE, Av2Result

log = logging.getLogger(__name__)

#: Rows per row group of the per-box tables (they are built and written slice by slice).
_BATCH = 1 << 18
#: The tie rule, recorded in the summary (lt3d.metrics.av2.official module docstring).
TIE_RULE = ("equal scores inside one (sweep, category): the first in input row order goes "
            "first (av2: numpy's unstable argsort)")


def _split_gt(ds: Any, split: str) -> tuple[pa.Table, pa.Array, str]:
    """The split's GT rows of an ingested AV2 dataset, its sample tokens and the GT file."""
    import pyarrow.parquet as pq

    from lt3d.io.av2.boxes import validate_av2_boxes

    path = Path(ds.path) / "av2" / "annotations.parquet"
    if not path.is_file():
        raise InputError(f"expected an AV2 dataset (lt3d ingest av2), dataset {ds.name!r} has "
                         "no AV2 annotation table", file=str(path), field="--dataset")
    scenes = ds.read("scenes", columns=["scene_token", "splits"])
    in_split = [split in (s or []) for s in scenes.column("splits").to_pylist()]
    logs = pc.filter(scenes.column("scene_token"), pa.array(in_split, pa.bool_()))
    if len(logs) == 0:
        raise InputError(f"expected a split of dataset {ds.name!r}, got {split!r} (no log is in "
                         "it)", record=ds.name, field="--split")
    table = pq.read_table(path)
    table = table.filter(pc.is_in(table.column("log_id"), value_set=logs))
    samples = ds.read("samples", columns=["sample_token", "scene_token"])
    tokens = pc.filter(samples.column("sample_token"),
                       pc.is_in(samples.column("scene_token"), value_set=logs))
    return validate_av2_boxes(table, "gts", str(path)), tokens, str(path)


def _detections(submission: str | Path, ds: Any, store: Store) -> tuple[pa.Table, str]:
    from lt3d.io.av2.boxes import read_av2_boxes, validate_av2_boxes

    path = Path(submission)
    if path.exists() or ds is None:
        return read_av2_boxes(path, "dts"), str(path)
    from lt3d.detections.cache import DetectionCache
    from lt3d.detections.formats.av2 import av2_table
    from lt3d.detections.tables import Detections3D

    cache = DetectionCache(store)
    if not cache.has(str(submission)):
        raise InputError("expected an AV2 detection file or a detections cache key, found "
                         "neither", file=str(submission))
    entry = cache.get(str(submission))
    if entry.table != "detections_3d":
        raise InputError(f"expected 3D detections, got {entry.table}", record=str(submission),
                         field="key")
    origin = f"detections cache entry {entry.key}"
    dets = Detections3D.from_arrow(cache.open(entry.key), entry.taxonomy, origin=origin)
    return validate_av2_boxes(av2_table(dets, ds), "dts", origin), origin


def _check_sweeps(dts: pa.Table, tokens: pa.Array, origin: str, split: str) -> None:
    from lt3d.io.av2.ingest import sample_tokens

    mine = sample_tokens(dts.column("log_id"), dts.column("timestamp_ns"))
    ok = pc.is_in(mine, value_set=tokens).to_numpy(zero_copy_only=False)
    bad = np.flatnonzero(~np.asarray(ok, dtype=bool))
    if len(bad):
        r = int(bad[0])
        raise InputError(
            f"expected a detection of a sweep of split {split!r}, got log_id "
            f"{dts.column('log_id')[r].as_py()!r} timestamp_ns "
            f"{dts.column('timestamp_ns')[r].as_py()} (not a sample of the split)",
            file=origin, record=f"row {r}", field="timestamp_ns")


def run_evaluate_av2(
    submission: str | Path,
    preset: str,
    out_dir: str | Path | None = None,
    *,
    dataset: str | None = None,
    split: str | None = None,
    store: Store | str | Path | None = None,
    gt: str | Path | None = None,
    av2_root: str | Path | None = None,
    roi: bool = True,
    compat: bool = False,
    per_box: bool = True,
    manifest: Mapping[str, Any] | None = None,
    train_counts: Mapping[str, int] | None = None,
    train_dataset: str | None = None,
) -> tuple[Av2Result, dict[str, Any]]:
    """Evaluate AV2 detections under an AV2 preset (module docstring); returns (result, summary).

    The ``av2-lt3d`` groups (Many / Medium / Few) come from train-split GT box counts per
    category: ``train_counts`` as given, else the ``train`` logs of ``train_dataset`` (an
    ``lt3d ingest av2`` dataset in the store), else the ``train`` logs of ``dataset`` when it
    has any; without counts the summary has no groups and says so.

    Raises:
        InputError: bad or missing inputs (named), an output folder that cannot be replaced.
    """
    from lt3d.metrics.outputs import check_output_dir

    if out_dir is not None:
        check_output_dir(out_dir)
    cfg = load_av2_preset(preset)
    cfg = cfg.with_roi(cfg.eval_only_roi_instances and roi)
    st = store if isinstance(store, Store) else Store(store)
    t0 = time.perf_counter()
    ds = None
    tokens = None
    if gt is not None:
        if dataset is not None:
            raise InputError("expected either --gt or --dataset, got both", field="--gt")
        from lt3d.io.av2.boxes import read_av2_boxes

        gts = read_av2_boxes(gt, "gts")
        gt_origin = str(gt)
    elif dataset is not None and split is not None:
        ds = st.open_dataset(dataset)
        gts, tokens, gt_origin = _split_gt(ds, split)
    else:
        raise InputError("expected the ground truth: --gt GT.feather, or --dataset and --split",
                         field="--gt")
    dts, dts_origin = _detections(submission, ds, st)
    if tokens is not None:
        _check_sweeps(dts, tokens, dts_origin, str(split))
    region = _region(cfg, dts, dts_origin, gts, ds, av2_root)
    from lt3d.metrics.av2.official import evaluate_av2

    hier = "hierarchy" in cfg.extra
    res = evaluate_av2(dts, gts, cfg, region, dts_origin=dts_origin, gts_origin=gt_origin,
                       roi_all=hier, per_box=per_box)
    summary = _summary(res, cfg, roi=region is not None)
    if hier:
        counts, source = _group_counts(train_counts, train_dataset, ds, st)
        summary.update(_hierarchy(dts, gts, res, cfg, compat, counts, source))
    summary["eval_time"] = time.perf_counter() - t0
    summary["inputs"] = {"detections": dts_origin, "ground_truth": gt_origin,
                         "num_detections": dts.num_rows, "num_ground_truth": gts.num_rows}
    if ds is not None:
        summary["dataset"] = {"name": ds.name, "fingerprint": ds.fingerprint, "split": split}
    if out_dir is not None:
        write_av2_evaluation(res, summary, dts, gts, Path(out_dir), manifest, per_box=per_box)
    return res, summary


def _region(cfg: Av2Preset, dts: pa.Table, dts_origin: str, gts: pa.Table, ds: Any,
            av2_root: str | Path | None) -> Any:
    if not cfg.eval_only_roi_instances:
        return None
    from lt3d.metrics.av2.roi import Av2Roi

    logs = sorted(pc.unique(gts.column("log_id")).to_pylist())
    known = pc.is_in(dts.column("log_id"), value_set=pa.array(logs, pa.string()))
    bad = np.flatnonzero(~np.asarray(known.to_numpy(zero_copy_only=False), dtype=bool))
    if len(bad):  # before the maps are read: av2 raises KeyError here
        r = int(bad[0])
        raise InputError(
            "expected a log_id with ground truth, map and poses (ROI filtering is on; av2 "
            f"raises KeyError), got {dts.column('log_id')[r].as_py()!r}", file=dts_origin,
            record=f"row {r}", field="log_id")
    if ds is not None:
        return Av2Roi.from_store(Path(ds.path) / "av2", logs)
    if av2_root is None:
        raise InputError("expected --av2-root SPLIT_DIR (the folder of the log folders, with "
                         "their maps and poses) for ROI filtering, got none; --no-roi turns "
                         "ROI filtering off", field="--av2-root")
    root = Path(av2_root)
    if not root.is_dir():
        raise InputError("expected the folder of the AV2 log folders, found none",
                         file=str(root), field="--av2-root")
    return Av2Roi.from_dataset_dir(root, logs)


def _summary(res: Av2Result, cfg: Av2Preset, *, roi: bool) -> dict[str, Any]:
    cats = {c: res.metrics[c] for c in cfg.categories}
    rcats = {c: res.rounded[c] for c in cfg.categories}
    return {
        "preset": cfg.name, "version": cfg.version, "config_hash": cfg.config_hash(),
        "reference": cfg.reference, "roi": roi, "cfg": cfg.as_dict(),
        "categories": cats, "average": res.metrics[AVERAGE],
        "rounded": {"categories": rcats, "average": res.rounded[AVERAGE]},
        "ap_by_threshold": res.ap_by_threshold,
        "tie_rule": TIE_RULE,
    }


def train_split_counts(ds: Any, split: str = "train") -> dict[str, int] | None:
    """GT boxes per category in the ``split`` logs of an ingested AV2 dataset (None: no log)."""
    import pyarrow.parquet as pq

    path = Path(ds.path) / "av2" / "annotations.parquet"
    if not path.is_file():
        raise InputError(f"expected an AV2 dataset (lt3d ingest av2), dataset {ds.name!r} has "
                         "no AV2 annotation table", file=str(path), field="--train-dataset")
    scenes = ds.read("scenes", columns=["scene_token", "splits"])
    in_split = [split in (s or []) for s in scenes.column("splits").to_pylist()]
    logs = pc.filter(scenes.column("scene_token"), pa.array(in_split, pa.bool_()))
    if len(logs) == 0:
        return None
    table = pq.read_table(path, columns=["log_id", "category"])
    cats = pc.filter(table.column("category"), pc.is_in(table.column("log_id"), value_set=logs))
    vc = pc.value_counts(cats)
    return {str(v["values"]): int(v["counts"]) for v in vc.to_pylist()}


def _group_counts(train_counts: Mapping[str, int] | None, train_dataset: str | None, ds: Any,
                  st: Store) -> tuple[dict[str, int] | None, str | None]:
    """The train-split counts that give the groups, and where they came from."""
    if train_counts is not None:
        return dict(train_counts), "given train-split counts (--train-counts)"
    if train_dataset is not None:
        other = st.open_dataset(train_dataset)
        counts = train_split_counts(other)
        if counts is None:
            raise InputError(f"expected an AV2 dataset with a train split, dataset "
                             f"{train_dataset!r} has no train log", record=train_dataset,
                             field="--train-dataset")
        return counts, f"train-split GT box counts of dataset {other.name} ({other.fingerprint})"
    if ds is not None:
        counts = train_split_counts(ds)
        if counts is not None:
            return counts, f"train-split GT box counts of dataset {ds.name} ({ds.fingerprint})"
    return None, None


def load_train_counts(path: str | Path) -> dict[str, int]:
    """A ``--train-counts`` file: one JSON object of AV2 category -> train-split box count."""
    from lt3d.io.av2.boxes import av2_categories

    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except OSError as exc:
        raise InputError(f"cannot read the train counts: {exc.strerror or exc}", file=str(p),
                         field="--train-counts") from None
    except ValueError as exc:
        raise InputError(f"expected a JSON object of category -> count, got malformed JSON "
                         f"({exc})", file=str(p), field="--train-counts") from None
    if not isinstance(data, dict):
        raise InputError("expected a JSON object of category -> count, got "
                         f"{type(data).__name__}", file=str(p), field="--train-counts")
    for cat, n in data.items():
        if cat not in av2_categories():
            raise InputError(f"expected an AV2 category, got {cat!r}", file=str(p),
                             record=str(cat), field="--train-counts")
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise InputError(f"expected a count (an integer >= 0), got {n!r}", file=str(p),
                             record=str(cat), field="--train-counts")
    return {str(k): int(v) for k, v in data.items()}


def _hierarchy(dts: pa.Table, gts: pa.Table, res: Av2Result, cfg: Av2Preset,
               compat: bool, counts: Mapping[str, int] | None = None,
               source: str | None = None) -> dict[str, Any]:
    from lt3d.metrics.av2 import hierarchy as h

    aps = h.hierarchy_aps(dts, gts, cfg, roi_dts=res.roi_dts, roi_gts=res.roi_gts,
                          compat=compat)
    means = h.hierarchy_summary(aps, None)
    out: dict[str, Any] = {
        "hierarchy": {lvl: {"label_aps": dict(per_cat), "mean_ap": means.get(lvl, {}).get("All")}
                      for lvl, per_cat in aps.items()},
        "compat": "upstream" if compat else None,
    }
    from lt3d.taxonomy import load_taxonomy

    groups = (h.av2_groups(counts, cfg.taxonomy) if counts is not None
              else dict(load_taxonomy(cfg.taxonomy).groups))
    if groups:
        by = h.hierarchy_summary(aps, groups)
        out["groups"] = {g: {lvl: v[g] for lvl, v in by.items() if g in v}
                         for g in ("Many", "Medium", "Few")}
        out["group_of"] = {c: groups[c] for c in cfg.categories if c in groups}
        out["groups_source"] = source or "the taxonomy's groups"
    else:
        out["groups"] = {}
        out.setdefault("warnings", []).append(
            "no Many/Medium/Few groups: they come from train-split counts (--train-counts "
            "FILE.json, --train-dataset NAME, or a --dataset with train logs), none given")
    return out


def _keys(table: pa.Table, extra: str) -> dict[str, Any]:
    from lt3d.io.av2.ingest import sample_tokens

    return {
        "sample_token": sample_tokens(table.column("log_id"), table.column("timestamp_ns")),
        "log_id": table.column("log_id"), "timestamp_ns": table.column("timestamp_ns"),
        "category": table.column("category"), extra: table.column(extra),
    }


def write_av2_evaluation(res: Av2Result, summary: Mapping[str, Any], dts: pa.Table,
                         gts: pa.Table, out: Path, manifest: Mapping[str, Any] | None = None,
                         *, per_box: bool = True) -> list[str]:
    """Write ``metrics_summary.json`` (and the per-box tables) into ``out`` at once."""
    import pyarrow.parquet as pq

    from lt3d.io.store import staged_dir, write_manifest

    names = ["metrics_summary.json"]
    with staged_dir(out) as tmp:
        (tmp / "metrics_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        if per_box:
            for name, boxes, per, extra in (("eval_detections", dts, res.dts, "score"),
                                            ("eval_gt", gts, res.gts, "num_interior_pts")):
                writer = None
                for lo in range(0, max(boxes.num_rows, 1), _BATCH):  # bounded memory
                    part = boxes.slice(lo, _BATCH)
                    table = pa.table({**_keys(part, extra),
                                      **{c: per.column(c).slice(lo, _BATCH)
                                         for c in per.column_names}})
                    if writer is None:
                        writer = pq.ParquetWriter(tmp / f"{name}.parquet", table.schema,
                                                  compression="zstd")
                    writer.write_table(table)
                assert writer is not None
                writer.close()
                names.append(f"{name}.parquet")
        if manifest is not None:
            write_manifest(tmp / "_manifest.json", {**manifest, "files": sorted(names)})
    return names
