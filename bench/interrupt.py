"""Seconds from a Ctrl-C (SIGINT to the process group) to the exit of ``lt3d benchmark``.

For each mode (through Prefect with lt3d's temporary server, and ``--no-prefect``) and each
repeat: a fresh store, the small pipeline config (10 mini scenes x 3 samples, no report), a
SIGINT as soon as the first detection is recorded (a stage is running), then the time until the
process is gone. Also checks what the tests check (exit 130, one stderr line, no server left)
and prints the median per mode against the target (5 s).

    flock /tmp/lt3d-bench.lock .venv/bin/python bench/interrupt.py [--repeats 3] \
        [--modes prefect,no-prefect] [--signal INT|TERM] [--root bench/.cache/interrupt]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import psutil

CONFIG = """
name = "small"
[dataset]
name = "small"
source = { kind = "synth", scenes = 10, samples_per_scene = 3, seed = 1 }
[splits]
calibrate = "mini_train"
evaluate = "mini_val"
[detectors]
lidar = { name = "sim-lidar" }
camera_2d = { name = "sim-camera-2d" }
camera_3d = { name = "sim-camera-3d" }
[fusion]
methods = ["lidar-only", "mmf", "mmlf"]
calibrate = ["mmlf"]
[evaluation]
presets = ["lt3d"]
[report]
enabled = false
"""
TARGET_S = 5.0
MARK = Path("artifacts") / "slots" / "small" / "detect__lidar__mini_train.json"


def _servers(store: Path) -> list[psutil.Process]:
    home = str(store.resolve() / "prefect")
    found = []
    for proc in psutil.process_iter():
        try:
            if proc.status() != psutil.STATUS_ZOMBIE and proc.environ().get(
                    "PREFECT_HOME", "").startswith(home):
                found.append(proc)
        except psutil.Error:
            continue
    return found


def one(root: Path, mode: str, sig: signal.Signals, i: int) -> dict[str, Any]:
    """One interrupted run; its figures."""
    store = root / f"{mode}-{i}"
    if store.exists():
        shutil.rmtree(store)
    store.mkdir(parents=True)
    config = store / "small.toml"
    config.write_text(CONFIG)
    cmd = [sys.executable, "-m", "lt3d", "benchmark", str(config), "--store", str(store)]
    if mode == "no-prefect":
        cmd.append("--no-prefect")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env["LT3D_LOG_LEVEL"] = "WARNING"
    with (store / "out.txt").open("wb") as out, (store / "err.txt").open("wb") as err:
        proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=err, start_new_session=True)
    t_start = time.perf_counter()
    deadline = time.monotonic() + 600
    while not (store / MARK).exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise SystemExit(f"{mode}: the run ended or stalled before a stage ran "
                             f"(see {store / 'err.txt'})")
        time.sleep(0.005)
    servers = _servers(store)
    t0 = time.perf_counter()
    os.killpg(proc.pid, sig)
    try:
        rc = proc.wait(timeout=600)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        rc = proc.wait()
    seconds = time.perf_counter() - t0
    err_text = (store / "err.txt").read_text()
    return {"mode": mode, "repeat": i, "seconds": seconds, "to_stage_s": t0 - t_start, "rc": rc,
            "stderr_lines": len(err_text.splitlines()), "first_line": err_text[:200],
            "servers_seen": len(servers),
            "servers_left": len([p for p in servers if p.is_running()
                                 and p.status() != psutil.STATUS_ZOMBIE]) + len(_servers(store)),
            "traceback": "Traceback" in err_text, "connect_error": "ConnectError" in err_text}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--modes", default="prefect,no-prefect")
    ap.add_argument("--signal", choices=("INT", "TERM"), default="INT")
    ap.add_argument("--root", type=Path, default=Path("bench/.cache/interrupt"))
    ap.add_argument("--json-out", type=Path)
    args = ap.parse_args()
    sig = signal.Signals[f"SIG{args.signal}"]
    runs = [one(args.root, mode, sig, i) for mode in args.modes.split(",")
            for i in range(args.repeats)]
    expected_rc = 128 + int(sig)
    print(f"SIG{args.signal} to the process group once a stage runs; seconds to exit "
          f"(median of {args.repeats}), target <= {TARGET_S:.0f} s")
    print(f"{'mode':12s} {'median':>7s} {'min':>6s} {'max':>6s} {'rc':>12s} {'lines':>6s} "
          f"{'servers seen/left':>18s}  ok")
    failed = False
    for mode in args.modes.split(","):
        rs = [r for r in runs if r["mode"] == mode]
        secs = [r["seconds"] for r in rs]
        med = statistics.median(secs)
        ok = (med <= TARGET_S and all(r["rc"] == expected_rc and r["stderr_lines"] == 1
                                      and not r["servers_left"] and not r["traceback"]
                                      and not r["connect_error"] for r in rs))
        failed |= not ok
        print(f"{mode:12s} {med:7.2f} {min(secs):6.2f} {max(secs):6.2f} "
              f"{','.join(str(r['rc']) for r in rs):>12s} "
              f"{','.join(str(r['stderr_lines']) for r in rs):>6s} "
              f"{sum(r['servers_seen'] for r in rs):>9d}/{sum(r['servers_left'] for r in rs):<8d}"
              f"  {'OK' if ok else 'FAIL'}")
    if args.json_out:
        args.json_out.write_text(json.dumps(runs, indent=1))
    if failed:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
