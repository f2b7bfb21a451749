"""Benchmark: ``lt3d evaluate --preset av2`` vs av2 0.3.6's ``evaluate``, same inputs, same run.

1. generates (or reuses from ``bench/.cache``) a SIMULATED AV2 evaluation input: ``--sweeps``
   sweeps (default 6,000) over ``--logs`` synthetic logs, ``--per-sweep`` detections per sweep
   (default 300: perturbed GT, duplicates and false positives up to 170 m, scores continuous) and
   about 40 GT boxes per sweep, 26 categories in long-tailed proportions, ego-frame boxes, as
   av2 feather tables (``dts.feather``, ``gts.feather``);
2. runs av2's ``evaluate`` in its own virtual environment (``bash bench/av2env.sh 0.3.6``): a
   child process that reads both feathers with pandas and calls
   ``evaluate(dts, gts, DetectionCfg(eval_only_roi_instances=False), n_jobs=...)``, timed from
   process start to exit (imports, load, evaluation), ``--ref-repeats`` times;
3. runs the command a user runs, ``lt3d evaluate dts.feather --preset av2 --gt gts.feather
   --no-roi --out DIR``, timed from process start to exit, ``--repeats`` times;

and prints the medians, the ratio, each process's peak memory (``ru_maxrss``) and the parity of
the two summaries (largest difference of the unrounded values, rounded tables equal). ROI
filtering is off: the synthetic logs have no maps (the ROI is golden-tested on the fixture
logs). Usage::

    bash bench/av2env.sh 0.3.6 && .venv/bin/python bench/eval_av2_vs_ref.py [--sweeps 6000]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
CACHE = REPO / "bench" / ".cache"
AV2_PY = REPO / "bench" / ".venv-av2-0.3.6" / "bin" / "python"
CATEGORIES = (
    "ARTICULATED_BUS", "BICYCLE", "BICYCLIST", "BOLLARD", "BOX_TRUCK", "BUS",
    "CONSTRUCTION_BARREL", "CONSTRUCTION_CONE", "DOG", "LARGE_VEHICLE", "MESSAGE_BOARD_TRAILER",
    "MOBILE_PEDESTRIAN_CROSSING_SIGN", "MOTORCYCLE", "MOTORCYCLIST", "PEDESTRIAN",
    "REGULAR_VEHICLE", "SCHOOL_BUS", "SIGN", "STOP_SIGN", "STROLLER", "TRUCK", "TRUCK_CAB",
    "VEHICULAR_TRAILER", "WHEELCHAIR", "WHEELED_DEVICE", "WHEELED_RIDER",
)

AV2_SCRIPT = r"""
import json, sys, time
import pandas as pd
import av2.evaluation.detection.eval as ev
from av2.evaluation.detection.utils import DetectionCfg
rec = []
orig = ev.summarize_metrics
def recording(d, g, c):
    out = orig(d, g, c)
    rec.append(out.copy())
    return out
ev.summarize_metrics = recording
dts = pd.read_feather(sys.argv[1])
gts = pd.read_feather(sys.argv[2])
_, _, metrics = ev.evaluate(dts, gts, DetectionCfg(eval_only_roi_instances=False),
                            n_jobs=int(sys.argv[3]))
un = rec[0]
un.loc["AVERAGE_METRICS"] = un.mean()
tab = lambda df: {str(i): {str(c): float(df.loc[i, c]) for c in df.columns} for i in df.index}
print(json.dumps({"unrounded": tab(un), "rounded": tab(metrics)}))
"""


def make_inputs(out: Path, sweeps: int, logs: int, per_sweep: int, seed: int = 0) -> None:
    """The SIMULATED inputs (module docstring), written with pyarrow as feather."""
    import pyarrow as pa
    import pyarrow.feather as feather

    if (out / "dts.feather").is_file() and (out / "gts.feather").is_file():
        return
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    weights = 1.0 / (1 + np.arange(len(CATEGORIES))) ** 1.3
    weights = rng.permutation(weights / weights.sum())
    log_ids = [f"{k:08x}-0000-4000-8000-{rng.integers(0, 2**47):012x}" for k in range(logs)]
    per_log = math.ceil(sweeps / logs)
    sweep_log = np.repeat(np.arange(logs), per_log)[:sweeps]
    sweep_ts = (315_966_000_000_000_000 + np.tile(np.arange(per_log), logs)[:sweeps]
                * 100_000_000).astype(np.int64)
    n_gt = rng.poisson(40, sweeps)
    g_sweep = np.repeat(np.arange(sweeps), n_gt)
    m = len(g_sweep)
    g_cat = rng.choice(len(CATEGORIES), m, p=weights)
    r, a = rng.uniform(2, 160, m), rng.uniform(-np.pi, np.pi, m)
    g = {"tx_m": r * np.cos(a), "ty_m": r * np.sin(a), "tz_m": rng.normal(0, 0.5, m),
         "length_m": rng.uniform(0.3, 12, m), "width_m": rng.uniform(0.3, 3, m),
         "height_m": rng.uniform(0.5, 4, m)}
    yaw = rng.uniform(-np.pi, np.pi, m)
    g.update(qw=np.cos(yaw / 2), qx=np.zeros(m), qy=np.zeros(m), qz=np.sin(yaw / 2))
    pts = np.where(rng.random(m) < 0.1, 0, rng.integers(1, 500, m))
    # detections: perturbed GT (some twice), then false positives up to per_sweep
    hit = rng.random(m) < 0.8
    twice = hit & (rng.random(m) < 0.2)
    src = np.concatenate([np.flatnonzero(hit), np.flatnonzero(twice)])
    src = src[np.argsort(g_sweep[src], kind="stable")]
    counts = np.bincount(g_sweep[src], minlength=sweeps)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(src)) - starts[g_sweep[src]]
    src = src[rank < per_sweep]
    counts = np.minimum(counts, per_sweep)
    n_fp = per_sweep - counts
    f_sweep = np.repeat(np.arange(sweeps), n_fp)
    k = len(f_sweep)
    n_tp = len(src)
    sig = rng.choice([0.1, 0.3, 0.8, 1.5, 3.0], n_tp)
    rf, af = rng.uniform(1, 170, k), rng.uniform(-np.pi, np.pi, k)
    d = {}
    for c, noise in (("tx_m", 1.0), ("ty_m", 1.0), ("tz_m", 0.3)):
        fp = {"tx_m": rf * np.cos(af), "ty_m": rf * np.sin(af), "tz_m": rng.normal(0, 1, k)}[c]
        d[c] = np.concatenate([g[c][src] + rng.normal(0, 1, n_tp) * sig * noise, fp])
    for c, lo, hi in (("length_m", 0.3, 12), ("width_m", 0.3, 3), ("height_m", 0.5, 4)):
        d[c] = np.concatenate([g[c][src] * np.exp(rng.normal(0, 0.1, n_tp)),
                               rng.uniform(lo, hi, k)])
    dyaw = np.concatenate([yaw[src] + rng.normal(0, 0.3, n_tp), rng.uniform(-np.pi, np.pi, k)])
    d.update(qw=np.cos(dyaw / 2), qx=np.zeros(n_tp + k), qy=np.zeros(n_tp + k),
             qz=np.sin(dyaw / 2))
    score = np.concatenate([1 / (1 + np.exp(-(2 - sig + rng.normal(0, 1, n_tp)))),
                            rng.uniform(0, 0.8, k)])
    d_sweep = np.concatenate([g_sweep[src], f_sweep])
    d_cat = np.concatenate([np.where(rng.random(n_tp) < 0.05,
                                     rng.integers(0, len(CATEGORIES), n_tp), g_cat[src]),
                            rng.choice(len(CATEGORIES), k, p=weights)])
    order = rng.permutation(len(d_sweep))
    cats = pa.array(list(CATEGORIES), pa.string())
    logs_arr = pa.array(log_ids, pa.string())

    def table(cols: dict[str, np.ndarray], sweep: np.ndarray, cat: np.ndarray,
              extra: tuple[str, pa.Array]) -> pa.Table:
        t = {c: pa.array(v, pa.float64()) for c, v in cols.items()}
        t[extra[0]] = extra[1]
        t["log_id"] = logs_arr.take(pa.array(sweep_log[sweep]))
        t["timestamp_ns"] = pa.array(sweep_ts[sweep], pa.int64())
        t["category"] = cats.take(pa.array(cat))
        return pa.table(t)

    dts = table({c: v[order] for c, v in d.items()}, d_sweep[order], d_cat[order],
                ("score", pa.array(score[order], pa.float64())))
    gts = table(g, g_sweep, g_cat, ("num_interior_pts", pa.array(pts, pa.int64())))
    feather.write_feather(dts, out / "dts.feather")
    feather.write_feather(gts, out / "gts.feather")
    (out / "README").write_text("SIMULATED inputs of bench/eval_av2_vs_ref.py\n")


def run_measured(cmd: list[str]) -> tuple[str, float, float]:
    """Run a command; its stdout, wall seconds and this child's own peak RSS (MiB)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stderr is not None
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    out, err = proc.stdout.read(), proc.stderr.read()
    if status != 0:
        raise SystemExit(f"{cmd[:3]} failed ({status}):\n{err[-3000:]}")
    return out, wall, usage.ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweeps", type=int, default=6000)
    ap.add_argument("--logs", type=int, default=40)
    ap.add_argument("--per-sweep", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3, help="lt3d runs (median)")
    ap.add_argument("--ref-repeats", type=int, default=1, help="av2 runs (median)")
    ap.add_argument("--n-jobs", type=int, default=os.cpu_count() or 2,
                    help="av2's n_jobs (default: the CPU count)")
    args = ap.parse_args()
    if not AV2_PY.is_file():
        raise SystemExit("missing bench/.venv-av2-0.3.6: run bash bench/av2env.sh 0.3.6")
    data = CACHE / f"av2-eval-{args.sweeps}x{args.per_sweep}-l{args.logs}"
    make_inputs(data, args.sweeps, args.logs, args.per_sweep)
    dts, gts = data / "dts.feather", data / "gts.feather"
    print(f"inputs (SIMULATED): {data}")

    ref_times, ref_mem, ref = [], [], None
    for _ in range(args.ref_repeats):
        out, wall, mem = run_measured([str(AV2_PY), "-c", AV2_SCRIPT, str(dts), str(gts),
                                       str(args.n_jobs)])
        ref = json.loads(out.strip().splitlines()[-1])
        ref_times.append(wall)
        ref_mem.append(mem)
        print(f"av2 0.3.6 evaluate (n_jobs={args.n_jobs}): {wall:.2f} s, peak {mem:.0f} MiB "
              "(main process)")
    times, mems, work = [], [], []
    out_dir = CACHE / f"av2-eval-out-{os.getpid()}"
    summary = None
    for _ in range(args.repeats):
        shutil.rmtree(out_dir, ignore_errors=True)
        cmd = [str(REPO / ".venv" / "bin" / "lt3d"), "evaluate", str(dts), "--preset", "av2",
               "--gt", str(gts), "--no-roi", "--out", str(out_dir)]
        _, wall, mem = run_measured(cmd)
        summary = json.loads((out_dir / "metrics_summary.json").read_text())
        times.append(wall)
        mems.append(mem)
        work.append(summary["eval_time"])
        print(f"lt3d evaluate --preset av2: {wall:.2f} s (work {summary['eval_time']:.2f} s), "
              f"peak {mem:.0f} MiB")
    shutil.rmtree(out_dir, ignore_errors=True)
    assert ref is not None and summary is not None
    worst, equal = 0.0, True
    for cat, row in ref["unrounded"].items():
        mine = summary["average"] if cat == "AVERAGE_METRICS" else summary["categories"][cat]
        rmine = (summary["rounded"]["average"] if cat == "AVERAGE_METRICS"
                 else summary["rounded"]["categories"][cat])
        for k, v in row.items():
            if not (math.isnan(v) and math.isnan(mine[k])):
                worst = max(worst, abs(v - mine[k]))
            rv = ref["rounded"][cat][k]
            equal &= (math.isnan(rv) and math.isnan(rmine[k])) or rv == rmine[k]
    t_ref, t_lt = statistics.median(ref_times), statistics.median(times)
    print(f"\n{args.sweeps} sweeps x {args.per_sweep} detections "
          f"({summary['inputs']['num_detections']} dts, "
          f"{summary['inputs']['num_ground_truth']} GT), ROI off")
    print(f"  av2 0.3.6 evaluate, process start to exit: {t_ref:.2f} s (median of "
          f"{len(ref_times)}), peak {max(ref_mem):.0f} MiB (main process; workers not counted)")
    print(f"  lt3d evaluate --preset av2, start to exit: {t_lt:.2f} s (median of {len(times)}; "
          f"work {statistics.median(work):.2f} s), peak {max(mems):.0f} MiB")
    print(f"  speed-up: {t_ref / t_lt:.1f}x end to end")
    print(f"  parity: max |unrounded diff| {worst:.3g}, rounded tables equal: {equal}; "
          f"mAP {summary['rounded']['average']['AP']} vs "
          f"{ref['rounded']['AVERAGE_METRICS']['AP']}, "
          f"CDS {summary['rounded']['average']['CDS']} vs "
          f"{ref['rounded']['AVERAGE_METRICS']['CDS']}")


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    main()
