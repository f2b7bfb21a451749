"""Benchmark: the SQL views and the per-class AP query over 3 million detections.

Target (issue 7 item 5): with DuckDB limited to 2 threads, ``sql/reports/ap_from_detections.sql``
(per-class 101-point AP at one threshold, from ``eval_detections`` + ``eval_gt``) over 3M
predictions in < 2 s (median of 5 runs, on an open connection).

The store is synthetic, built once with numpy into ``bench/.cache/sql-large/store`` (git-ignored;
``--rebuild`` to redo it):

* a dataset ``bench`` with ``--samples`` samples (``samples.parquet`` only) in scenes of 40;
* one detections_3d cache entry ``bench-lidar-0000000000000000`` with ``--per-sample``
  detections per sample (default 20,000 x 150 = 3M rows), one ``part.parquet`` per scene: the 18
  LT3D classes with a long-tailed frequency, scores ~ Beta(2, 5) rounded to 1e-4 (so equal scores
  occur, as in real submissions);
* one evaluation ``bench-nuscenes`` of those predictions: ``eval_detections`` (TP at each
  threshold more likely for high scores, nested 0.5 m c 1 m c 2 m c 4 m, each TP with its own GT
  token), ``eval_gt`` (the matched GT plus 25 % unmatched ones) and a ``metrics_summary.json``
  whose cfg has nuScenes' min_recall = min_precision = 0.1.

The SQL result is checked against the Python metric (``lt3d.metrics.curves``: processing order,
``metric_data``, ``calc_ap``) on the same arrays, and the maximum |difference| is printed.

Run from the repository root::

    .venv/bin/python bench/sql_large.py              # build (first time) and time
    .venv/bin/python bench/sql_large.py --checks     # also time sql/checks over the store
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lt3d.io.parquet import write_table  # noqa: E402
from lt3d.io.schemas import EVAL_THRESHOLDS, threshold_suffix  # noqa: E402
from lt3d.metrics.curves import calc_ap, metric_data  # noqa: E402
from lt3d.metrics.matching import processing_order  # noqa: E402
from lt3d.reports.duck import connect, query, read_query, run_checks  # noqa: E402
from lt3d.taxonomy import load_taxonomy  # noqa: E402

CACHE = ROOT / "bench" / ".cache" / "sql-large"
ENTRY = "bench-lidar-0000000000000000"
EVALUATION = "bench-nuscenes"
SAMPLES_PER_SCENE = 40
TP_RATE = {0.5: 0.15, 1.0: 0.25, 2.0: 0.32, 4.0: 0.38}  # mean TP fraction, nested


def _tokens(prefix: str, n: int) -> np.ndarray:
    return np.array([f"{prefix}{i:08x}" for i in range(n)], dtype=object)


def build(store: Path, n_samples: int, per_sample: int, seed: int) -> dict[str, float]:
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    if store.exists():
        shutil.rmtree(store)
    tax = load_taxonomy("nuscenes-lt3d")
    classes = np.array(tax.classes, dtype=object)
    freq = 1.0 / (1.0 + np.arange(len(classes))) ** 1.3
    freq /= freq.sum()
    n_scenes = -(-n_samples // SAMPLES_PER_SCENE)
    sample_tokens = _tokens("s", n_samples)
    scene_of_sample = np.arange(n_samples) // SAMPLES_PER_SCENE
    scene_tokens = _tokens("scene", n_scenes)

    ds = store / "datasets" / "bench"
    ds.mkdir(parents=True)
    split = ["val"] * n_samples
    samples = pa.table({
        "sample_token": sample_tokens.tolist(),
        "scene_token": scene_tokens[scene_of_sample].tolist(),
        "scene_name": [f"scene-{i:04d}" for i in scene_of_sample],
        "sample_index": pa.array(np.arange(n_samples) % SAMPLES_PER_SCENE, pa.int32()),
        "timestamp_us": np.arange(n_samples, dtype=np.int64) * 500_000,
        "split": split,
        "splits": [["val"]] * n_samples,
        **{c: pa.nulls(n_samples, pa.string()) for c in ("prev", "next", "lidar_token")},
        **{f"ego_{k}": pa.nulls(n_samples, pa.float64())
           for k in ("tx_m", "ty_m", "tz_m", "qw", "qx", "qy", "qz")},
    })
    write_table(samples, ds / "samples.parquet", "samples")
    (ds / "_manifest.json").write_text(json.dumps({"name": "bench", "fingerprint": "bench"}))

    # -- predictions ----------------------------------------------------------------------------
    n = n_samples * per_sample
    cls_idx = rng.choice(len(classes), size=n, p=freq)
    score = np.round(rng.beta(2.0, 5.0, n), 4)
    sample_idx = np.repeat(np.arange(n_samples), per_sample)
    det_index = np.tile(np.arange(per_sample, dtype=np.int32), n_samples)
    entry = store / "detections" / ENTRY
    box = {k: rng.normal(0.0, 20.0, n) for k in ("tx_m", "ty_m")}
    box["tz_m"] = rng.normal(1.0, 0.5, n)
    for k in ("length_m", "width_m", "height_m"):
        box[k] = rng.uniform(0.5, 5.0, n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    box.update(qw=np.cos(yaw / 2), qx=np.zeros(n), qy=np.zeros(n), qz=np.sin(yaw / 2))
    per_scene = SAMPLES_PER_SCENE * per_sample
    for s in range(n_scenes):
        lo, hi = s * per_scene, min((s + 1) * per_scene, n)
        part = pa.table({
            "sample_token": sample_tokens[sample_idx[lo:hi]].tolist(),
            "scene_token": [scene_tokens[s]] * (hi - lo),
            "detection_index": det_index[lo:hi],
            "class_name": classes[cls_idx[lo:hi]].tolist(),
            "score": score[lo:hi],
            **{k: v[lo:hi] for k, v in box.items()},
            "vx_m_per_s": np.full(hi - lo, np.nan),
            "vy_m_per_s": np.full(hi - lo, np.nan),
            "attribute_name": pa.nulls(hi - lo, pa.string()),
            "logit": pa.nulls(hi - lo, pa.float64()),
        })
        (entry / f"scene={scene_tokens[s]}").mkdir(parents=True)
        write_table(part, entry / f"scene={scene_tokens[s]}" / "part.parquet", "detections_3d")
    (entry / "_manifest.json").write_text(json.dumps({
        "key": ENTRY, "table": "detections_3d", "rows": n, "split": "val",
        "dataset": {"name": "bench"},
        "inputs": {"detector": {"name": "bench-lidar", "kind": "3d", "modality": "lidar",
                                "taxonomy": "nuscenes-lt3d"}, "split": "val"},
    }))
    t_det = time.perf_counter() - t0

    # -- evaluation -----------------------------------------------------------------------------
    # Nested TPs: one uniform draw u per prediction, TP at d iff u < rate(d) * (0.5 + score).
    u = rng.random(n)
    weight = 0.5 + score / score.mean() * 0.5
    tp = {d: u < TP_RATE[d] * weight for d in EVAL_THRESHOLDS}
    n_tp = int(tp[4.0].sum())
    n_gt = int(n_tp * 1.25)
    gt_tokens = _tokens("g", n_gt)
    gt_of_tp = np.full(n, -1, dtype=np.int64)
    gt_of_tp[tp[4.0]] = np.arange(n_tp)
    gt_cls = np.empty(n_gt, dtype=np.int64)
    gt_cls[:n_tp] = cls_idx[tp[4.0]]
    gt_cls[n_tp:] = rng.choice(len(classes), size=n_gt - n_tp, p=freq)
    gt_sample = np.empty(n_gt, dtype=np.int64)
    gt_sample[:n_tp] = sample_idx[tp[4.0]]
    gt_sample[n_tp:] = rng.integers(0, n_samples, n_gt - n_tp)
    det: dict[str, object] = {
        "row": np.arange(n, dtype=np.int64),
        "sample_token": sample_tokens[sample_idx].tolist(),
        "detection_index": det_index,
        "class_name": classes[cls_idx].tolist(),
        "score": score,
        "ego_dist_m": np.hypot(box["tx_m"], box["ty_m"]),
    }
    gt: dict[str, object] = {
        "annotation_token": gt_tokens.tolist(),
        "sample_token": sample_tokens[gt_sample].tolist(),
        "class_name": classes[gt_cls].tolist(),
        "ego_dist_m": rng.uniform(0.0, 50.0, n_gt),
        "visibility_level": rng.choice(["v0-40", "v40-60", "v60-80", "v80-100"], n_gt).tolist(),
        "num_pts": rng.integers(1, 500, n_gt),
    }
    for d in EVAL_THRESHOLDS:
        sfx = threshold_suffix(d)
        det[f"tp_{sfx}"] = tp[d]
        tok = np.where(tp[d], gt_of_tp, -1)
        det[f"gt_token_{sfx}"] = pa.array(
            gt_tokens[np.maximum(tok, 0)].tolist(), pa.string(), mask=tok < 0)
        det[f"lca1_{sfx}"] = pa.nulls(n, pa.string())
        det[f"lca2_{sfx}"] = pa.nulls(n, pa.string())
        matched = np.zeros(n_gt, dtype=bool)
        matched[gt_of_tp[tp[d]]] = True
        pred_row = np.full(n_gt, -1, dtype=np.int64)
        pred_row[gt_of_tp[tp[d]]] = np.nonzero(tp[d])[0]
        gt[f"matched_{sfx}"] = matched
        gt[f"pred_row_{sfx}"] = pa.array(pred_row, pa.int64(), mask=pred_row < 0)
    for k in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err"):
        det[k] = pa.array(np.where(tp[2.0], rng.random(n), np.nan), pa.float64(),
                          mask=~tp[2.0])
    folder = store / "evaluations" / EVALUATION
    folder.mkdir(parents=True)
    write_table(pa.table(det), folder / "eval_detections.parquet", "eval_detections")
    write_table(pa.table(gt), folder / "eval_gt.parquet", "eval_gt")
    (folder / "metrics_summary.json").write_text(json.dumps({
        "cfg": {"min_recall": 0.1, "min_precision": 0.1, "dist_th_tp": 2.0},
        "preset": {"name": "nuscenes-like", "version": 1},
        "dataset": {"name": "bench", "split": "val"},
    }))
    np.savez(CACHE / "truth.npz", cls=cls_idx, score=score, gt_cls=gt_cls,
             **{f"tp_{threshold_suffix(d)}": tp[d] for d in EVAL_THRESHOLDS})
    return {"detections_s": t_det, "total_s": time.perf_counter() - t0, "rows": float(n),
            "gt": float(n_gt)}


def python_aps(dist_th: float) -> tuple[dict[str, float], float]:
    truth = np.load(CACHE / "truth.npz")
    classes = load_taxonomy("nuscenes-lt3d").classes
    tp_all = truth[f"tp_{threshold_suffix(dist_th)}"]
    t0 = time.perf_counter()
    out = {}
    for i, c in enumerate(classes):
        rows = np.nonzero(truth["cls"] == i)[0]
        npos = int((truth["gt_cls"] == i).sum())
        is_tp = tp_all[rows]
        if npos == 0 or not is_tp.any():
            out[c] = 0.0
            continue
        order = processing_order(truth["score"][rows])
        tpf, conf = is_tp[order].astype(float), truth["score"][rows][order]
        errs = {k: np.zeros(int(tpf.sum())) for k in ("trans_err", "vel_err", "scale_err",
                                                      "orient_err", "attr_err")}
        out[c] = calc_ap(metric_data(tpf, conf, npos, errs, conf[tpf == 1.0]), 0.1, 0.1)
    return out, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20_000)
    ap.add_argument("--per-sample", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--dist-th", type=float, default=2.0)
    ap.add_argument("--rebuild", action="store_true")
    ap.add_argument("--checks", action="store_true", help="also time sql/checks")
    args = ap.parse_args()
    store = CACHE / "store"
    stamp = CACHE / "built.json"
    want = {"samples": args.samples, "per_sample": args.per_sample, "seed": args.seed}
    CACHE.mkdir(parents=True, exist_ok=True)
    have = json.loads(stamp.read_text()) if stamp.is_file() else None
    if args.rebuild or have is None or have.get("params") != want:
        stamp.unlink(missing_ok=True)
        info = build(store, args.samples, args.per_sample, args.seed)
        stamp.write_text(json.dumps({"params": want, "build": info}))
        print(f"built {int(info['rows']):,} detections, {int(info['gt']):,} GT in"
              f" {info['total_s']:.1f} s (detection parts {info['detections_s']:.1f} s)")
    else:
        info = have["build"]
        print(f"store cached ({int(info['rows']):,} detections; built in"
              f" {info['total_s']:.1f} s)")

    sql = read_query(ROOT / "sql" / "reports" / "ap_from_detections.sql")
    params = {"evaluation_key": EVALUATION, "dist_th_m": args.dist_th}
    t0 = time.perf_counter()
    con = connect(store, threads=args.threads)
    t_connect = time.perf_counter() - t0
    try:
        n_rows = con.sql("select count(*) from eval_detections").fetchall()[0][0]
        n_det = con.sql("select count(*) from detections").fetchall()[0][0]
        times = []
        result = None
        for _ in range(args.runs):
            t = time.perf_counter()
            result = query(con, sql, params)
            times.append(time.perf_counter() - t)
    finally:
        con.close()
    assert result is not None
    got = dict(zip(result.column("class_name").to_pylist(), result.column("ap").to_pylist(),
                   strict=True))
    expected, t_py = python_aps(args.dist_th)
    worst = max(abs(got.get(c, 0.0) - v) for c, v in expected.items())
    med = statistics.median(times)
    print(f"eval_detections rows {n_rows:,}; detections view rows {n_det:,}")
    print(f"connect (views) {t_connect * 1000:.0f} ms")
    print(f"ap_from_detections @ {args.dist_th} m, {args.threads} threads: median"
          f" {med:.3f} s of {args.runs} ({', '.join(f'{t:.3f}' for t in times)})"
          f"  target < 2 s: {'OK' if med < 2.0 else 'MISSED'}")
    print(f"max |SQL - Python| AP over {len(expected)} classes: {worst:.3g}"
          f" (Python metric on the same arrays {t_py:.2f} s)")
    if args.checks:
        t = time.perf_counter()
        results = run_checks(store)
        print(f"sql/checks over the store: {time.perf_counter() - t:.2f} s "
              + ", ".join(f"{r.name} {r.num_rows}" for r in results))
    return 0 if worst <= 1e-9 else 1


if __name__ == "__main__":
    raise SystemExit(main())
