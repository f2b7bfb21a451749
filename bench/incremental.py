"""Cold run vs. a swapped camera-2D detector re-run of the shipped ``synth`` benchmark.

Runs ``lt3d benchmark`` (the Prefect flow, as ``make demo`` does) twice on a fresh store: the
shipped config, then the same config with another camera-2D detector (the simulator at a lower
training-data ``quality`` and another seed: a different detector key). Prints each stage's
status and time side by side, and the wall-time ratio of the re-run to the cold run.

    .venv/bin/python bench/incremental.py [--store bench/.cache/incremental] [--no-prefect]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from lt3d.config import dump_toml, load_config
from lt3d.pipeline.registry import Registry


def _run(config: Path, store: Path, no_prefect: bool) -> tuple[float, str]:
    cmd = [sys.executable, "-m", "lt3d", "benchmark", str(config), "--store", str(store)]
    if no_prefect:
        cmd.append("--no-prefect")
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env={**os.environ, "LT3D_LOG_LEVEL": "WARNING"},
                         capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise SystemExit(out.stdout + out.stderr)
    return wall, Registry(store).resolve("latest")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, default=Path("bench/.cache/incremental"))
    ap.add_argument("--no-prefect", action="store_true")
    args = ap.parse_args()
    if args.store.exists():
        shutil.rmtree(args.store)
    args.store.mkdir(parents=True)
    cold_cfg = load_config("synth")
    swapped = cold_cfg.with_changes({"detectors.camera_2d": {
        "name": "sim-camera-2d", "seed": 1, "params": {"quality": 0.4}}})
    paths = {}
    for name, cfg in (("cold", cold_cfg), ("swapped", swapped)):
        paths[name] = args.store / f"{name}.toml"
        paths[name].write_text(dump_toml(cfg))
    walls, runs = {}, {}
    for name in ("cold", "swapped"):
        walls[name], runs[name] = _run(paths[name], args.store, args.no_prefect)
    reg = Registry(args.store)
    a, b = (reg.run(runs[n]) for n in ("cold", "swapped"))
    sb = {s["slot"]: s for s in b["stages"]}
    print(f"{'stage':30s} {'cold':>20s}   {'swapped camera-2D re-run':>26s}   why (re-run)")
    for s in a["stages"]:
        if s["stage"] == "check":
            continue
        t = sb[s["slot"]]
        print(f"{s['slot']:30s} {s['status']:>10s} {s['seconds']:7.2f} s   "
              f"{t['status']:>16s} {t['seconds']:7.2f} s   {t['reason'][:90]}")
    checks = [sum(s["seconds"] for s in r["stages"] if s["stage"] == "check") for r in (a, b)]
    print(f"{'(data checks, all stages)':30s} {'':>10s} {checks[0]:7.2f} s   {'':>16s} "
          f"{checks[1]:7.2f} s")
    print(f"\nwall time: cold {walls['cold']:.1f} s, swapped re-run {walls['swapped']:.1f} s, "
          f"ratio {walls['swapped'] / walls['cold']:.3f} "
          f"({'in-process' if args.no_prefect else 'Prefect flow, temporary server'})")
    print(json.dumps({"cold_s": walls["cold"], "rerun_s": walls["swapped"],
                      "ratio": walls["swapped"] / walls["cold"], "runs": runs}))


if __name__ == "__main__":
    main()
