"""Generate the AV2 hierarchical-AP golden cases: inputs here, outputs by av2 0.3.4 itself.

    bash bench/av2env.sh 0.3.4                               # once: bench/.venv-av2-0.3.4
    .venv/bin/python tests/golden/gen_av2_hierarchy_golden.py  # rewrites golden/av2_hierarchy/

Writes ``tests/golden/av2_hierarchy/<case>/{case.json, dts.feather, gts.feather}`` (deterministic:
numpy ``Generator`` seeded per case), then runs ``_run_av2_hierarchy.py`` with
bench/.venv-av2-0.3.4's Python, which adds ``upstream.json`` (``evaluate_hierarchy``'s table, or
what it raised) and, for ROI cases, ``upstream_roi.json`` (av2's own ROI membership of every row).
The fixture logs are ``tests/fixtures/av2/val/<log_id>/`` (annotations, poses, map JSON); the ROI
case uses that folder as av2's ``dataset_dir``. See tests/golden/README.md for the cases.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.feather as feather

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
FIXTURES = REPO / "tests" / "fixtures" / "av2" / "val"
VENV_PY = REPO / "bench" / ".venv-av2-0.3.4" / "bin" / "python"
LOG_A = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
LOG_B = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
GEOM = ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz")
#: The LT3D classes by superclass (av2 constants.py HIERARCHY; lt3d_reference.md section 2).
GROUPS = {
    "VEHICLE": ("REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "BOX_TRUCK", "TRUCK",
                "VEHICULAR_TRAILER", "TRUCK_CAB", "SCHOOL_BUS", "ARTICULATED_BUS"),
    "VULNERABLE": ("PEDESTRIAN", "WHEELED_RIDER", "BICYCLE", "BICYCLIST", "MOTORCYCLE",
                   "MOTORCYCLIST", "WHEELED_DEVICE", "WHEELCHAIR", "STROLLER", "DOG"),
    "MOVABLE": ("BOLLARD", "CONSTRUCTION_CONE", "SIGN", "CONSTRUCTION_BARREL", "STOP_SIGN",
                "MOBILE_PEDESTRIAN_CROSSING_SIGN", "MESSAGE_BOARD_TRAILER"),
}
CLASSES = tuple(c for g in GROUPS.values() for c in g)
PARENT = {c: g for g, cs in GROUPS.items() for c in cs}
#: AV2 categories LT3D does not evaluate (they still count toward upstream's per-sweep cap).
DROPPED = ("ANIMAL", "OFFICIAL_SIGNALER", "RAILED_VEHICLE", "TRAFFIC_LIGHT_TRAILER")
#: Every k-th annotated sweep of each fixture log goes into the fixture cases (size, and
#: upstream's O(N * M) Python loop).
SWEEP_STRIDE = 12

Rows = list[dict[str, object]]
Case = tuple[pa.Table, pa.Table, dict[str, object]]


def _boxes(rows: Rows, kind: str) -> pa.Table:
    """A box table from dicts: x, y, z, l, w, h, yaw, log, ts, cat, score (dts) / pts (gts)."""
    cols: dict[str, list[object]] = {c: [] for c in GEOM}
    extra = "score" if kind == "dts" else "num_interior_pts"
    for c in (extra, "log_id", "timestamp_ns", "category"):
        cols[c] = []
    for r in rows:
        yaw = float(r.get("yaw", 0.0))  # type: ignore[arg-type]
        vals = [r["x"], r.get("y", 0.0), r.get("z", 0.0), r.get("l", 1.0), r.get("w", 1.0),
                r.get("h", 1.0), np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        for c, v in zip(GEOM, vals, strict=True):
            cols[c].append(float(v))  # type: ignore[arg-type]
        cols[extra].append(r.get("score", 0.5) if kind == "dts" else int(r.get("pts", 10)))  # type: ignore[call-overload]
        cols["log_id"].append(r.get("log", LOG_A))
        cols["timestamp_ns"].append(int(r.get("ts", 1)))  # type: ignore[call-overload]
        cols["category"].append(r.get("cat", "REGULAR_VEHICLE"))
    types = {c: pa.float64() for c in GEOM}
    types.update({"score": pa.float64(), "num_interior_pts": pa.int64(), "log_id": pa.string(),
                  "timestamp_ns": pa.int64(), "category": pa.string()})
    return pa.table({c: pa.array(v, types[c]) for c, v in cols.items()})


# -- the fixture logs -----------------------------------------------------------------------------


def _fixture_gts() -> pa.Table:
    """Every SWEEP_STRIDE-th annotated sweep of both fixture logs, av2's GT columns."""
    parts = []
    for log in (LOG_A, LOG_B):
        t = feather.read_table(FIXTURES / log / "annotations.feather")
        stamps = np.unique(t.column("timestamp_ns").to_numpy())[::SWEEP_STRIDE]
        t = t.filter(pc.is_in(t.column("timestamp_ns"), pa.array(stamps)))
        t = t.append_column("log_id", pa.array([log] * t.num_rows, pa.string()))
        parts.append(t.select([*GEOM, "num_interior_pts", "log_id", "timestamp_ns", "category"]))
    gts = pa.concat_tables(parts)
    return gts.cast(pa.schema([(c, pa.float64()) for c in GEOM]
                              + [("num_interior_pts", pa.int64()), ("log_id", pa.string()),
                                 ("timestamp_ns", pa.int64()), ("category", pa.string())]))


def _simulated_detections(gts: pa.Table, rng: np.random.Generator) -> pa.Table:
    """Simulated detections of the fixture GT: misses, noise, confusions, duplicates, FPs.

    Per GT: missed with p 0.15, else one detection with centre noise of a random scale (0.05 to
    1.5 m), the GT's class (p 0.8), a sibling class (p 0.12) or any LT3D class (p 0.08), and a
    duplicate with p 0.1; per sweep 5-40 false positives within 70 m (some of AV2 categories
    LT3D drops), and in every third sweep 60 extra BOLLARD false positives, so that sweeps pass
    upstream's 100-detection cap. Rows are shuffled inside each sweep and the sweeps shuffled.
    """
    g = {c: gts.column(c).to_numpy(zero_copy_only=False) for c in gts.column_names}
    sweeps = sorted(set(zip(g["log_id"], g["timestamp_ns"].tolist(), strict=True)))
    blocks: list[pa.Table] = []
    for si, (log, ts) in enumerate(sweeps):
        idx = np.flatnonzero((g["log_id"] == log) & (g["timestamp_ns"] == ts))
        rows: Rows = []
        for i in idx:
            if rng.random() < 0.15:
                continue
            cat = str(g["category"][i])
            for dup in range(2 if rng.random() < 0.1 else 1):
                sigma = float(rng.choice([0.05, 0.2, 0.5, 1.0, 1.5]))
                u = rng.random()
                if cat in PARENT and u < 0.12:
                    dcat = str(rng.choice(GROUPS[PARENT[cat]]))
                elif u < 0.2:
                    dcat = str(rng.choice(CLASSES))
                else:
                    dcat = cat
                yaw = 2 * np.arctan2(float(g["qz"][i]), float(g["qw"][i]))
                rows.append({"x": g["tx_m"][i] + rng.normal(0, sigma),
                             "y": g["ty_m"][i] + rng.normal(0, sigma),
                             "z": g["tz_m"][i] + rng.normal(0, sigma / 3),
                             "l": g["length_m"][i], "w": g["width_m"][i], "h": g["height_m"][i],
                             "yaw": yaw + rng.normal(0, 0.1), "log": log, "ts": ts, "cat": dcat,
                             "score": float(rng.uniform(0.05, 1.0)) * (0.7 if dup else 1.0)})
        for _ in range(int(rng.integers(5, 41))):
            r, a = 70 * np.sqrt(rng.random()), rng.uniform(-np.pi, np.pi)
            cat = str(rng.choice(DROPPED)) if rng.random() < 0.1 else str(rng.choice(CLASSES))
            rows.append({"x": r * np.cos(a), "y": r * np.sin(a), "z": rng.normal(0, 1),
                         "log": log, "ts": ts, "cat": cat, "score": float(rng.uniform(0, 0.6))})
        if si % 3 == 0:
            for _ in range(60):
                rows.append({"x": rng.uniform(-45, 45), "y": rng.uniform(-45, 45), "log": log,
                             "ts": ts, "cat": "BOLLARD", "score": float(rng.uniform(0, 0.3))})
        perm = rng.permutation(len(rows))
        blocks.append(_boxes([rows[int(k)] for k in perm], "dts"))
    order = rng.permutation(len(blocks))
    return pa.concat_tables([blocks[int(k)] for k in order])


def case_fixture(rng: np.random.Generator) -> Case:
    """Both fixture logs, simulated detections (every sweep has GT and detections)."""
    gts = _fixture_gts()
    return _simulated_detections(gts, rng), gts, {"note": "fixture logs, simulated detections"}


def case_fixture_identity(rng: np.random.Generator) -> Case:
    """Perfect detections of the fixture sweeps: dts = GT, every score 1.0 (ties everywhere)."""
    gts = _fixture_gts()
    dts = gts.drop_columns(["num_interior_pts"])
    dts = dts.add_column(10, "score", pa.array(np.ones(gts.num_rows)))
    return dts, gts, {"note": "identity: dts = GT, scores 1.0", "tie": True}


# -- hand-built cases -----------------------------------------------------------------------------


def case_bug_a(rng: np.random.Generator) -> Case:
    """Two detections of one GT; the sweep's last GT is another one (bug a)."""
    gts = [{"x": 10.0}, {"x": 30.0}]
    dts = [{"x": 10.1, "score": 0.9}, {"x": 10.2, "score": 0.8}]
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": "bug (a): matched GT not consumed"}


def case_bug_a_steal(rng: np.random.Generator) -> Case:
    """Perfect detections, the last GT's detection scored lowest: it finds its GT taken (bug a)."""
    gts = [{"x": 10.0}, {"x": 10.4}, {"x": 20.0}]
    dts = [{"x": 10.0, "score": 0.9}, {"x": 10.4, "score": 0.8}, {"x": 20.0, "score": 0.7}]
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": "bug (a): last GT taken early"}


def case_bug_b(rng: np.random.Generator) -> Case:
    """130 BOLLARD detections listed before 3 exact STOP_SIGN detections in one sweep (bug b)."""
    dts: Rows = [{"x": -40.0 + 0.5 * i, "y": 20.0, "cat": "BOLLARD", "score": 0.1}
                 for i in range(130)]
    dts += [{"x": 5.0 * (i + 1), "y": -5.0, "cat": "STOP_SIGN", "score": 0.9} for i in range(3)]
    gts = [{"x": 5.0 * (i + 1), "y": -5.0, "cat": "STOP_SIGN"} for i in range(3)]
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": "bug (b): cap over all classes",
                                                    "tie": True}


def case_bug_c(rng: np.random.Generator) -> Case:
    """One threshold without rows: the only detection is dropped at 0.5 m (bug c)."""
    gts = [{"x": 10.7}, {"x": 10.3, "cat": "LARGE_VEHICLE"}]
    dts = [{"x": 10.0, "score": 0.9}]
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": "bug (c): empty threshold"}


def case_edges(rng: np.random.Generator) -> Case:
    """Range at exactly 50 m (3D), GT without points, dropped categories, NaN score, ties in GT
    distance, a class without GT, two logs given out of order, LCA 1 vs LCA 2."""
    L1, L2 = LOG_B, LOG_A  # input lists the later log first
    gts: Rows = [
        {"log": L1, "ts": 5, "x": 30.0, "y": 40.0},  # exactly 50 m in the plane: excluded
        {"log": L1, "ts": 5, "x": 30.0, "y": 39.0, "z": 1.0},  # 49.6 m: kept
        {"log": L1, "ts": 5, "x": 10.0, "pts": 0},  # no interior point: excluded
        {"log": L1, "ts": 5, "x": 12.0, "cat": "ANIMAL"},  # not in any LCA set
        {"log": L1, "ts": 5, "x": 20.0, "cat": "PEDESTRIAN"},
        {"log": L1, "ts": 2, "x": 5.0, "y": 1.0}, {"log": L1, "ts": 2, "x": 5.0, "y": -1.0},
        {"log": L2, "ts": 9, "x": -8.0, "cat": "BUS"}, {"log": L2, "ts": 9, "x": -3.0},
        {"log": L2, "ts": 9, "x": 2.0, "cat": "BICYCLE"},
    ]
    dts: Rows = [
        {"log": L1, "ts": 5, "x": 30.0, "y": 40.0, "score": 0.95},  # beyond: not evaluated
        {"log": L1, "ts": 5, "x": 30.2, "y": 39.0, "z": 1.0, "score": 0.6},
        {"log": L1, "ts": 5, "x": 10.1, "score": 0.7},  # on the pointless GT: FP
        {"log": L1, "ts": 5, "x": 12.1, "score": 0.65},  # on the ANIMAL: FP at every LCA
        {"log": L1, "ts": 5, "x": 20.3, "score": 0.55},  # on the PEDESTRIAN: dropped at LCA 2
        {"log": L1, "ts": 5, "x": 20.2, "cat": "PEDESTRIAN", "score": float("nan")},
        {"log": L1, "ts": 5, "x": 12.0, "cat": "ANIMAL", "score": 0.3},
        {"log": L1, "ts": 2, "x": 5.0, "score": 0.5},  # equidistant to two GT: the first
        {"log": L1, "ts": 2, "x": 5.0, "score": 0.45},
        {"log": L2, "ts": 9, "x": -7.0, "score": 0.8},  # near the BUS: dropped at LCA 1 and 2
        {"log": L2, "ts": 9, "x": -3.5, "score": 0.4},
        {"log": L2, "ts": 9, "x": 2.5, "score": 0.35},  # near the BICYCLE: dropped at LCA 2 only
        {"log": L2, "ts": 9, "x": 40.0, "cat": "DOG", "score": 0.2},  # a class without GT
    ]
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": "edge cases", "tie": True}


def case_dense(rng: np.random.Generator) -> Case:
    """Random dense sweeps of one superclass per sweep: siblings within every threshold."""
    gts: Rows = []
    dts: Rows = []
    for s in range(6):
        log, ts = (LOG_A, LOG_B)[s % 2], 100 + 7 * s
        group = GROUPS[("VEHICLE", "VULNERABLE", "MOVABLE")[s % 3]]
        n = int(rng.integers(8, 30))
        xy = rng.uniform(-12, 12, (n, 2))
        for (x, y) in xy:
            cat = str(rng.choice(group[:4]))
            gts.append({"log": log, "ts": ts, "x": x, "y": y, "cat": cat,
                        "pts": int(rng.integers(0, 3)) * 5})
            for _ in range(int(rng.integers(0, 3))):
                dts.append({"log": log, "ts": ts, "x": x + rng.normal(0, 0.8),
                            "y": y + rng.normal(0, 0.8), "z": rng.normal(0, 0.3),
                            "cat": str(rng.choice(group[:4])),
                            "score": float(rng.random())})
        dts.append({"log": log, "ts": ts, "x": 0.0, "y": 0.0, "cat": group[0],
                    "score": float(rng.random())})
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": "dense random sweeps"}


def _raise_case(dts: Rows, gts: Rows, note: str) -> Case:
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": note, "raises": True}


def case_raise_gt_without_dts(rng: np.random.Generator) -> Case:
    """A sweep with GT and no detection (upstream: ValueError)."""
    return _raise_case([{"ts": 1, "x": 5.0, "score": 0.9}],
                       [{"ts": 1, "x": 5.0}, {"ts": 2, "x": 5.0}], "sweep with GT, no detections")


def case_raise_dts_without_gt(rng: np.random.Generator) -> Case:
    """A sweep with detections and no GT (upstream: ValueError)."""
    return _raise_case([{"ts": 1, "x": 5.0, "score": 0.9}, {"ts": 2, "x": 5.0, "score": 0.8}],
                       [{"ts": 1, "x": 5.0}], "sweep with detections, no GT")


def case_raise_no_dts(rng: np.random.Generator) -> Case:
    """No detection at all (upstream: IndexError)."""
    return _raise_case([], [{"ts": 1, "x": 5.0}], "no detections")


def case_raise_no_gts(rng: np.random.Generator) -> Case:
    """No GT at all (upstream: IndexError)."""
    return _raise_case([{"ts": 1, "x": 5.0, "score": 0.9}], [], "no GT")


def case_raise_dts_filtered(rng: np.random.Generator) -> Case:
    """Every detection beyond 50 m (upstream: IndexError)."""
    return _raise_case([{"ts": 1, "x": 60.0, "score": 0.9}], [{"ts": 1, "x": 5.0}],
                       "no detection within range")


def case_raise_gts_filtered(rng: np.random.Generator) -> Case:
    """Every GT without interior points (upstream: IndexError)."""
    return _raise_case([{"ts": 1, "x": 5.0, "score": 0.9}], [{"ts": 1, "x": 5.0, "pts": 0}],
                       "no GT with points")


def case_raise_empty(rng: np.random.Generator) -> Case:
    """Both tables empty (upstream: ValueError)."""
    return _raise_case([], [], "no input at all")


#: name -> (make, ROI filtering on)
CASES: dict[str, tuple[Callable[[np.random.Generator], Case], bool]] = {
    "fixture": (case_fixture, False),
    "fixture_roi": (case_fixture, True),
    "fixture_identity": (case_fixture_identity, False),
    "bug_a": (case_bug_a, False),
    "bug_a_steal": (case_bug_a_steal, False),
    "bug_b": (case_bug_b, False),
    "bug_c": (case_bug_c, False),
    "edges": (case_edges, False),
    "dense": (case_dense, False),
    "raise_gt_without_dts": (case_raise_gt_without_dts, False),
    "raise_dts_without_gt": (case_raise_dts_without_gt, False),
    "raise_no_dts": (case_raise_no_dts, False),
    "raise_no_gts": (case_raise_no_gts, False),
    "raise_dts_filtered": (case_raise_dts_filtered, False),
    "raise_gts_filtered": (case_raise_gts_filtered, False),
    "raise_empty": (case_raise_empty, False),
}


def _check_no_ties(dts: pa.Table, name: str) -> None:
    keys = list(zip(dts.column("category").to_pylist(), dts.column("score").to_pylist(),
                    strict=True))
    if len(set(keys)) != len(keys):
        raise SystemExit(f"case {name}: tied scores inside a category")


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--out", type=Path, default=HERE / "av2_hierarchy")
    ap.add_argument("--no-av2", action="store_true", help="write the inputs only")
    args = ap.parse_args()
    out: Path = args.out
    if out.exists():
        shutil.rmtree(out)
    seeds = {"fixture_roi": "fixture"}  # the ROI case has the same inputs as the fixture case
    names = list(CASES)
    for name, (make, roi) in CASES.items():
        rng = np.random.default_rng(2000 + names.index(seeds.get(name, name)))
        dts, gts, meta = make(rng)
        if not meta.get("tie"):
            _check_no_ties(dts, name)
        d = out / name
        d.mkdir(parents=True)
        case = {**meta, "roi": roi, "max_range_m": 50.0, "inputs": ".",
                "dataset_dir": str(Path("..", "..", "..", "fixtures", "av2", "val"))}
        if name in seeds:  # same inputs as another case: read from there (size)
            case["inputs"] = str(Path("..", seeds[name]))
        else:
            feather.write_feather(dts, d / "dts.feather", compression="zstd")
            feather.write_feather(gts, d / "gts.feather", compression="zstd")
        (d / "case.json").write_text(json.dumps(case, indent=1, sort_keys=True) + "\n")
    if not args.no_av2:
        if not VENV_PY.is_file():
            raise SystemExit("missing bench/.venv-av2-0.3.4: run bash bench/av2env.sh 0.3.4")
        subprocess.run([str(VENV_PY), str(HERE / "_run_av2_hierarchy.py"), str(out)],
                       check=True)


if __name__ == "__main__":
    sys.exit(main())
