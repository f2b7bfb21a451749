"""How the whole benchmark grows with the dataset: ``lt3d benchmark synth-val`` at several sizes.

For each runner (in-process ``--no-prefect``; the Prefect flow fanned out on a local Dask
cluster of 2 workers) and each size (a fraction of nuScenes val: 1/16, 1/4, 1 by default, and a
larger world, 4x, in-process only), on a fresh store:

1. a cold run of ``lt3d benchmark CONFIG --metadata-only`` (the whole command, as a user runs
   it, in a subprocess);
2. a re-run after swapping the camera-2D detector (the simulator at another quality and seed:
   a new detector key, so only what depends on it is computed again);
3. an unchanged re-run (everything from the cache).

While a command runs, its whole process tree (the CLI, the temporary Prefect server, the Dask
scheduler and workers, pool workers) is sampled every 0.1 s with psutil: resident memory (the
tree's sum) and CPU time (user + system, kept for processes that have exited). The registry's
per-stage end times split the samples into stages, which gives per stage: wall time, CPU time,
peak memory, and rows in / out (rows of the Parquet files of the stage's artifact, and of those
of the stages it reads). Last, per stage, the exponent ``k`` of ``time ~ samples^k`` fitted by
least squares over the cold runs' sizes.

Sizes up to 1 scale the number of scenes (``round(180 f)`` scenes, ``round(150 f)`` of them val,
40 samples each: the official scene names allow no more than 150 val scenes); larger sizes keep
the 180 scenes and scale the samples per scene (``40 f``).

    .venv/bin/python bench/scale.py                       # all of it (long: see the README)
    .venv/bin/python bench/scale.py --sizes 0.0625,0.25 --big 0 --runners inprocess
    .venv/bin/python bench/scale.py --report bench/.cache/scale/results.json   # table again

Writes ``results.json`` and the plot ``docs/scale.png`` (``--plot``), prints the tables in
Markdown (the README's "Scale" section is one of them).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import psutil

from lt3d.config import BenchmarkConfig, dump_toml, load_config
from lt3d.pipeline.benchmark import plan
from lt3d.pipeline.registry import Registry

BASE = "synth-val"
VAL_SCENES, TRAIN_SCENES, SAMPLES = 150, 30, 40
#: The camera-2D detector of the swapped re-run (another key: quality and seed differ).
SWAPPED_CAMERA_2D = {"name": "sim-camera-2d", "seed": 1, "params": {"quality": 0.4}}


def scaled(cfg: BenchmarkConfig, f: float) -> BenchmarkConfig:
    """``cfg`` (synth-val) at size ``f`` of nuScenes val, metadata-only."""
    if f <= 1:
        val = max(1, round(VAL_SCENES * f))
        scenes, per_scene = val + max(1, round(TRAIN_SCENES * f)), SAMPLES
    else:
        val, scenes, per_scene = VAL_SCENES, VAL_SCENES + TRAIN_SCENES, round(SAMPLES * f)
    src = {"kind": "synth", "scenes": scenes, "val_scenes": val,
           "samples_per_scene": per_scene, "seed": 0, "metadata_only": True}
    return cfg.with_changes({"dataset.source": src, "dataset.name": f"synth-val-{f:g}x",
                             "report.ablation": False})


# -- sampling ---------------------------------------------------------------------------------
@dataclass
class Sampler:
    """Samples a process tree's memory and CPU time every ``period`` seconds (a thread)."""

    pid: int
    period: float = 0.1
    samples: list[tuple[float, float, float]] = field(default_factory=list)  # t, rss, cpu
    _cpu: dict[tuple[int, float], float] = field(default_factory=dict)
    _stop: threading.Event = field(default_factory=threading.Event)

    def start(self) -> None:
        threading.Thread(target=self._loop, daemon=True).start()

    def stop(self) -> None:
        self._stop.set()

    def _loop(self) -> None:
        try:
            root = psutil.Process(self.pid)
        except psutil.NoSuchProcess:
            return
        while not self._stop.is_set():
            t = time.time()
            rss = 0.0
            try:
                procs = [root, *root.children(recursive=True)]
            except psutil.NoSuchProcess:
                break
            for p in procs:
                try:
                    with p.oneshot():
                        rss += p.memory_info().rss
                        c = p.cpu_times()
                        # (pid, create time) names a process; an exited one keeps its last value.
                        self._cpu[(p.pid, p.create_time())] = c.user + c.system
                except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                    continue
            self.samples.append((t, rss / 2**20, sum(self._cpu.values())))
            self._stop.wait(self.period)


def run_command(cmd: list[str]) -> tuple[float, Sampler, str]:
    """Run ``cmd`` sampled; return its wall time, the samples and its output."""
    env = {**os.environ, "LT3D_LOG_LEVEL": "WARNING"}
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    sampler = Sampler(proc.pid)
    sampler.start()
    out, _ = proc.communicate()
    wall = time.perf_counter() - t0
    sampler.stop()
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {proc.returncode}:\n{out[-4000:]}")
    return wall, sampler, out


# -- per-stage figures ------------------------------------------------------------------------
def _rows(path: Path) -> int:
    import pyarrow.parquet as pq

    if not path.exists():
        return 0
    files = [path] if path.is_file() else sorted(path.rglob("*.parquet"))
    return sum(pq.read_metadata(f).num_rows for f in files if not f.name.startswith("."))


def _artifact(store: Path, stage: str, key: str | None, dataset: str) -> Path | None:
    folders = {"detect": "detections", "fuse": "detections", "evaluate": "evaluations",
               "calibrate": "calibration", "ablate": "ablation", "report": "reports"}
    if stage == "ingest":
        return store / "datasets" / dataset
    if key is None or stage not in folders:
        return None
    return store / folders[stage] / key


def stage_figures(store: Path, cfg: BenchmarkConfig, run_id: str, sampler: Sampler
                  ) -> list[dict[str, Any]]:
    """Per stage of the run: wall, CPU, peak memory, rows in / out (checks folded in)."""
    info = Registry(store).run(run_id)
    t_prev = _ts(info["started_at"])
    needs = {s.slot: list(s.needs.values()) for s in plan(cfg)}
    rows_out: dict[str, int] = {}
    out: list[dict[str, Any]] = []
    for s in info["stages"]:
        t_end = _ts(s["ended_at"]) if s.get("ended_at") is not None else t_prev + s["seconds"]
        window = [x for x in sampler.samples if t_prev <= x[0] <= t_end]
        before = [x for x in sampler.samples if x[0] <= t_prev]
        cpu0 = before[-1][2] if before else 0.0
        cpu1 = window[-1][2] if window else cpu0
        peak = max((x[1] for x in window), default=float("nan"))
        t_prev = t_end
        if s["stage"] == "check":  # the data checks after a stage: counted with it
            if out:
                out[-1]["check_s"] += s["seconds"]
                out[-1]["cpu_s"] += cpu1 - cpu0
                out[-1]["peak_mb"] = max(out[-1]["peak_mb"], peak)
            continue
        art = _artifact(store, s["stage"], s["key"], info["dataset"] or cfg.dataset.name)
        rows_out[s["slot"]] = _rows(art) if art is not None else 0
        out.append({"slot": s["slot"], "stage": s["stage"], "status": s["status"],
                    "wall_s": s["seconds"], "check_s": 0.0, "cpu_s": cpu1 - cpu0,
                    "peak_mb": peak, "rows_out": rows_out[s["slot"]],
                    "rows_in": sum(rows_out.get(n, 0) for n in needs.get(s["slot"], ()))})
    return out


def _ts(value: Any) -> float:
    if isinstance(value, datetime):
        return value.timestamp()
    return datetime.fromisoformat(str(value)).timestamp()


# -- the runs ---------------------------------------------------------------------------------
def one_size(root: Path, runner: str, f: float) -> dict[str, Any]:
    base = scaled(load_config(BASE), f)
    swapped = base.with_changes({"detectors.camera_2d": SWAPPED_CAMERA_2D})
    store = root / f"{runner}-{f:g}x"
    if store.exists():
        shutil.rmtree(store)
    store.mkdir(parents=True)
    paths = {}
    for name, cfg in (("cold", base), ("swapped", swapped)):
        paths[name] = store.parent / f"{store.name}-{name}.toml"
        paths[name].write_text(dump_toml(cfg))
    extra = ["--no-prefect"] if runner == "inprocess" else ["--task-runner", "dask",
                                                            "--workers", "2"]
    result: dict[str, Any] = {"runner": runner, "size": f, "runs": {}}
    for name, cfg_name in (("cold", "cold"), ("swapped", "swapped"), ("unchanged", "swapped")):
        cfg = base if cfg_name == "cold" else swapped
        cmd = [sys.executable, "-m", "lt3d", "benchmark", str(paths[cfg_name]),
               "--store", str(store), *extra]
        wall, sampler, _ = run_command(cmd)
        run_id = Registry(store).resolve("latest")
        peak = max((x[1] for x in sampler.samples), default=float("nan"))
        cpu = sampler.samples[-1][2] if sampler.samples else float("nan")
        result["runs"][name] = {"wall_s": wall, "peak_mb": peak, "cpu_s": cpu, "run_id": run_id,
                                "stages": stage_figures(store, cfg, run_id, sampler)}
        print(f"{runner:9s} {f:6g}x {name:9s} {wall:8.1f} s  peak {peak:7.0f} MB", flush=True)
    ds = Registry(store).run(result["runs"]["cold"]["run_id"])["dataset"]
    result["samples"] = _rows(store / "datasets" / ds / "samples.parquet") or _rows(
        store / "datasets" / ds)
    result["annotations"] = _rows(store / "datasets" / ds / "annotations.parquet")
    shutil.rmtree(store, ignore_errors=True)  # keep the disk: the figures are in results.json
    return result


def fit_exponent(xs: list[float], ys: list[float]) -> float:
    """Least-squares slope of log y over log x (NaN with fewer than 2 usable points)."""
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys, strict=True) if x > 0 and y > 0]
    if len(pts) < 2:
        return float("nan")
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    return sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx if sxx else float("nan")


def _stage_group(slot: str) -> str:
    """Stage rows of the tables: a slot without its split (detect:lidar), per method for fuse."""
    parts = slot.split(":")
    if parts[0] == "detect":
        return ":".join(parts[:2])
    if parts[0] == "evaluate":
        return "evaluate"
    return ":".join(parts[:2]) if parts[0] == "fuse" else parts[0]


def tables(results: list[dict[str, Any]]) -> str:
    lines: list[str] = []
    for runner in dict.fromkeys(r["runner"] for r in results):
        rs = sorted((r for r in results if r["runner"] == runner), key=lambda r: r["size"])
        how = "`--no-prefect`" if runner == "inprocess" else "Prefect + Dask, 2 workers"
        lines.append(f"\n**{runner}** ({how}), cold runs, metadata-only\n")
        head = "| stage | " + " | ".join(
            f"{r['size']:g}x ({r['samples']:,} samples): wall s / CPU s / peak MB / rows in → out"
            for r in rs) + " | k |"
        lines += [head, "|" + "---|" * (len(rs) + 2)]
        groups: dict[str, list[dict[str, Any]]] = {}
        for r in rs:
            agg: dict[str, dict[str, Any]] = {}
            for s in r["runs"]["cold"]["stages"]:
                g = agg.setdefault(_stage_group(s["slot"]), {"wall_s": 0.0, "cpu_s": 0.0,
                                                              "peak_mb": 0.0, "rows_in": 0,
                                                              "rows_out": 0})
                g["wall_s"] += s["wall_s"] + s["check_s"]
                g["cpu_s"] += s["cpu_s"]
                g["peak_mb"] = max(g["peak_mb"], s["peak_mb"])
                g["rows_in"] += s["rows_in"]
                g["rows_out"] += s["rows_out"]
            for name, g in agg.items():
                groups.setdefault(name, []).append(g)
        for name, gs in groups.items():
            k = fit_exponent([r["samples"] for r in rs], [g["wall_s"] for g in gs])
            cells = [f"{g['wall_s']:.1f} / {g['cpu_s']:.1f} / {g['peak_mb']:.0f} / "
                     f"{g['rows_in']:,} → {g['rows_out']:,}" for g in gs]
            lines.append(f"| {name} | " + " | ".join(cells) + f" | {k:.2f} |")
        k_all = fit_exponent([r["samples"] for r in rs], [r["runs"]["cold"]["wall_s"] for r in rs])
        lines.append("| **whole command** | " + " | ".join(
            f"**{r['runs']['cold']['wall_s']:.1f}** / {r['runs']['cold']['cpu_s']:.1f} / "
            f"{r['runs']['cold']['peak_mb']:.0f}" for r in rs) + f" | {k_all:.2f} |")
        lines.append("| swapped camera-2D re-run (share of cold) | " + " | ".join(
            f"{r['runs']['swapped']['wall_s']:.1f} s "
            f"({r['runs']['swapped']['wall_s'] / r['runs']['cold']['wall_s']:.0%})" for r in rs)
            + " | |")
        lines.append("| unchanged re-run | " + " | ".join(
            f"{r['runs']['unchanged']['wall_s']:.1f} s" for r in rs) + " | |")
    return "\n".join(lines)


def plot(results: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runners = list(dict.fromkeys(r["runner"] for r in results))
    fig, axes = plt.subplots(1, len(runners), figsize=(6.5 * len(runners), 4.5), squeeze=False)
    for ax, runner in zip(axes[0], runners, strict=True):
        rs = sorted((r for r in results if r["runner"] == runner), key=lambda r: r["size"])
        xs = [r["samples"] for r in rs]
        series: dict[str, list[float]] = {}
        for r in rs:
            per: dict[str, float] = {}
            for s in r["runs"]["cold"]["stages"]:
                g = s["slot"].split(":")[0]
                per[g] = per.get(g, 0.0) + s["wall_s"] + s["check_s"]
            for g, v in per.items():
                series.setdefault(g, []).append(v)
        series["whole command"] = [r["runs"]["cold"]["wall_s"] for r in rs]
        for name, ys in series.items():
            if len(ys) == len(xs):
                ax.loglog(xs, ys, marker="o", lw=2.5 if name == "whole command" else 1.2,
                          label=f"{name} (k={fit_exponent(xs, ys):.2f})")
        ax.loglog(xs, [series["whole command"][0] * x / xs[0] for x in xs], "k:", lw=1,
                  label="linear")
        ax.set_title(f"lt3d benchmark synth-val --metadata-only, {runner}, cold")
        ax.set_xlabel("samples in the world")
        ax.set_ylabel("wall time, s")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, metadata={"Software": None})
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="0.0625,0.25,1", help="fractions of nuScenes val")
    ap.add_argument("--big", type=float, default=4.0, help="a larger size, in-process (0: none)")
    ap.add_argument("--runners", default="inprocess,dask")
    ap.add_argument("--root", type=Path, default=Path("bench/.cache/scale"))
    ap.add_argument("--plot", type=Path, default=Path("docs/scale.png"))
    ap.add_argument("--report", type=Path, help="print the tables of an earlier results.json")
    args = ap.parse_args()
    if args.report:
        results = json.loads(args.report.read_text())
    else:
        args.root.mkdir(parents=True, exist_ok=True)
        results_path = args.root / "results.json"
        results = []
        jobs = [(r, float(f)) for r in args.runners.split(",") for f in args.sizes.split(",")]
        if args.big > 0:
            jobs.append(("inprocess", args.big))
        for runner, f in jobs:
            results.append(one_size(args.root, runner, f))
            results_path.write_text(json.dumps(results, indent=1, default=str))
        print(f"results: {results_path}")
    print(tables(results))
    if args.plot:
        plot(results, args.plot)
        print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
