"""Benchmark: lt3d evaluation vs nuscenes-devkit 1.2.0, same inputs, same run.

For each scale (default 602 and 6019 val samples, 300 predictions per sample) this script

1. generates (or reuses from ``bench/.cache``) a metadata-only nuScenes table set with
   ``bench/gen_trainval_tables.py`` and a submission of perturbed GT plus false positives
   (all 10 classes, tied scores, NaN velocities, empty attributes), written with Python's json;
2. ingests the tables into a bench store with lt3d (a one-off, not timed here);
3. runs the devkit in its own virtual environment (``bench/refenv.sh``): ``NuScenes()`` load,
   then ``DetectionEval`` (loads the submission and GT, filters) + ``evaluate()`` — the
   "load to metrics" time, as in shared spec metrics.md section 4;
4. runs lt3d (read the submission JSON, compute all metrics) with the ``nuscenes`` and the
   ``lt3d`` preset, each in a fresh process, ``--repeats`` times;
5. runs the whole command a user runs, ``lt3d evaluate SUBMISSION --dataset --split val
   --preset P --out DIR``, timed from process start to exit, ``--repeats`` times, with the work
   time it prints; and the same with ``--per-box`` (the per-box tables written too);

and prints both times, the ratios (devkit load-to-metrics over lt3d's read-to-metrics, and over
lt3d's whole command), the whole command over its own printed work time, the peak memory of
each process, plus the parity of the two mAP/NDS values. Usage::

    bash bench/refenv.sh && .venv/bin/python bench/eval_vs_devkit.py [--scales 602,6019]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
CACHE = REPO / "bench" / ".cache"
DEVKIT_PY = REPO / "bench" / ".venv-devkit" / "bin" / "python"
PY = sys.executable
DETECTION = {
    "vehicle.car": "car", "vehicle.truck": "truck", "vehicle.bus.rigid": "bus",
    "vehicle.bus.bendy": "bus", "vehicle.trailer": "trailer",
    "vehicle.construction": "construction_vehicle", "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian", "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian", "vehicle.motorcycle": "motorcycle",
    "vehicle.bicycle": "bicycle", "movable_object.trafficcone": "traffic_cone",
    "movable_object.barrier": "barrier",
}
CLASSES = sorted(set(DETECTION.values()))


def lt3d_mapping() -> dict[str, str]:
    sys.path.insert(0, str(REPO))
    from lt3d.taxonomy import load_taxonomy

    return dict(load_taxonomy("nuscenes-lt3d").mapping)
ATTRS = ["", "vehicle.moving", "vehicle.parked", "pedestrian.moving", "cycle.with_rider"]

DEVKIT_SCRIPT = r"""
import json, resource, sys, time
t0 = time.perf_counter()
from nuscenes import NuScenes
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.detection.evaluate import DetectionEval
nusc = NuScenes(version="v1.0-trainval", dataroot=sys.argv[1], verbose=False)
t1 = time.perf_counter()
c1 = time.process_time()
ev = DetectionEval(nusc, config=config_factory("detection_cvpr_2019"), result_path=sys.argv[2],
                   eval_set="val", output_dir=sys.argv[3], verbose=False)
metrics, _ = ev.evaluate()
t2 = time.perf_counter()
c2 = time.process_time()
s = metrics.serialize()
print(json.dumps({"nuscenes_load_s": t1 - t0, "load_to_metrics_s": t2 - t1,
                  "load_to_metrics_cpu_s": c2 - c1,
                  "mean_ap": s["mean_ap"], "nd_score": s["nd_score"]}))
"""

LT3D_SCRIPT = r"""
import json, sys, time
t0 = time.perf_counter()
from lt3d.metrics.run import run_evaluate
import lt3d.metrics.evaluate, lt3d.metrics.inputs  # the kernels' modules: numba started
t1 = time.perf_counter()
res = run_evaluate(sys.argv[1], sys.argv[2], "val", sys.argv[3], None, sys.argv[4])
t2 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "read_to_metrics_s": t2 - t1,
                  "mean_ap": res.summary["mean_ap"], "nd_score": res.summary["nd_score"]}))
"""


def run_command(cmd: list[str]) -> tuple[str, float, float]:
    """Run a command; return its stdout, wall seconds (process start to exit), peak RSS MiB."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    out = proc.stdout.read() if proc.stdout else ""
    err = proc.stderr.read() if proc.stderr else ""
    if status != 0:
        raise SystemExit(f"{cmd[0]} failed ({status}):\n{err[-3000:]}")
    return out, wall, usage.ru_maxrss / 1024.0


def run_cli(sub: Path, name: str, preset: str, store: Path,
            *extra: str) -> tuple[float, float, float]:
    """``lt3d evaluate`` as a user runs it: (wall s, printed work s, peak RSS MiB)."""
    out_dir = CACHE / f"eval-out-{os.getpid()}"
    shutil.rmtree(out_dir, ignore_errors=True)
    try:
        out, wall, mem = run_command([str(REPO / ".venv" / "bin" / "lt3d"), "evaluate", str(sub),
                                      "--dataset", name, "--split", "val", "--preset", preset,
                                      "--out", str(out_dir), "--store", str(store), *extra])
    finally:
        shutil.rmtree(out_dir, ignore_errors=True)
    work = re.search(r"NDS [0-9.]+\s+\(([0-9.]+) s\)", out)
    if work is None:
        raise SystemExit(f"lt3d evaluate printed no work time:\n{out}")
    return wall, float(work.group(1)), mem


def run_measured(cmd: list[str]) -> tuple[dict[str, float], float, float]:
    """Run a child process; return its JSON line, wall seconds and peak RSS in MiB."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    out = proc.stdout.read() if proc.stdout else ""
    err = proc.stderr.read() if proc.stderr else ""
    if status != 0:
        raise SystemExit(f"{cmd[0]} failed ({status}):\n{err[-3000:]}")
    line = [ln for ln in out.splitlines() if ln.startswith("{")][-1]
    res = json.loads(line)
    res["cpu_s"] = usage.ru_utime + usage.ru_stime  # the process's CPU time (all threads)
    return res, wall, usage.ru_maxrss / 1024.0


def tables_for(scenes: int) -> Path:
    root = CACHE / f"eval-tables-s{scenes}"
    if not (root / "v1.0-trainval" / "sample.json").is_file():
        subprocess.run([PY, str(REPO / "bench" / "gen_trainval_tables.py"), str(root),
                        "--scenes", str(scenes), "--sweeps-per-sample", "0", "-q"], check=True)
    return root


def ingest(root: Path, store: Path, name: str) -> None:
    if not (store / "datasets" / name / "_manifest.json").is_file():
        subprocess.run([str(REPO / ".venv" / "bin" / "lt3d"), "ingest", "nuscenes", str(root),
                        "--version", "v1.0-trainval", "--store", str(store), "--name", name],
                       check=True, stdout=subprocess.DEVNULL)


def make_submission(store: Path, name: str, per_sample: int, out: Path, seed: int = 0,
                    mapping: dict[str, str] | None = None) -> int:
    """Perturbed GT + false positives, ``per_sample`` boxes per val sample."""
    mapping = mapping or DETECTION
    classes = sorted(set(mapping.values()))
    if out.is_file():
        return int(json.loads(out.with_suffix(".n").read_text()))
    sys.path.insert(0, str(REPO))
    from lt3d.io.store import Store

    ds = Store(store).open_dataset(name)
    samples = [s for s in ds.read("samples").to_pylist() if "val" in s["splits"]]
    ann = ds.read("annotations", columns=["sample_token", "raw_category", "tx_m", "ty_m",
                                          "tz_m", "width_m", "length_m", "height_m", "qw",
                                          "qz", "vx_m_per_s", "vy_m_per_s"]).to_pydict()
    by_sample: dict[str, list[int]] = {}
    for i, t in enumerate(ann["sample_token"]):
        by_sample.setdefault(t, []).append(i)
    rng = np.random.default_rng(seed)
    results: dict[str, list[dict[str, object]]] = {}
    total = 0
    for s in samples:
        boxes: list[dict[str, object]] = []
        for i in by_sample.get(s["sample_token"], []):
            cls = mapping.get(ann["raw_category"][i])
            if cls is None or rng.random() < 0.2:
                continue
            for _ in range(1 + int(rng.random() < 0.3)):
                if len(boxes) >= per_sample:
                    break
                t = [ann["tx_m"][i] + rng.normal(0, 0.8), ann["ty_m"][i] + rng.normal(0, 0.8),
                     ann["tz_m"][i] + rng.normal(0, 0.2)]
                yaw = 2 * np.arctan2(ann["qz"][i], ann["qw"][i]) + rng.normal(0, 0.3)
                boxes.append(_box(s["sample_token"], t, [ann["width_m"][i], ann["length_m"][i],
                                                          ann["height_m"][i]], yaw, rng,
                                  cls if rng.random() > 0.1 else str(rng.choice(classes))))
        while len(boxes) < per_sample:
            r, a = rng.uniform(1, 55), rng.uniform(-np.pi, np.pi)
            t = [s["ego_tx_m"] + r * np.cos(a), s["ego_ty_m"] + r * np.sin(a), 1.0]
            boxes.append(_box(s["sample_token"], t, [1.0, 2.0, 1.5], rng.uniform(-3, 3), rng,
                              str(rng.choice(classes))))
        total += len(boxes)
        results[s["sample_token"]] = boxes
    doc = {"meta": {"use_lidar": True, "use_camera": False, "use_radar": False,
                    "use_map": False, "use_external": False}, "results": results}
    out.write_text(json.dumps(doc))
    out.with_suffix(".n").write_text(str(total))
    return total


def _box(token: str, t: list[float], size: list[float], yaw: float, rng: np.random.Generator,
         cls: str) -> dict[str, object]:
    v = [float(x) for x in rng.normal(0, 1, 2)]
    if rng.random() < 0.05:
        v = [float("nan"), float("nan")]
    return {"sample_token": token, "translation": [float(x) for x in t],
            "size": [float(x) * float(rng.uniform(0.8, 1.2)) for x in size],
            "rotation": [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))],
            "velocity": v, "detection_name": cls,
            "detection_score": round(float(rng.beta(2, 3)), 3),  # 3 decimals: many ties
            "attribute_name": str(rng.choice(ATTRS))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scales", default="85,850", help="scene counts of the table sets "
                    "(85 -> ~602 val samples, 850 -> ~6019)")
    ap.add_argument("--preds-per-sample", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-devkit", action="store_true")
    ap.add_argument("--json-out", type=Path)
    args = ap.parse_args()
    CACHE.mkdir(parents=True, exist_ok=True)
    store = CACHE / "eval-store"
    rows = []
    for scenes in (int(x) for x in args.scales.split(",")):
        root = tables_for(scenes)
        name = f"bench-s{scenes}"
        ingest(root, store, name)
        sub = CACHE / f"eval-sub-s{scenes}-p{args.preds_per_sample}.json"
        n_boxes = make_submission(store, name, args.preds_per_sample, sub)
        sub_lt3d = CACHE / f"eval-sub-lt3d-s{scenes}-p{args.preds_per_sample}.json"
        make_submission(store, name, args.preds_per_sample, sub_lt3d, mapping=lt3d_mapping())
        subs = {"nuscenes": sub, "lt3d": sub_lt3d}
        n_samples = n_boxes // args.preds_per_sample
        row: dict[str, object] = {"scenes": scenes, "val_samples": n_samples, "boxes": n_boxes,
                                  "submission_mb": sub.stat().st_size / 1e6}
        for preset in ("nuscenes", "lt3d"):
            times, mems, walls = [], [], []
            for _ in range(args.repeats):
                res, wall, mem = run_measured([PY, "-c", LT3D_SCRIPT, str(subs[preset]), name,
                                               preset, str(store)])
                times.append(res["read_to_metrics_s"])
                walls.append(wall)
                mems.append(mem)
            row[f"lt3d_{preset}_s"] = statistics.median(times)
            row[f"lt3d_{preset}_process_s"] = statistics.median(walls)
            row[f"lt3d_{preset}_peak_mib"] = max(mems)
            row[f"lt3d_{preset}_map"] = res["mean_ap"]
            row[f"lt3d_{preset}_nds"] = res["nd_score"]
            for label, extra in (("cli", ()), ("cli_perbox", ("--per-box",))):
                cli = [run_cli(subs[preset], name, preset, store, *extra)
                       for _ in range(args.repeats)]
                row[f"lt3d_{preset}_{label}_s"] = statistics.median(c[0] for c in cli)
                row[f"lt3d_{preset}_{label}_work_s"] = statistics.median(c[1] for c in cli)
                row[f"lt3d_{preset}_{label}_over_work"] = statistics.median(c[0] / c[1]
                                                                            for c in cli)
                row[f"lt3d_{preset}_{label}_peak_mib"] = max(c[2] for c in cli)
                row[f"lt3d_{preset}_{label}_runs"] = [[round(x, 3) for x in c] for c in cli]
        if not args.skip_devkit:
            with tempfile.TemporaryDirectory() as tmp:
                res, wall, mem = run_measured([str(DEVKIT_PY), "-c", DEVKIT_SCRIPT, str(root),
                                               str(sub), tmp])
            row.update({"devkit_load_to_metrics_s": res["load_to_metrics_s"],
                        "devkit_nuscenes_load_s": res["nuscenes_load_s"],
                        "devkit_load_to_metrics_cpu_s": res["load_to_metrics_cpu_s"],
                        "devkit_process_s": wall, "devkit_process_cpu_s": res["cpu_s"],
                        "devkit_peak_mib": mem, "devkit_map": res["mean_ap"],
                        "devkit_nds": res["nd_score"]})
            row["ratio_nuscenes"] = res["load_to_metrics_s"] / row["lt3d_nuscenes_s"]  # type: ignore[operator]
            for label in ("cli", "cli_perbox"):
                row[f"ratio_nuscenes_{label}"] = (
                    res["load_to_metrics_s"] / row[f"lt3d_nuscenes_{label}_s"])  # type: ignore[operator]
            row["parity_map"] = abs(res["mean_ap"] - row["lt3d_nuscenes_map"])  # type: ignore[operator]
            row["parity_nds"] = abs(res["nd_score"] - row["lt3d_nuscenes_nds"])  # type: ignore[operator]
        row["lt3d_over_nuscenes"] = row["lt3d_lt3d_s"] / row["lt3d_nuscenes_s"]  # type: ignore[operator]
        rows.append(row)
        print(json.dumps(row, indent=1), flush=True)
    print("\n| val samples | boxes | devkit load-to-metrics | lt3d nuscenes | ratio | lt3d lt3d "
          "(3 LCAs) | lt3d/nuscenes | peak MiB devkit / lt3d | mAP parity |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['val_samples']} | {r['boxes']} | {r.get('devkit_load_to_metrics_s', 0):.1f} s"
              f" | {r['lt3d_nuscenes_s']:.2f} s | {r.get('ratio_nuscenes', 0):.0f}x"
              f" | {r['lt3d_lt3d_s']:.2f} s | {r['lt3d_over_nuscenes']:.2f}"
              f" | {r.get('devkit_peak_mib', 0):.0f} / {r['lt3d_nuscenes_peak_mib']:.0f}"
              f" | {r.get('parity_map', float('nan')):.1e} |")
    print("\nThe whole command, `lt3d evaluate ... --out DIR [--per-box]` (process start to "
          "exit; the printed work time in parentheses):\n")
    print("| val samples | command | devkit load-to-metrics | lt3d evaluate nuscenes | ratio "
          "| wall / work | lt3d evaluate lt3d | wall / work |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        for label, what in (("cli", "default"), ("cli_perbox", "--per-box")):
            print(f"| {r['val_samples']} | {what} | {r.get('devkit_load_to_metrics_s', 0):.1f} s"
                  f" | {r[f'lt3d_nuscenes_{label}_s']:.2f} s"
                  f" ({r[f'lt3d_nuscenes_{label}_work_s']:.2f} s)"
                  f" | {r.get(f'ratio_nuscenes_{label}', 0):.0f}x"
                  f" | {r[f'lt3d_nuscenes_{label}_over_work']:.2f}"
                  f" | {r[f'lt3d_lt3d_{label}_s']:.2f} s ({r[f'lt3d_lt3d_{label}_work_s']:.2f} s)"
                  f" | {r[f'lt3d_lt3d_{label}_over_work']:.2f} |")
    if args.json_out:
        args.json_out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
