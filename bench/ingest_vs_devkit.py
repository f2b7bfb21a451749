"""Benchmark: ``lt3d ingest nuscenes`` vs nuscenes-devkit ``NuScenes()`` on a trainval-sized set.

Runs in the project venv. Generates (or reuses from ``bench/.cache/``) the synthetic trainval-scale
table set of ``bench/gen_trainval_tables.py``, then, in the same run and on the same inputs,
measures each of these in a fresh subprocess, ``--repeats`` times, alternating:

- devkit: ``bench/.venv-devkit/bin/python -c "NuScenes(version=..., dataroot=..., verbose=False)"``
  (the devkit's load: ``json.load`` of the 13 tables plus its reverse indices and record
  decorations; that indexing is part of what ``NuScenes()`` costs before it can be used);
- lt3d: ``.venv/bin/lt3d ingest nuscenes DATAROOT --version v1.0-trainval --store TMP`` into a
  fresh temporary store (JSON -> validated Parquet, with velocities and taxonomy classes).

Wall time and peak RSS (``ru_maxrss`` of the child from ``os.wait4``) are reported per run and as
medians, with the ratios devkit/lt3d time and lt3d/devkit memory. The target (issue 15) is at
least 10x faster and at most a quarter of the devkit's memory.

    .venv/bin/python bench/ingest_vs_devkit.py [--repeats 3] [--json-out bench/results.json]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
DEVKIT_PY = HERE / ".venv-devkit" / "bin" / "python"
LT3D_BIN = REPO / ".venv" / "bin" / "lt3d"
CACHE = HERE / ".cache"
GEN = HERE / "gen_trainval_tables.py"
TIME_TARGET = 10.0
MEM_TARGET = 1.0 / 4.0


@dataclass
class Run:
    """One measured subprocess."""

    tool: str
    wall_s: float
    peak_rss_mib: float
    user_s: float
    sys_s: float
    rc: int


def measure(cmd: list[str], tool: str, log_path: Path, env: dict[str, str] | None = None) -> Run:
    """Run cmd in a fresh process; return its wall time, peak RSS and CPU times."""
    with log_path.open("w") as log:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        _, status, ru = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    # ru_maxrss is in KiB on Linux (bytes on macOS).
    rss_kib = ru.ru_maxrss / 1024 if sys.platform == "darwin" else ru.ru_maxrss
    return Run(tool, wall, rss_kib / 1024, ru.ru_utime, ru.ru_stime, proc.returncode)


def gen_params(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "scenes": args.scenes,
        "samples_per_scene": args.samples_per_scene,
        "anns_per_sample": args.anns_per_sample,
        "sweeps_per_sample": args.sweeps_per_sample,
        "seed": args.seed,
        "version": args.version,
    }


def cached_dataroot(args: argparse.Namespace) -> tuple[Path, dict[str, Any]]:
    """Generate the table set under bench/.cache (keyed by parameters), or reuse it."""
    params = gen_params(args)
    gen_src = GEN.read_bytes()
    key = hashlib.sha256(
        (json.dumps(params, sort_keys=True) + hashlib.sha256(gen_src).hexdigest()).encode()
    ).hexdigest()[:12]
    root = CACHE / f"nuscenes-s{args.scenes}-seed{args.seed}-{key}"
    stats_path = root / "gen_stats.json"
    if stats_path.is_file():
        print(f"reusing cached table set {root}")
        return root, json.loads(stats_path.read_text())
    CACHE.mkdir(parents=True, exist_ok=True)
    # Drop stale sets of the same size and seed (other parameters or generator source).
    for old in CACHE.glob(f"nuscenes-s{args.scenes}-seed{args.seed}-*"):
        if old.is_dir():
            print(f"removing stale cached set {old}")
            shutil.rmtree(old)
    print(f"generating table set into {root} ...", flush=True)
    cmd = [
        sys.executable, str(GEN), str(root), "-q",
        "--version", args.version, "--scenes", str(args.scenes),
        "--samples-per-scene", str(args.samples_per_scene),
        "--anns-per-sample", str(args.anns_per_sample),
        "--sweeps-per-sample", str(args.sweeps_per_sample), "--seed", str(args.seed),
    ]  # fmt: skip
    subprocess.run(cmd, check=True)  # writes root/gen_stats.json last
    stats = json.loads(stats_path.read_text())
    print(f"generated in {stats['seconds']:.1f}s")
    return root, stats


def warm_page_cache(table_dir: Path) -> None:
    """Read every table once so that neither tool pays the first cold read."""
    for p in sorted(table_dir.glob("*.json")):
        with p.open("rb") as f:
            while f.read(1 << 24):
                pass


def devkit_cmd(dataroot: Path, version: str) -> list[str]:
    code = (
        "from nuscenes.nuscenes import NuScenes; "
        f"NuScenes(version={version!r}, dataroot={str(dataroot)!r}, verbose=False)"
    )
    return [str(DEVKIT_PY), "-c", code]


def lt3d_cmd(dataroot: Path, version: str, store: Path) -> list[str]:
    return [
        str(LT3D_BIN), "ingest", "nuscenes", str(dataroot), "--version", version,
        "--store", str(store),
    ]  # fmt: skip


def median(runs: list[Run], attr: str) -> float:
    return float(statistics.median(getattr(r, attr) for r in runs))


def fmt_table(dk: list[Run], lt: list[Run]) -> str:
    rows = [
        ("wall time (s)", "wall_s", "{:.2f}"),
        ("peak RSS (MiB)", "peak_rss_mib", "{:.0f}"),
        ("user CPU (s)", "user_s", "{:.2f}"),
        ("system CPU (s)", "sys_s", "{:.2f}"),
    ]
    out = [f"{'median of ' + str(len(dk)) + ' runs':<22}{'devkit':>12}{'lt3d':>12}"]
    for label, attr, f in rows:
        out.append(f"{label:<22}{f.format(median(dk, attr)):>12}{f.format(median(lt, attr)):>12}")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json-out", type=Path)
    ap.add_argument("--dataroot", type=Path, help="use this table set instead of generating one")
    ap.add_argument("--version", default="v1.0-trainval")
    ap.add_argument("--scenes", type=int, default=850)
    ap.add_argument("--samples-per-scene", type=int, default=40)
    ap.add_argument("--anns-per-sample", type=float, default=35.0)
    ap.add_argument("--sweeps-per-sample", type=float, default=66.5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", choices=("devkit", "lt3d"), help="measure one tool only (no ratios)")
    ap.add_argument("--keep-store", action="store_true", help="keep the last lt3d store")
    args = ap.parse_args(argv)

    tools = [args.only] if args.only else ["devkit", "lt3d"]
    if "devkit" in tools and not DEVKIT_PY.exists():
        print(f"missing {DEVKIT_PY}: run bash bench/refenv.sh first", file=sys.stderr)
        return 2
    if "lt3d" in tools and not LT3D_BIN.exists():
        print(f"missing {LT3D_BIN}: install the project (make install)", file=sys.stderr)
        return 2

    if args.dataroot:
        dataroot = args.dataroot.resolve()
        stats_file = dataroot / "gen_stats.json"
        stats: dict[str, Any] = json.loads(stats_file.read_text()) if stats_file.is_file() else {}
    else:
        dataroot, stats = cached_dataroot(args)
    table_dir = dataroot / args.version
    if stats:
        print(f"table set {table_dir}:")
        for t, n in stats["rows"].items():
            print(f"  {t:<20}{n:>12,} rows {stats['bytes'][t] / 1e6:>10.1f} MB")
        print(f"  {'total':<20}{'':>17}{sum(stats['bytes'].values()) / 1e6:>10.1f} MB")
    warm_page_cache(table_dir)
    load_start = os.getloadavg()
    print(f"load average before: {load_start[0]:.2f} (1 min), {os.cpu_count()} CPUs", flush=True)

    runs: dict[str, list[Run]] = {t: [] for t in tools}
    logdir = Path(tempfile.mkdtemp(prefix="lt3d-bench-logs-"))
    store_parent = Path(tempfile.mkdtemp(prefix="lt3d-bench-store-", dir=CACHE))
    env = dict(os.environ)
    env.pop("LT3D_STORE", None)
    failed = False
    try:
        for rep in range(args.repeats):
            for tool in tools:
                log_path = logdir / f"{tool}-{rep}.log"
                if tool == "devkit":
                    run = measure(devkit_cmd(dataroot, args.version), tool, log_path, env)
                else:
                    store = store_parent / f"store-{rep}"
                    run = measure(lt3d_cmd(dataroot, args.version, store), tool, log_path, env)
                    if not (args.keep_store and rep == args.repeats - 1):
                        shutil.rmtree(store, ignore_errors=True)
                status = "ok" if run.rc == 0 else f"FAILED rc={run.rc} (log {log_path})"
                print(
                    f"run {rep + 1}/{args.repeats} {tool:<6} {run.wall_s:8.2f} s "
                    f"{run.peak_rss_mib:8.0f} MiB  {status}",
                    flush=True,
                )
                if run.rc != 0:
                    print(log_path.read_text()[-3000:], file=sys.stderr)
                    failed = True
                    break
                runs[tool].append(run)
            if failed:
                break
    finally:
        if not args.keep_store:
            shutil.rmtree(store_parent, ignore_errors=True)
    if failed:
        return 1

    load_end = os.getloadavg()
    print(f"load average after: {load_end[0]:.2f} (1 min)")
    result: dict[str, Any] = {
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "loadavg_1min_before_after": [load_start[0], load_end[0]],
        },
        "dataroot": str(dataroot),
        "version": args.version,
        "table_rows": stats.get("rows", {}),
        "table_bytes": stats.get("bytes", {}),
        "repeats": args.repeats,
        "runs": {t: [asdict(r) for r in rs] for t, rs in runs.items()},
        "median": {
            t: {a: median(rs, a) for a in ("wall_s", "peak_rss_mib", "user_s", "sys_s")}
            for t, rs in runs.items()
        },
    }
    print()
    if args.only:
        m = result["median"][args.only]
        print(f"{args.only}: median wall {m['wall_s']:.2f} s, peak RSS {m['peak_rss_mib']:.0f} MiB")
    else:
        dk, lt = runs["devkit"], runs["lt3d"]
        speedup = median(dk, "wall_s") / median(lt, "wall_s")
        mem_ratio = median(lt, "peak_rss_mib") / median(dk, "peak_rss_mib")
        result["ratios"] = {
            "devkit_over_lt3d_time": speedup,
            "lt3d_over_devkit_memory": mem_ratio,
            "time_target_min": TIME_TARGET,
            "memory_target_max": MEM_TARGET,
            "time_ok": speedup >= TIME_TARGET,
            "memory_ok": mem_ratio <= MEM_TARGET,
        }
        print(fmt_table(dk, lt))
        print(
            f"speed-up (devkit / lt3d wall time): {speedup:.2f}x "
            f"(target >= {TIME_TARGET:.0f}x: {'met' if speedup >= TIME_TARGET else 'NOT met'})"
        )
        print(
            f"memory (lt3d / devkit peak RSS):    {mem_ratio:.3f} "
            f"(target <= 1/{1 / MEM_TARGET:.0f}: {'met' if mem_ratio <= MEM_TARGET else 'NOT met'})"
        )
    print(
        "note: the devkit figure is NuScenes() as a whole: interpreter start, imports (cv2, "
        "matplotlib, ...), json.load of the 13 tables and its reverse indexing/decoration "
        "(token->index maps, sample['data']/['anns'], category names on annotations) that it "
        "does before it can be queried. The lt3d figure is the whole `lt3d ingest` command: "
        "JSON read, validation, velocities and taxonomy classes, Parquet write and manifest."
    )
    if args.json_out:
        args.json_out.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json_out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
