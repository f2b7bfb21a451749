"""Benchmark: ``lt3d ingest mcap`` on an MCAP of at least 1 GB vs a bare ``mcap`` decode; export.

Runs in the project venv. Generates (or reuses from ``bench/.cache/``) a synthetic world of one
long scene (``--samples`` key frames, LiDAR and six cameras each), ingests it from its nuScenes
tables, then measures, each in a fresh subprocess (wall time, peak RSS = ``ru_maxrss`` of the
child from ``os.wait4``, CPU times):

- export: ``lt3d export mcap --dataset D --split S --scene NAME --out big.mcap`` (the whole
  command; throughput = file size / wall time);
- bare decode: ``mcap.reader.make_reader(f).iter_decoded_messages(topics=..., log_time_order=True)``
  with ``mcap_protobuf``'s decoder factory over the topics the ingestion reads (``/tf``,
  ``/lidar_top``, each camera's image and calibration, ``/markers/annotations``), touching each
  decoded message: the floor any reader of the file pays (the target's baseline); and the same
  with ``log_time_order=False`` (file order, no log-time queue), for information;
- ingest: ``lt3d ingest mcap big.mcap --name N --store TMP`` (the whole command: read, decode,
  poses, point counts, sensor files, Parquet, manifest), into a fresh store removed afterwards.

``--repeats`` times, bare decode and ingest alternating (the page cache is warmed by a first
read of the file). Targets: ingest within 2x of the bare decode, ingest peak memory under 1 GiB
(streaming, whatever the file size). The file must be at least 1 GB (``--min-bytes``): with
fewer samples the script stops and says how many it needs; ``--samples 300 --min-bytes 0``
runs a quick, smaller check (a 0.18 GB file). It also prints the CPU-time ratio (user + sys)
and the load average: on a shared machine the wall-time ratio moves with the other jobs (the
ingestion uses two worker threads, the bare decode one thread).

    flock /tmp/lt3d-bench.lock .venv/bin/python bench/mcap_ingest.py [--repeats 3]
        [--samples 2100] [--keep] [--json-out bench/.cache/mcap_ingest.json]

Disk: the world (~0.9 MB per sample), the MCAP (~0.5 MB per sample) and the ingested copy of the
sensor files (~0.9 MB per sample) must fit: the script checks the free space first. Everything
it wrote is removed at the end of a complete run unless ``--keep``; a failed or interrupted run
keeps the generated world (``bench/.cache/mcap-synth-1x<samples>-seed<seed>``, about 11 minutes
to make at 2,100 samples on 2 busy cores) for the next one.
"""

from __future__ import annotations

import argparse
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
CACHE = HERE / ".cache"
PY = sys.executable
TIME_TARGET = 2.0
MEM_TARGET_MIB = 1024.0
#: Disk per sample: world files + MCAP + ingested sensor files (measured: 0.9 + 0.6 + 0.9 MB).
BYTES_PER_SAMPLE = 2.6e6

BARE = r"""
import sys
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
path = sys.argv[1]
log_time_order = sys.argv[2] == "log" if len(sys.argv) > 2 else True
with open(path, "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    topics = [c.topic for c in reader.get_summary().channels.values()
              if c.topic in ("/tf", "/lidar_top", "/markers/annotations")
              or c.topic.endswith(("/image_rect_compressed", "/camera_info"))]
    n = size = boxes = 0
    for schema, channel, message, decoded in reader.iter_decoded_messages(
            topics=topics, log_time_order=log_time_order):
        n += 1
        data = getattr(decoded, "data", None)
        if data is not None:
            size += len(data)
        if channel.topic == "/markers/annotations":
            boxes += len(decoded.entities)
print(f"decoded {n} messages, {size} data bytes, {boxes} boxes")
"""


@dataclass
class Run:
    """One measured subprocess."""

    tool: str
    wall_s: float
    peak_rss_mib: float
    user_s: float
    sys_s: float
    rc: int


def measure(cmd: list[str], tool: str, log_path: Path) -> Run:
    """Run cmd in a fresh process; return its wall time, peak RSS and CPU times."""
    with log_path.open("w") as log:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
        _, status, ru = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    rc = os.waitstatus_to_exitcode(status)
    rss_kib = ru.ru_maxrss / 1024 if sys.platform == "darwin" else ru.ru_maxrss
    run = Run(tool, wall, rss_kib / 1024, ru.ru_utime, ru.ru_stime, rc)
    if rc != 0:
        print(f"{tool} failed (exit {rc}); its output, {log_path}:\n{log_path.read_text()[-3000:]}")
        raise SystemExit(1)
    return run


def world(args: argparse.Namespace) -> tuple[Path, str, str, str]:
    """The cached world and its store: (store, dataset, split, scene name)."""
    root = CACHE / f"mcap-synth-1x{args.samples}-seed{args.seed}"
    store = root / "store"
    done = root / "ready.json"
    if not done.is_file():
        shutil.rmtree(root, ignore_errors=True)
        root.mkdir(parents=True)
        t0 = time.perf_counter()
        subprocess.run([PY, "-m", "lt3d", "synth", str(root / "synth"), "--scenes", "1",
                        "--samples-per-scene", str(args.samples), "--seed", str(args.seed)],
                       check=True, cwd=REPO)
        subprocess.run([PY, "-m", "lt3d", "ingest", "nuscenes", str(root / "synth"), "--version",
                        "v1.0-mini", "--store", str(store), "--name", "world"],
                       check=True, cwd=REPO)
        print(f"world generated and ingested in {time.perf_counter() - t0:.0f} s")
        scenes = json.loads((root / "synth" / "v1.0-mini" / "scene.json").read_text())
        import pyarrow.parquet as pq

        split = pq.read_table(store / "datasets" / "world" / "scenes.parquet",
                              columns=["split"]).column("split")[0].as_py()
        done.write_text(json.dumps({"scene": scenes[0]["name"], "split": split}))
    facts = json.loads(done.read_text())
    return store, "world", facts["split"], facts["scene"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2100, help="key frames of the one scene")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--min-bytes", type=float, default=1e9, help="smallest MCAP accepted")
    ap.add_argument("--keep", action="store_true", help="keep the world, the MCAP and the store")
    ap.add_argument("--json-out", type=Path)
    args = ap.parse_args()

    CACHE.mkdir(parents=True, exist_ok=True)
    free = shutil.disk_usage(CACHE).free
    need = args.samples * BYTES_PER_SAMPLE * 1.2
    print(f"free disk under {CACHE}: {free / 1e9:.1f} GB; this run needs about {need / 1e9:.1f} GB")
    if free < need:
        raise SystemExit("not enough free disk")
    store, dataset, split, scene = world(args)
    work = Path(tempfile.mkdtemp(prefix="mcap-bench-", dir=CACHE))
    mcap_file = work / f"{scene}.mcap"
    runs: list[Run] = []
    complete = False
    try:
        exp = measure([PY, "-m", "lt3d", "export", "mcap", "--dataset", dataset, "--split", split,
                       "--scene", scene, "--out", str(mcap_file), "--store", str(store)],
                      "export", work / "export.log")
        runs.append(exp)
        size = mcap_file.stat().st_size
        print(f"export: {size / 1e9:.2f} GB in {exp.wall_s:.1f} s "
              f"({size / 1e6 / exp.wall_s:.0f} MB/s), peak {exp.peak_rss_mib:.0f} MiB")
        if size < args.min_bytes:
            per = size / args.samples
            raise SystemExit(f"the MCAP has {size / 1e9:.2f} GB, under {args.min_bytes / 1e9:.2f}"
                             f" GB: use --samples {int(args.min_bytes / per * 1.05) + 1}")
        with mcap_file.open("rb") as f:  # warm the page cache for both readers
            while f.read(1 << 24):
                pass
        for i in range(args.repeats):
            runs.append(measure([PY, "-c", BARE, str(mcap_file), "file"],
                                "bare decode, file order", work / f"bare-file-{i}.log"))
            runs.append(measure([PY, "-c", BARE, str(mcap_file), "log"], "bare decode",
                                work / f"bare-{i}.log"))
            ing_store = work / f"store-{i}"
            runs.append(measure([PY, "-m", "lt3d", "ingest", "mcap", str(mcap_file), "--name",
                                 "bench", "--store", str(ing_store)], "ingest",
                                work / f"ingest-{i}.log"))
            print(f"repeat {i + 1}: bare {runs[-2].wall_s:.1f} s, ingest {runs[-1].wall_s:.1f} s "
                  f"({runs[-1].peak_rss_mib:.0f} MiB)")
            print("  " + (work / f"bare-{i}.log").read_text().strip().splitlines()[-1])
            if i + 1 < args.repeats or not args.keep:
                shutil.rmtree(ing_store, ignore_errors=True)
        complete = True
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
            if complete:  # an interrupted or failed run keeps the world for the next one
                shutil.rmtree(store.parent, ignore_errors=True)

    def med(tool: str, attr: str) -> float:
        return statistics.median(getattr(r, attr) for r in runs if r.tool == tool)

    bare, ing = med("bare decode", "wall_s"), med("ingest", "wall_s")
    peak = med("ingest", "peak_rss_mib")
    print()
    print(f"MCAP {size / 1e9:.2f} GB, {args.samples} key frames x (LiDAR + 6 cameras), "
          f"medians of {args.repeats}, {platform.node()}")
    print(f"{'':28s} {'wall s':>8s} {'peak MiB':>9s} {'user s':>7s} {'sys s':>6s}")
    for tool in ("export", "bare decode", "bare decode, file order", "ingest"):
        print(f"{tool:28s} {med(tool, 'wall_s'):8.1f} {med(tool, 'peak_rss_mib'):9.0f} "
              f"{med(tool, 'user_s'):7.1f} {med(tool, 'sys_s'):6.1f}")
    ratio = ing / bare
    cpu = (med("ingest", "user_s") + med("ingest", "sys_s")) / (
        med("bare decode", "user_s") + med("bare decode", "sys_s"))
    file_order = ing / med("bare decode, file order", "wall_s")
    print(f"ingest / bare decode: {ratio:.2f} (target <= {TIME_TARGET}) "
          f"{'OK' if ratio <= TIME_TARGET else 'SLOW'}; CPU time (user + sys) {cpu:.2f}; "
          f"against the bare decode in file order {file_order:.2f}")
    print(f"load average now {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print(f"ingest peak memory: {peak:.0f} MiB (target < {MEM_TARGET_MIB:.0f}) "
          f"{'OK' if peak < MEM_TARGET_MIB else 'OVER'}")
    print(f"export throughput: {size / 1e6 / exp.wall_s:.0f} MB/s "
          f"({args.samples / exp.wall_s:.0f} key frames/s), peak {exp.peak_rss_mib:.0f} MiB")
    if args.json_out:
        doc: dict[str, Any] = {"bytes": size, "samples": args.samples, "ratio": ratio,
                               "cpu_ratio": cpu, "ingest_peak_mib": peak,
                               "runs": [asdict(r) for r in runs]}
        args.json_out.write_text(json.dumps(doc, indent=2) + "\n")
    if ratio > TIME_TARGET or peak >= MEM_TARGET_MIB:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
