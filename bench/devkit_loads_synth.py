"""Check that lt3d's synthetic world loads in nuscenes-devkit's ``NuScenes()``.

Runs in the project venv. Writes the synthetic world with ``lt3d synth DATAROOT`` into a temporary
folder (or takes ``--dataroot`` of an existing nuScenes-format set), then runs this same file in
the devkit venv (``bench/.venv-devkit``, made by ``bench/refenv.sh``) with ``--devkit-side``,
which loads the set with ``NuScenes()`` and checks:

- the row count of every table equals the count that ``DATAROOT/lt3d_synth.json`` reports (or the
  ``gen_stats.json`` of ``bench/gen_trainval_tables.py``, or ``--expected FILE``);
- every sample has one keyframe per sensor channel, and the scene/sample/sample_data/annotation
  prev-next chains are consistent with the scene and instance first/last pointers and counts;
- ``box_velocity`` on a few annotations (finite for a track, NaN for a single-sample instance);
- ``get_sample_data`` on a camera and a lidar keyframe (and a lidar sweep, when there are sweeps),
  including that the returned data path exists when the set has sensor files.

Prints one OK/FAIL line per check and exits non-zero on any FAIL.

    .venv/bin/python bench/devkit_loads_synth.py [--scenes 4 --samples-per-scene 10 --seed 0]
    .venv/bin/python bench/devkit_loads_synth.py --dataroot DIR [--version v1.0-trainval]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
DEVKIT_PY = HERE / ".venv-devkit" / "bin" / "python"
LT3D_BIN = REPO / ".venv" / "bin" / "lt3d"
TABLES = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)


# --- project-venv side --------------------------------------------------------------------------


def find_counts(doc: Any) -> dict[str, int] | None:
    """The first mapping in doc whose keys are nuScenes table names and values are ints."""
    if isinstance(doc, dict):
        hits = {k: v for k, v in doc.items() if k in TABLES and isinstance(v, int)}
        if len(hits) >= 3:
            return hits
        for v in doc.values():
            found = find_counts(v)
            if found:
                return found
    elif isinstance(doc, list):
        for v in doc:
            found = find_counts(v)
            if found:
                return found
    return None


def find_version(dataroot: Path, doc: Any) -> str | None:
    if isinstance(doc, dict):
        v = doc.get("version")
        if isinstance(v, str) and (dataroot / v / "scene.json").is_file():
            return v
    dirs = sorted(p.parent.name for p in dataroot.glob("*/scene.json"))
    return dirs[0] if len(dirs) == 1 else None


def expected_counts(dataroot: Path, explicit: Path | None) -> tuple[dict[str, int] | None, str]:
    candidates = (
        [explicit] if explicit else [dataroot / "lt3d_synth.json", dataroot / "gen_stats.json"]
    )
    for path in candidates:
        if path.is_file():
            doc = json.loads(path.read_text())
            tables = doc.get("counts", {}).get("tables") if isinstance(doc, dict) else None
            if isinstance(tables, dict):  # lt3d_synth.json: counts.tables
                return {k: int(v) for k, v in tables.items() if k in TABLES}, str(path)
            return find_counts(doc), str(path)  # gen_stats.json: rows
    return None, "none"


def run_synth(dataroot: Path, args: argparse.Namespace) -> int:
    cmd = [
        str(LT3D_BIN), "synth", str(dataroot), "--scenes", str(args.scenes),
        "--samples-per-scene", str(args.samples_per_scene), "--seed", str(args.seed),
    ]  # fmt: skip
    print("$ " + " ".join(cmd), flush=True)
    return subprocess.run(cmd).returncode


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataroot", type=Path, help="check this set instead of running lt3d synth")
    ap.add_argument("--version", help="table folder (default: from lt3d_synth.json or the one)")
    ap.add_argument("--expected", type=Path, help="JSON with the expected table row counts")
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--samples-per-scene", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", action="store_true", help="keep the synth output folder")
    ap.add_argument("--devkit-side", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--counts-json", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.devkit_side:
        counts = json.loads(args.counts_json) if args.counts_json else None
        return devkit_checks(args.dataroot, args.version, counts)

    if not DEVKIT_PY.exists():
        print(f"missing {DEVKIT_PY}: run bash bench/refenv.sh first", file=sys.stderr)
        return 2
    tmp: Path | None = None
    if args.dataroot:
        dataroot = args.dataroot.resolve()
    else:
        tmp = Path(tempfile.mkdtemp(prefix="lt3d-synth-"))
        dataroot = tmp / "nuscenes"
        rc = run_synth(dataroot, args)
        if rc != 0:
            print(f"FAIL lt3d synth exited {rc}")
            return 1
    try:
        meta_path = dataroot / "lt3d_synth.json"
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else None
        version = args.version or find_version(dataroot, meta)
        if version is None:
            print(f"FAIL cannot tell the table folder under {dataroot}; pass --version")
            return 1
        counts, source = expected_counts(dataroot, args.expected)
        print(f"dataroot {dataroot}, version {version}, expected counts from {source}")
        if counts is None:
            print("FAIL no expected table counts found (lt3d_synth.json / gen_stats.json)")
            return 1
        cmd = [
            str(DEVKIT_PY), str(Path(__file__).resolve()), "--devkit-side",
            "--dataroot", str(dataroot), "--version", version,
            "--counts-json", json.dumps(counts),
        ]  # fmt: skip
        return subprocess.run(cmd).returncode
    finally:
        if tmp is not None and not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp is not None:
            print(f"kept {tmp}")


# --- devkit-venv side ---------------------------------------------------------------------------


class Checks:
    def __init__(self) -> None:
        self.failed = 0

    def check(self, ok: bool, what: str, detail: str = "") -> bool:
        print(f"{'OK  ' if ok else 'FAIL'} {what}{': ' + detail if detail else ''}", flush=True)
        self.failed += 0 if ok else 1
        return ok


def devkit_checks(dataroot: Path, version: str, counts: dict[str, int] | None) -> int:
    import math
    import time

    import numpy as np
    from nuscenes.nuscenes import NuScenes

    c = Checks()
    t0 = time.perf_counter()
    try:
        nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except Exception as exc:  # any load failure is the finding
        c.check(False, "NuScenes() loads", f"{type(exc).__name__}: {exc}")
        return 1
    c.check(True, "NuScenes() loads", f"{time.perf_counter() - t0:.2f}s")

    for table, n in sorted((counts or {}).items()):
        got = len(getattr(nusc, table))
        c.check(got == n, f"table {table} has {n} rows", "" if got == n else f"devkit has {got}")

    channels = {s["channel"] for s in nusc.sensor}
    bad = [s["token"] for s in nusc.sample if set(s["data"]) != channels]
    c.check(
        not bad,
        f"every sample has a keyframe for each of {len(channels)} channels",
        f"{len(bad)} samples do not" if bad else "",
    )

    # Scene -> sample chains.
    bad_scenes = 0
    for scene in nusc.scene:
        tok, n, last = scene["first_sample_token"], 0, ""
        while tok:
            rec = nusc.get("sample", tok)
            bad_scenes += rec["scene_token"] != scene["token"]
            last, tok, n = tok, rec["next"], n + 1
        bad_scenes += n != scene["nbr_samples"] or last != scene["last_sample_token"]
    c.check(bad_scenes == 0, "scene first/last/nbr_samples match the sample chains")

    # Instance -> annotation chains.
    bad_inst = 0
    for inst in nusc.instance:
        tok, n, last, ts = inst["first_annotation_token"], 0, "", -math.inf
        while tok:
            ann = nusc.get("sample_annotation", tok)
            t = nusc.get("sample", ann["sample_token"])["timestamp"]
            bad_inst += ann["instance_token"] != inst["token"] or t <= ts
            ts, last, tok, n = t, tok, ann["next"], n + 1
        bad_inst += n != inst["nbr_annotations"] or last != inst["last_annotation_token"]
    c.check(bad_inst == 0, "instance first/last/nbr_annotations match time-ordered chains")

    # sample_data chains: one channel per chain, increasing time, prev/next symmetric.
    bad_sd = 0
    for sd in nusc.sample_data:
        if sd["next"]:
            nxt = nusc.get("sample_data", sd["next"])
            bad_sd += (
                nxt["prev"] != sd["token"]
                or nxt["channel"] != sd["channel"]
                or nxt["timestamp"] <= sd["timestamp"]
            )
    c.check(
        bad_sd == 0,
        "sample_data prev/next chains are per channel and time-ordered",
        f"{bad_sd} bad links" if bad_sd else "",
    )

    # box_velocity: centred differences (prev and next) first, then one-sided ones.
    both = [a for a in nusc.sample_annotation if a["prev"] and a["next"]][:3]
    one = [a for a in nusc.sample_annotation if bool(a["prev"]) != bool(a["next"])][:1]
    single = [
        nusc.get("sample_annotation", i["first_annotation_token"])
        for i in nusc.instance
        if i["nbr_annotations"] == 1
    ][:1]
    c.check(bool(both or one), "there are tracked annotations (with prev or next)")
    for ann in both + one:
        v = nusc.box_velocity(ann["token"])
        ok = v.shape == (3,) and bool(np.all(np.isfinite(v)))
        c.check(ok, f"box_velocity({ann['token'][:8]}) finite", np.array2string(v, precision=3))
    for ann in single:
        v = nusc.box_velocity(ann["token"])
        c.check(bool(np.all(np.isnan(v))), f"box_velocity({ann['token'][:8]}) NaN for one box")

    # get_sample_data on every camera and the lidar keyframe of the sample with most boxes.
    sample = max(nusc.sample, key=lambda s: len(s["anns"]))
    n_anns = len(sample["anns"])
    cams = sorted(ch for ch in sample["data"] if ch.startswith("CAM"))
    lidars = sorted(ch for ch in sample["data"] if ch.startswith("LIDAR"))
    has_files = any((dataroot / d).is_dir() for d in ("samples", "sweeps"))
    cam_boxes: dict[str, int] = {}
    for ch in cams + lidars[:1]:
        try:
            path, boxes, intr = nusc.get_sample_data(sample["data"][ch])
        except Exception as exc:  # a crash is the finding
            c.check(False, f"get_sample_data({ch})", f"{type(exc).__name__}: {exc}")
            continue
        if has_files:
            c.check(Path(path).is_file(), f"{ch} data file exists", str(path))
        if ch.startswith("CAM"):
            ok = intr is not None and np.asarray(intr).shape == (3, 3) and len(boxes) <= n_anns
            cam_boxes[ch] = len(boxes)
            if not ok:
                c.check(False, f"get_sample_data({ch}) keyframe", f"intrinsic {intr}")
        else:
            c.check(
                intr is None and len(boxes) == n_anns,
                f"get_sample_data({ch}) keyframe returns every box",
                f"{len(boxes)}/{n_anns}",
            )
    if cams:
        seen = sum(cam_boxes.values())
        c.check(
            len(cam_boxes) == len(cams) and (seen > 0 or n_anns == 0),
            f"get_sample_data on the {len(cams)} camera keyframes",
            f"boxes in image {cam_boxes} of {n_anns}",
        )
    if lidars:
        sd = nusc.get("sample_data", sample["data"][lidars[0]])
        if sd["prev"]:
            sweep = nusc.get("sample_data", sd["prev"])
            if not sweep["is_key_frame"]:
                try:
                    _, boxes, _ = nusc.get_sample_data(sweep["token"])
                    c.check(
                        len(boxes) == len(sample["anns"]),
                        f"get_sample_data({lidars[0]} sweep) interpolates boxes",
                        f"{len(boxes)} boxes",
                    )
                except Exception as exc:
                    c.check(False, "get_sample_data(sweep)", f"{type(exc).__name__}: {exc}")
    if not cams:
        c.check(False, "a camera keyframe to test get_sample_data on")
    if not lidars:
        c.check(False, "a lidar keyframe to test get_sample_data on")

    print(f"{'ALL OK' if c.failed == 0 else f'{c.failed} check(s) FAILED'}")
    return 0 if c.failed == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
