"""Generate the AV2 golden cases: inputs here, outputs by av2 0.3.6 itself (its own venv).

    bash bench/av2env.sh 0.3.6                     # once: bench/.venv-av2-0.3.6
    .venv/bin/python tests/golden/gen_av2_golden.py  # rewrites tests/golden/av2/

Writes ``tests/golden/av2/<case>/{case.json, dts.feather, gts.feather}`` (deterministic: numpy
``Generator`` seeded per case), then runs ``_run_av2.py`` with bench/.venv-av2-0.3.6's Python,
which evaluates each case with ROI filtering off and on and adds ``<variant>_metrics.json``,
``<variant>_dts.feather`` and ``<variant>_gts.feather`` for ``noroi`` and ``roi`` (see there). The
fixture logs are ``tests/fixtures/av2/val/<log_id>/`` (annotations, poses, map JSON); the ROI
variants use that folder as av2's ``dataset_dir``. See tests/golden/README.md for the cases.
"""

from __future__ import annotations

import argparse
import json
import math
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
VENV_PY = REPO / "bench" / ".venv-av2-0.3.6" / "bin" / "python"
LOG_A = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
LOG_B = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
GEOM = ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz")
CATEGORIES = (
    "ARTICULATED_BUS", "BICYCLE", "BICYCLIST", "BOLLARD", "BOX_TRUCK", "BUS",
    "CONSTRUCTION_BARREL", "CONSTRUCTION_CONE", "DOG", "LARGE_VEHICLE", "MESSAGE_BOARD_TRAILER",
    "MOBILE_PEDESTRIAN_CROSSING_SIGN", "MOTORCYCLE", "MOTORCYCLIST", "PEDESTRIAN",
    "REGULAR_VEHICLE", "SCHOOL_BUS", "SIGN", "STOP_SIGN", "STROLLER", "TRUCK", "TRUCK_CAB",
    "VEHICULAR_TRAILER", "WHEELCHAIR", "WHEELED_DEVICE", "WHEELED_RIDER",
)
#: Every k-th annotated sweep of each fixture log goes into the fixture case (size).
SWEEP_STRIDE = 8


def _quat_yaw(yaw: np.ndarray) -> np.ndarray:
    """(N, 4) scalar-first quaternions of rotations about z."""
    return np.column_stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw),
                            np.sin(yaw / 2)])


def _yaw_of(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q.T
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _boxes(rows: list[dict[str, object]], kind: str) -> pa.Table:
    """A box table from dicts with keys x, y, z, l, w, h, yaw (or q), log, ts, cat, score/pts."""
    cols: dict[str, list[object]] = {c: [] for c in GEOM}
    extra = "score" if kind == "dts" else "num_interior_pts"
    for c in (extra, "log_id", "timestamp_ns", "category"):
        cols[c] = []
    for r in rows:
        q = r.get("q")
        if q is None:
            q = _quat_yaw(np.array([float(r.get("yaw", 0.0))]))[0]
        vals = [r["x"], r.get("y", 0.0), r.get("z", 0.0), r.get("l", 4.0), r.get("w", 2.0),
                r.get("h", 1.5), *q]
        for c, v in zip(GEOM, vals, strict=True):
            cols[c].append(float(v))  # type: ignore[arg-type]
        cols[extra].append(r.get("score", 0.5) if kind == "dts" else int(r.get("pts", 10)))  # type: ignore[call-overload]
        cols["log_id"].append(r.get("log", LOG_A))
        cols["timestamp_ns"].append(int(r["ts"]))  # type: ignore[call-overload]
        cols["category"].append(r.get("cat", "REGULAR_VEHICLE"))
    types = {c: pa.float64() for c in GEOM}
    types.update({"score": pa.float64(), "num_interior_pts": pa.int64(), "log_id": pa.string(),
                  "timestamp_ns": pa.int64(), "category": pa.string()})
    return pa.table({c: pa.array(v, types[c]) for c, v in cols.items()})


def _annotations(log: str) -> pa.Table:
    t = feather.read_table(FIXTURES / log / "annotations.feather")
    return t.append_column("log_id", pa.array([log] * t.num_rows, pa.string()))


def _sweeps(log: str) -> np.ndarray:
    return np.unique(feather.read_table(FIXTURES / log / "annotations.feather")
                     .column("timestamp_ns").to_numpy())


def case_fixture(rng: np.random.Generator) -> tuple[pa.Table, pa.Table, dict[str, object]]:
    """Both fixture logs (every SWEEP_STRIDE-th sweep) with generated detections."""
    gts = []
    for log in (LOG_A, LOG_B):
        t = _annotations(log)
        keep = _sweeps(log)[::SWEEP_STRIDE]
        gts.append(t.filter(pc.is_in(t.column("timestamp_ns"), pa.array(keep))))
    gt = pa.concat_tables(gts)
    cols = ["log_id", "timestamp_ns", "category", *GEOM, "num_interior_pts", "track_uuid"]
    gt = gt.select(cols)
    g = {c: gt.column(c).to_numpy() for c in GEOM}
    n = gt.num_rows
    cat = np.array(gt.column("category").to_pylist(), dtype=object)
    log = np.array(gt.column("log_id").to_pylist(), dtype=object)
    ts = gt.column("timestamp_ns").to_numpy()
    hit = rng.random(n) < 0.85
    sigma = rng.choice([0.05, 0.2, 0.5, 1.0, 2.5], size=n)
    dx = rng.normal(0, 1, (n, 3)) * sigma[:, None] * np.array([1.0, 1.0, 0.3])
    scale = np.exp(rng.normal(0, 0.12, (n, 3)))
    yaw = _yaw_of(np.column_stack([g[c] for c in ("qw", "qx", "qy", "qz")]))
    yaw_d = yaw + rng.normal(0, 0.25, n) + np.where(rng.random(n) < 0.05, math.pi, 0.0)
    dcat = cat.copy()
    swap = rng.random(n) < 0.04
    dcat[swap] = rng.choice(CATEGORIES, size=int(swap.sum()))
    base = 1 / (1 + np.exp(-(2.5 - 1.5 * sigma + rng.normal(0, 0.8, n))))
    rows: list[dict[str, object]] = []
    for i in np.flatnonzero(hit):
        rows.append({"x": g["tx_m"][i] + dx[i, 0], "y": g["ty_m"][i] + dx[i, 1],
                     "z": g["tz_m"][i] + dx[i, 2], "l": g["length_m"][i] * scale[i, 0],
                     "w": g["width_m"][i] * scale[i, 1], "h": g["height_m"][i] * scale[i, 2],
                     "yaw": yaw_d[i], "log": log[i], "ts": ts[i], "cat": dcat[i],
                     "score": base[i]})
    dup = np.flatnonzero(hit & (rng.random(n) < 0.08))  # duplicates: no second chance
    for i in dup:
        rows.append({"x": g["tx_m"][i] + rng.normal(0, 0.3), "y": g["ty_m"][i] + rng.normal(0, 0.3),
                     "z": g["tz_m"][i], "l": g["length_m"][i], "w": g["width_m"][i],
                     "h": g["height_m"][i], "yaw": yaw[i], "log": log[i], "ts": ts[i],
                     "cat": cat[i], "score": base[i] * rng.uniform(0.3, 0.9)})
    sweeps = sorted({(str(a), int(b)) for a, b in zip(log, ts, strict=True)})
    for lg, t in sweeps:  # false positives, some beyond 150 m
        k = int(rng.integers(5, 25))
        r = rng.uniform(2, 175, k)
        a = rng.uniform(-math.pi, math.pi, k)
        for j in range(k):
            rows.append({"x": r[j] * math.cos(a[j]), "y": r[j] * math.sin(a[j]),
                         "z": rng.normal(0, 1), "l": rng.uniform(0.3, 8), "w": rng.uniform(0.3, 3),
                         "h": rng.uniform(0.5, 3), "yaw": rng.uniform(-math.pi, math.pi),
                         "log": lg, "ts": t, "cat": str(rng.choice(CATEGORIES)),
                         "score": rng.uniform(0.01, 0.7)})
    order = rng.permutation(len(rows))
    dts = _boxes([rows[i] for i in order], "dts")
    return dts, gt, {"note": "fixture logs, every 8th sweep; perturbed GT, duplicates, FPs"}


def _ts(log: str, k: int) -> int:
    return int(_sweeps(log)[k])


def case_first_picker(rng: np.random.Generator) -> tuple[pa.Table, pa.Table, dict[str, object]]:
    """GT at x = 10, 11; detections at 10.4 (0.9) and 10.45 (0.8): the second is an FP."""
    t0, t1 = _ts(LOG_A, 0), _ts(LOG_A, 1)
    gts = [{"x": 10.0, "ts": t0}, {"x": 11.0, "ts": t0},
           {"x": 5.0, "y": 3.0, "ts": t1}, {"x": 5.0, "y": 7.0, "ts": t1}]
    dts = [{"x": 10.4, "ts": t0, "score": 0.9}, {"x": 10.45, "ts": t0, "score": 0.8},
           # exactly 2.0 m away: not a TP at 2 m (strict), a TP at 4 m
           {"x": 5.0, "y": 5.0, "ts": t1, "score": 0.7},
           {"x": 5.0, "y": 5.1, "ts": t1, "score": 0.6}]
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": "first picker, no second chance"}


def _roi_positions(log: str, ts: int, want_inside: bool, n: int, rng: np.random.Generator,
                   rmax: float = 60.0) -> list[tuple[float, float]]:
    """Ego-frame (x, y) points whose 4 x 2 m box is (not) in the ROI (by lt3d's ROI)."""
    from lt3d.metrics.av2.roi import Av2Roi

    roi = Av2Roi.from_dataset_dir(FIXTURES, [log])
    out: list[tuple[float, float]] = []
    while len(out) < n:
        cand = rng.uniform(-rmax, rmax, (400, 2))
        geom = np.zeros((400, 10))
        geom[:, :2] = cand
        geom[:, 3:6] = (0.3, 0.3, 1.0)
        geom[:, 6] = 1.0
        m = roi.mask(pa.array([log] * 400), np.full(400, ts, np.int64), geom, "gen")
        for (x, y), ok in zip(cand, m, strict=True):
            if ok == want_inside and len(out) < n and math.hypot(x, y) > 3:
                out.append((float(x), float(y)))
    return out


def case_cap_roi(rng: np.random.Generator) -> tuple[pa.Table, pa.Table, dict[str, object]]:
    """130 in-range BOLLARD detections in one sweep; the 40 best outside the ROI use up the cap."""
    t0 = _ts(LOG_A, 3)
    inside = _roi_positions(LOG_A, t0, True, 90, rng)
    outside = _roi_positions(LOG_A, t0, False, 40, rng, rmax=140.0)
    gts = [{"x": x, "y": y, "l": 0.3, "w": 0.3, "h": 1.0, "ts": t0, "cat": "BOLLARD"}
           for x, y in inside]
    scores = rng.permutation(np.linspace(0.5, 0.99, 40))
    dts = [{"x": x, "y": y, "l": 0.3, "w": 0.3, "h": 1.0, "ts": t0, "cat": "BOLLARD",
            "score": float(s)} for (x, y), s in zip(outside, scores, strict=True)]
    scores = rng.permutation(np.linspace(0.01, 0.49, 90))
    dts += [{"x": x + rng.normal(0, 0.2), "y": y + rng.normal(0, 0.2), "l": 0.3, "w": 0.3,
             "h": 1.0, "ts": t0, "cat": "BOLLARD", "score": float(s)}
            for (x, y), s in zip(inside, scores, strict=True)]
    order = rng.permutation(len(dts))
    return (_boxes([dts[i] for i in order], "dts"), _boxes(gts, "gts"),
            {"note": "cap of 100 used up by boxes outside the ROI"})


def case_yaw_pi(rng: np.random.Generator) -> tuple[pa.Table, pa.Table, dict[str, object]]:
    """Equal headings at the wrap (AOE pi), near it (2e-6), and ordinary yaw errors."""
    t0 = _ts(LOG_A, 5)
    pi = math.pi
    pairs = [("PEDESTRIAN", pi, -pi), ("BICYCLE", pi - 1e-6, -pi + 1e-6),
             ("BUS", 3.0, -3.0), ("TRUCK", 0.1, -0.2), ("STROLLER", -pi, pi),
             ("SIGN", pi / 2, -pi / 2)]
    gts, dts = [], []
    for k, (cat, yg, yd) in enumerate(pairs):
        y = 4.0 * k - 10
        gts.append({"x": 8.0, "y": y, "ts": t0, "cat": cat, "yaw": yg})
        dts.append({"x": 8.1, "y": y, "ts": t0, "cat": cat, "yaw": yd, "score": 0.9 - 0.1 * k})
    # exact quaternions of yaw +-pi (w = 0)
    gts.append({"x": 20.0, "ts": t0, "cat": "DOG", "q": (0.0, 0.0, 0.0, 1.0)})
    dts.append({"x": 20.0, "ts": t0, "cat": "DOG", "q": (0.0, 0.0, 0.0, -1.0), "score": 0.5})
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": "yaw near +-pi"}


def case_no_gt_class(rng: np.random.Generator) -> tuple[pa.Table, pa.Table, dict[str, object]]:
    """DOG detections without DOG GT; STROLLER GT without detections; a non-unit quaternion."""
    t0, t1 = _ts(LOG_A, 7), _ts(LOG_A, 8)
    gts = [{"x": 6.0, "ts": t0}, {"x": 6.0, "y": 4.0, "ts": t1, "cat": "STROLLER", "l": 1.0,
                                  "w": 0.6, "h": 1.0}]
    dts = [{"x": 6.2, "ts": t0, "score": 0.8, "q": (2.0, 0.0, 0.0, 0.2)},
           {"x": 3.0, "ts": t0, "cat": "DOG", "score": 0.7},
           {"x": 9.0, "ts": t1, "cat": "DOG", "score": 0.6}]
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": "class without GT"}


def case_range(rng: np.random.Generator) -> tuple[pa.Table, pa.Table, dict[str, object]]:
    """Boxes beyond 150 m, exactly at 150 m (excluded), just inside, and 3D norm over 150."""
    t0 = _ts(LOG_A, 10)
    spots = [(150.0, 0.0, 0.0), (149.99, 0.0, 0.0), (200.0, 0.0, 0.0), (0.0, -150.0, 0.0),
             (149.0, 0.0, 17.3), (90.0, 120.0, 0.0), (49.99, 0.0, 0.0), (50.0, 0.0, 0.0),
             (0.0, 30.0, 40.0)]
    gts, dts = [], []
    for k, (x, y, z) in enumerate(spots):
        gts.append({"x": x, "y": y, "z": z, "ts": t0})
        dts.append({"x": x - 0.3 if x > 0 else x + 0.3, "y": y, "z": z, "ts": t0,
                    "score": 0.95 - 0.05 * k})
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": "range filter, 3D, strict"}


def case_range_50(rng: np.random.Generator) -> tuple[pa.Table, pa.Table, dict[str, object]]:
    """The range case under max_range_m = 50 (the LT3D configuration)."""
    dts, gts, _ = case_range(rng)
    return dts, gts, {"note": "range filter at 50 m", "cfg": {"max_range_m": 50.0}}


def case_gt_no_points(rng: np.random.Generator) -> tuple[pa.Table, pa.Table, dict[str, object]]:
    """A GT without interior points (not evaluated) next to one with points."""
    t0 = _ts(LOG_A, 12)
    gts = [{"x": 7.0, "ts": t0, "pts": 0}, {"x": 7.0, "y": 3.0, "ts": t0, "pts": 3},
           {"x": 15.0, "ts": t0, "pts": 0, "cat": "BUS"}]
    dts = [{"x": 7.0, "ts": t0, "score": 0.9}, {"x": 7.0, "y": 3.2, "ts": t0, "score": 0.4},
           {"x": 15.0, "ts": t0, "score": 0.8, "cat": "BUS"}]
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": "GT with num_interior_pts 0"}


def case_outside_roi(rng: np.random.Generator) -> tuple[pa.Table, pa.Table, dict[str, object]]:
    """GT and detections inside and outside the ROI, two sweeps of each log."""
    gts, dts = [], []
    for log in (LOG_A, LOG_B):
        for k in (20, 60):
            t = _ts(log, k)
            for want in (True, False):
                for x, y in _roi_positions(log, t, want, 4, rng, rmax=90.0):
                    gts.append({"x": x, "y": y, "ts": t, "log": log, "cat": "PEDESTRIAN",
                                "l": 0.8, "w": 0.8, "h": 1.8})
                    dts.append({"x": x + rng.normal(0, 0.3), "y": y + rng.normal(0, 0.3),
                                "ts": t, "log": log, "cat": "PEDESTRIAN", "l": 0.8, "w": 0.8,
                                "h": 1.8, "score": float(rng.uniform(0.1, 0.9))})
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": "inside / outside the ROI"}


def case_zero_size(rng: np.random.Generator) -> tuple[pa.Table, pa.Table, dict[str, object]]:
    """A zero-size GT matched by a zero-size detection: ASE NaN, CDS NaN, skipped by the average."""
    t0 = _ts(LOG_A, 14)
    gts = [{"x": 5.0, "ts": t0, "cat": "SIGN", "l": 0.0, "w": 0.0, "h": 0.0},
           {"x": 9.0, "ts": t0}]
    dts = [{"x": 5.1, "ts": t0, "cat": "SIGN", "l": 0.0, "w": 0.0, "h": 0.0, "score": 0.9},
           {"x": 9.2, "ts": t0, "score": 0.8}]
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": "zero-size boxes"}


def case_multi_sweep(rng: np.random.Generator) -> tuple[pa.Table, pa.Table, dict[str, object]]:
    """Several sweeps and classes; equal scores only across different sweeps (stable in av2)."""
    gts, dts = [], []
    cats = ("REGULAR_VEHICLE", "PEDESTRIAN", "BOLLARD", "TRUCK")
    for k in range(6):
        t = _ts(LOG_B, 2 * k)
        for c in cats:
            for j in range(int(rng.integers(0, 5))):
                x, y = rng.uniform(-40, 40, 2)
                yaw = rng.uniform(-math.pi, math.pi)
                gts.append({"x": x, "y": y, "ts": t, "log": LOG_B, "cat": c, "yaw": yaw})
                if rng.random() < 0.8:
                    e = rng.choice([0.1, 0.4, 0.8, 1.5, 3.0])
                    dts.append({"x": x + rng.normal(0, e), "y": y + rng.normal(0, e), "ts": t,
                                "log": LOG_B, "cat": c, "yaw": yaw + rng.normal(0, 0.4),
                                "l": 4 * rng.uniform(0.8, 1.2),
                                "score": round(float(rng.uniform(0, 1)), 1) + 0.01 * j})
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": "ties across sweeps only"}


def case_tie_in_group(rng: np.random.Generator) -> tuple[pa.Table, pa.Table, dict[str, object]]:
    """DOCUMENTS the tie rule: two equal-score detections of one sweep pick the same GT.

    lt3d takes the first in row order (the one 0.1 m away: a TP at 0.5 m); av2's numpy argsort
    decides in av2. The test compares with av2's output only if av2 made the same choice, and
    always checks lt3d's rule.
    """
    t0 = _ts(LOG_A, 16)
    gts = [{"x": 10.0, "ts": t0}]
    dts = [{"x": 10.1, "ts": t0, "score": 0.5}, {"x": 10.9, "ts": t0, "score": 0.5}]
    return (_boxes(dts, "dts"), _boxes(gts, "gts"),
            {"note": "tied scores inside one sweep and category", "tie": True})


def case_unknown_log(rng: np.random.Generator) -> tuple[pa.Table, pa.Table, dict[str, object]]:
    """A detection of a log without GT: an FP with ROI off; av2 raises KeyError with ROI on."""
    t0 = _ts(LOG_A, 18)
    gts = [{"x": 10.0, "ts": t0}]
    dts = [{"x": 10.1, "ts": t0, "score": 0.6},
           {"x": 10.1, "ts": t0, "score": 0.9, "log": "00000000-0000-0000-0000-000000000000"}]
    return _boxes(dts, "dts"), _boxes(gts, "gts"), {"note": "detection of an unknown log"}


CASES: dict[str, Callable[[np.random.Generator],
                          tuple[pa.Table, pa.Table, dict[str, object]]]] = {
    "fixture": case_fixture, "first_picker": case_first_picker, "cap_roi": case_cap_roi,
    "yaw_pi": case_yaw_pi, "no_gt_class": case_no_gt_class, "range": case_range,
    "range_50": case_range_50, "gt_no_points": case_gt_no_points,
    "outside_roi": case_outside_roi, "zero_size": case_zero_size,
    "multi_sweep": case_multi_sweep, "tie_in_group": case_tie_in_group,
    "unknown_log": case_unknown_log,
}


def _check_no_ties(dts: pa.Table, name: str) -> None:
    keys = list(zip(dts.column("log_id").to_pylist(), dts.column("timestamp_ns").to_pylist(),
                    dts.column("category").to_pylist(), dts.column("score").to_pylist(),
                    strict=True))
    if len(set(keys)) != len(keys):
        raise SystemExit(f"case {name}: tied scores inside a (sweep, category)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=HERE / "av2")
    ap.add_argument("--no-av2", action="store_true", help="write the inputs only")
    args = ap.parse_args()
    out: Path = args.out
    if out.exists():
        shutil.rmtree(out)
    for k, (name, make) in enumerate(CASES.items()):
        rng = np.random.default_rng(1000 + k)
        dts, gts, meta = make(rng)
        if not meta.get("tie"):
            _check_no_ties(dts, name)
        d = out / name
        d.mkdir(parents=True)
        feather.write_feather(dts, d / "dts.feather", compression="zstd")
        feather.write_feather(gts, d / "gts.feather", compression="zstd")
        case = {**meta, "dataset_dir": str(Path("..", "..", "..", "fixtures", "av2", "val"))}
        (d / "case.json").write_text(json.dumps(case, indent=1, sort_keys=True) + "\n")
    if not args.no_av2:
        if not VENV_PY.is_file():
            raise SystemExit("missing bench/.venv-av2-0.3.6: run bash bench/av2env.sh 0.3.6")
        subprocess.run([str(VENV_PY), str(HERE / "_run_av2.py"), str(out), str(FIXTURES)],
                       check=True)


if __name__ == "__main__":
    sys.exit(main())
