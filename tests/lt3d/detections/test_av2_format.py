"""AV2 detection files: ``lt3d detections import av2`` and ``export --format av2``.

The dataset is the two real fixture logs ingested by ``lt3d ingest av2`` (tests/lt3d/io/
av2_world.py). The detections are **generated** here (simulated): each log's GT boxes (ego frame)
moved by seeded noise, with seeded scores and ego-frame velocities, rows shuffled. Expected global
boxes are computed by hand from the pose feather files (plain numpy).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.feather as feather
import pytest
from typer.testing import CliRunner

from lt3d.detections.cache import DetectionCache
from lt3d.detections.formats import read_av2
from lt3d.detections.stage import export_entry, import_detections
from lt3d.io.av2.ingest import ingest_av2
from lt3d.io.store import Store

from ..io.av2_world import FULL_LOG, META_LOG, make_root

BOX = ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz")


def rotmat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def hamilton(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], -1)


def generated(root: Path, *, velocity: bool = True, per_log: int = 400) -> pa.Table:
    """Simulated detections near the GT of both logs (module docstring)."""
    rng = np.random.default_rng(7)
    parts = []
    for lg in (FULL_LOG, META_LOG):
        a = feather.read_table(root / "val" / lg / "annotations.feather")
        a = a.take(pa.array(np.sort(rng.choice(a.num_rows, per_log, replace=False))))
        n = a.num_rows
        cols: dict[str, Any] = {c: a.column(c).to_numpy() + (
            rng.normal(0, 0.2, n) if c in ("tx_m", "ty_m", "tz_m") else 0.0) for c in BOX}
        q = np.column_stack([cols[c] for c in ("qw", "qx", "qy", "qz")])
        q[::5] *= -1.0  # both quaternion signs occur
        for k, c in enumerate(("qw", "qx", "qy", "qz")):
            cols[c] = q[:, k]
        if velocity:
            cols["vx"] = rng.normal(0, 3, n)
            cols["vy"] = rng.normal(0, 3, n)
        cols["score"] = rng.uniform(0.05, 1.0, n)
        cols["log_id"] = pa.array([lg] * n)
        cols["timestamp_ns"] = a.column("timestamp_ns")
        cols["category"] = a.column("category")
        parts.append(pa.table(cols))
    t = pa.concat_tables(parts)
    return t.take(pa.array(rng.permutation(t.num_rows)))


@pytest.fixture(scope="module")
def av2ds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("av2dets")
    root = make_root(tmp)
    store = Store(tmp / "store")
    ingest_av2(root, "val", store)
    path = tmp / "dts.feather"
    feather.write_feather(generated(root), path)
    return {"tmp": tmp, "root": root, "store": store, "ds": store.open_dataset("av2-val"),
            "file": path}


def _sorted(t: pa.Table) -> pa.Table:
    return t.take(pc.sort_indices(t, [("log_id", "ascending"), ("timestamp_ns", "ascending"),
                                      ("score", "ascending")]))


def test_import_to_the_global_frame(av2ds: dict[str, Any]) -> None:
    src = feather.read_table(av2ds["file"])
    dets = read_av2(av2ds["file"], av2ds["ds"], "val")
    assert len(dets) == src.num_rows and dets.taxonomy == "av2-lt3d"
    logs = src.column("log_id").to_pylist()
    ts = src.column("timestamp_ns").to_numpy()
    assert dets.sample_token.to_pylist() == [f"{lg}:{t}" for lg, t in zip(logs, ts.tolist(),
                                                                          strict=True)]
    assert dets.scene_token.to_pylist() == logs
    assert dets.class_name.to_pylist() == src.column("category").to_pylist()
    for lg in (FULL_LOG, META_LOG):
        rows = np.flatnonzero(np.asarray(logs) == lg)
        poses = feather.read_table(av2ds["root"] / "val" / lg / "city_SE3_egovehicle.feather")
        pts = poses.column("timestamp_ns").to_numpy()
        at = np.array([int(np.flatnonzero(pts == t)[0]) for t in ts[rows]])
        q_p = np.column_stack([poses.column(c).to_numpy()[at] for c in ("qw", "qx", "qy", "qz")])
        t_p = np.column_stack([poses.column(c).to_numpy()[at] for c in ("tx_m", "ty_m", "tz_m")])
        r = rotmat(q_p)
        c = np.column_stack([src.column(k).to_numpy()[rows] for k in ("tx_m", "ty_m", "tz_m")])
        got = np.column_stack([dets.tx_m, dets.ty_m, dets.tz_m])[rows]
        assert np.abs(got - (np.einsum("nij,nj->ni", r, c) + t_p)).max() < 1e-9
        q = np.column_stack([src.column(k).to_numpy()[rows] for k in ("qw", "qx", "qy", "qz")])
        got_q = np.column_stack([dets.qw, dets.qx, dets.qy, dets.qz])[rows]
        assert np.abs(got_q - hamilton(q_p, q)).max() < 1e-12
        v = np.column_stack([src.column(k).to_numpy()[rows] for k in ("vx", "vy")])
        got_v = np.column_stack([dets.vx_m_per_s, dets.vy_m_per_s])[rows]
        assert np.abs(got_v - np.einsum("nij,nj->ni", r[:, :2, :2], v)).max() < 1e-12
    # detection_index: position among the sweep's rows, in file order
    tok = dets.sample_token.to_pylist()
    first = tok[0]
    same = [i for i, x in enumerate(tok) if x == first]
    assert dets.detection_index[same].tolist() == list(range(len(same)))


def test_round_trip(av2ds: dict[str, Any], tmp_path: Path) -> None:
    cache = DetectionCache(av2ds["store"])
    entry = import_detections(cache, "av2", av2ds["file"], av2ds["ds"], "val", "sim",
                              taxonomy="av2-lt3d")
    out = tmp_path / "out.feather"
    res = export_entry(cache, entry.key, "av2", out)
    assert res.rows == entry.rows == feather.read_table(av2ds["file"]).num_rows
    src = _sorted(feather.read_table(av2ds["file"]))
    back = feather.read_table(out)
    assert back.column_names == src.column_names
    back = _sorted(back)
    for c in ("log_id", "timestamp_ns", "category", "score", "length_m", "width_m", "height_m"):
        assert back.column(c).equals(src.column(c)), c
    for c in ("tx_m", "ty_m", "tz_m", "vx", "vy"):
        assert np.abs(back.column(c).to_numpy() - src.column(c).to_numpy()).max() < 1e-9, c
    q0 = np.column_stack([src.column(c).to_numpy() for c in ("qw", "qx", "qy", "qz")])
    q1 = np.column_stack([back.column(c).to_numpy() for c in ("qw", "qx", "qy", "qz")])

    def canon(q: np.ndarray) -> np.ndarray:
        return q * np.where(q[:, :1] < 0, -1.0, 1.0)

    assert np.abs(canon(q0) - canon(q1)).max() < 1e-12
    again = tmp_path / "again.feather"
    export_entry(cache, entry.key, "av2", again)
    assert again.read_bytes() == out.read_bytes()
    # rows come by sample (log, time), then file order within the sweep
    keys = list(zip(feather.read_table(out).column("log_id").to_pylist(),
                    feather.read_table(out).column("timestamp_ns").to_pylist(), strict=True))
    assert keys == sorted(keys)


def test_cli_round_trip_without_velocity(av2ds: dict[str, Any], tmp_path: Path) -> None:
    from lt3d.cli import app

    path = tmp_path / "novel.feather"
    feather.write_feather(generated(av2ds["root"], velocity=False, per_log=50), path)
    runner = CliRunner()
    store = str(av2ds["store"].root)
    key_file = tmp_path / "key"
    res = runner.invoke(app, ["detections", "import", "av2", str(path), "--dataset", "av2-val",
                              "--split", "val", "--name", "novel", "--store", store,
                              "--key-out", str(key_file)])
    assert res.exit_code == 0, res.output
    key = key_file.read_text().strip()
    dets = DetectionCache(av2ds["store"]).detections(key)
    assert dets.taxonomy == "av2-lt3d" and np.isnan(dets.vx_m_per_s).all()
    out = tmp_path / "back.feather"
    res = runner.invoke(app, ["detections", "export", key, "--format", "av2", "--out", str(out),
                              "--store", store])
    assert res.exit_code == 0, res.output
    back = _sorted(feather.read_table(out))
    src = _sorted(feather.read_table(path))
    assert back.column_names == src.column_names  # no vx / vy: none was given
    assert np.abs(back.column("tx_m").to_numpy() - src.column("tx_m").to_numpy()).max() < 1e-9


#: The cases run as a subprocess (``python -m lt3d``); the others through typer's runner, in
#: process (the same command, faster).
SUBPROCESS = ("not-a-sweep", "other-split")


def _cli(args: list[str], case: str) -> tuple[int, str]:
    if case in SUBPROCESS:
        env = {**os.environ, "COLUMNS": "200"}
        proc = subprocess.run([sys.executable, "-m", "lt3d", *args], capture_output=True,
                              text=True, env=env, timeout=120)
        return proc.returncode, proc.stderr + proc.stdout
    from lt3d.cli import app

    res = CliRunner().invoke(app, args)
    return res.exit_code, res.output


@pytest.mark.parametrize(
    ("case", "expect"),
    [
        ("not-a-sweep", ["no sample of it", "field 'timestamp_ns'"]),
        ("other-split", ["expected a sweep of split 'train'", "record row 0 (log_id",
                         "field 'timestamp_ns'"]),
        ("unknown-class", ["record row 2", "field 'category'", "'OTHER'"]),
        ("dropped-class", ["record row 2", "field 'category'", "'ANIMAL'", "av2-lt3d"]),
        ("nan", ["record row 5", "field 'tx_m'", "finite"]),
        ("missing-score", ["missing ['score']", "field 'score'"]),
    ],
)
def test_bad_files_exit_2(av2ds: dict[str, Any], tmp_path: Path, case: str,
                          expect: list[str]) -> None:
    t = generated(av2ds["root"], per_log=10)
    split = "val"
    if case == "not-a-sweep":
        ts = t.column("timestamp_ns").to_numpy().copy()
        ts[3] += 1
        t = t.set_column(t.schema.get_field_index("timestamp_ns"), "timestamp_ns", pa.array(ts))
        expect = [*expect, f"record row 3 (log_id {t.column('log_id')[3].as_py()}, "
                           f"timestamp_ns {int(ts[3])})"]
    elif case == "other-split":
        split = "train"
    elif case in ("unknown-class", "dropped-class"):
        cat = t.column("category").to_pylist()
        cat[2] = "OTHER" if case == "unknown-class" else "ANIMAL"
        t = t.set_column(t.schema.get_field_index("category"), "category", pa.array(cat))
    elif case == "nan":
        v = t.column("tx_m").to_numpy().copy()
        v[5] = np.nan
        t = t.set_column(t.schema.get_field_index("tx_m"), "tx_m", pa.array(v))
    else:
        t = t.drop_columns(["score"])
    path = tmp_path / f"{case}.feather"
    feather.write_feather(t, path)
    before = {e.key for e in DetectionCache(av2ds["store"]).entries()}
    code, out = _cli(["detections", "import", "av2", str(path), "--dataset", "av2-val",
                      "--split", split, "--name", case, "--store", str(av2ds["store"].root)], case)
    assert code == 2, out
    text = " ".join(out.split())
    assert "Traceback" not in text and str(path) in text
    for e in expect:
        assert e in text, text
    assert {e.key for e in DetectionCache(av2ds["store"]).entries()} == before
