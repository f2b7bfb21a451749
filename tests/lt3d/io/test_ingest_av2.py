"""``lt3d ingest av2`` on the two real fixture logs (plus stand-in camera files, av2_world.py).

Expected values are computed here from the feather files with plain pyarrow and numpy (the
rotation matrix of a quaternion, the Hamilton product, slerp written out), never by calling the
ingestion's own helpers.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.feather as feather
import pyarrow.parquet as pq
import pytest

from lt3d.io.av2.ingest import (
    CAMERA_TOLERANCE_NS,
    ingest_av2,
    parse_sample_token,
    parse_sample_tokens,
    sample_token,
    sample_tokens,
)
from lt3d.io.store import Store
from lt3d.io.summary import summarize

from .av2_world import FULL_LOG, INTERP_SWEEP, META_LOG, camera_frames, make_root, sweep_times

LOGS = (FULL_LOG, META_LOG)


def rotmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of unit quaternions (w, x, y, z), the textbook formula."""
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


def cols(t: pa.Table, names: str) -> np.ndarray:
    return np.column_stack([t.column(c).to_numpy() for c in names.split()])


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("av2")
    root = make_root(tmp)
    store = Store(tmp / "store")
    res = ingest_av2(root, "val", store)
    ds = store.open_dataset("av2-val")
    return {"root": root, "store": store, "res": res, "ds": ds, "tmp": tmp}


def src(world: dict, log_id: str, name: str) -> pa.Table:
    return feather.read_table(world["root"] / "val" / log_id / name)


def test_sample_token_rule() -> None:
    assert sample_token(FULL_LOG, 315966253660357000) == f"{FULL_LOG}:315966253660357000"
    assert parse_sample_token(f"{FULL_LOG}:315966253660357000") == (FULL_LOG, 315966253660357000)
    col = sample_tokens(pa.array([FULL_LOG, META_LOG]), np.array([1, 22], dtype=np.int64))
    assert col.to_pylist() == [f"{FULL_LOG}:1", f"{META_LOG}:22"]
    logs, ts = parse_sample_tokens(col)
    assert logs.to_pylist() == [FULL_LOG, META_LOG] and ts.tolist() == [1, 22]
    for bad in ("no-colon", f"{FULL_LOG}:12x", ":5", "a:b:5"):
        with pytest.raises(Exception, match="expected an AV2 sample token"):
            parse_sample_token(bad)


def test_row_counts_match_the_feather_files(world: dict) -> None:
    ds = world["ds"]
    samples, ann = ds.read("samples"), ds.read("annotations")
    n_sweeps = [len(sweep_times(world["root"] / "val" / lg)) for lg in LOGS]
    n_boxes = [src(world, lg, "annotations.feather").num_rows for lg in LOGS]
    assert ds.read("scenes").column("scene_token").to_pylist() == list(LOGS)
    assert samples.num_rows == sum(n_sweeps) == 312
    assert ann.num_rows == sum(n_boxes) == 23442
    assert ds.read("sweeps").num_rows == 0
    sensors = ds.read("sensors")
    frames = camera_frames(world["root"] / "val" / FULL_LOG)
    # one LiDAR row per sample; ring camera rows where a frame is within 100 ms
    assert pc.sum(pc.equal(sensors.column("channel"), "LIDAR_TOP")).as_py() == 312
    sweeps = sweep_times(world["root"] / "val" / FULL_LOG)
    for cam, stamps in frames.items():
        st = np.asarray(stamps)
        near = (np.abs(sweeps[:, None] - st[None, :]).min(axis=1) <= CAMERA_TOLERANCE_NS).sum()
        assert pc.sum(pc.equal(sensors.column("channel"), cam)).as_py() == near
    assert world["res"].counts == {"scenes": 2, "samples": 312, "sensors": sensors.num_rows,
                                   "sweeps": 0, "annotations": 23442}
    scenes = ds.read("scenes").to_pylist()
    assert [s["nbr_samples"] for s in scenes] == n_sweeps
    assert [s["location"] for s in scenes] == ["PIT", "PIT"]
    assert all(s["splits"] == ["val"] and s["split"] == "val" for s in scenes)


def test_samples_tokens_and_poses(world: dict) -> None:
    samples = world["ds"].read("samples")
    for lg in LOGS:
        part = samples.filter(pc.equal(samples.column("scene_token"), lg))
        sweeps = sweep_times(world["root"] / "val" / lg)
        assert part.column("sample_token").to_pylist() == [f"{lg}:{t}" for t in sweeps]
        assert part.column("sample_index").to_pylist() == list(range(len(sweeps)))
        assert part.column("timestamp_us").to_pylist() == [(t + 500) // 1000 for t in sweeps]
        poses = src(world, lg, "city_SE3_egovehicle.feather")
        pts = poses.column("timestamp_ns").to_numpy()
        rows = [int(np.flatnonzero(pts == t)[0]) for t in sweeps]  # the exact pose rows
        want = cols(poses, "tx_m ty_m tz_m qw qx qy qz")[rows]
        got = cols(part, "ego_tx_m ego_ty_m ego_tz_m ego_qw ego_qx ego_qy ego_qz")
        assert np.array_equal(got, want)
        assert part.column("prev").to_pylist() == [None, *part.column("sample_token")
                                                   .to_pylist()[:-1]]


def test_annotations_in_the_city_frame(world: dict) -> None:
    ann = world["ds"].read("annotations")
    offset = 0
    for lg in LOGS:
        a = src(world, lg, "annotations.feather")
        n = a.num_rows
        part = ann.slice(offset, n)
        assert part.column("table_index").to_pylist() == list(range(offset, offset + n))
        offset += n
        poses = src(world, lg, "city_SE3_egovehicle.feather")
        pts = poses.column("timestamp_ns").to_numpy()
        ts = a.column("timestamp_ns").to_numpy()
        order = np.argsort(pts)
        row = order[np.searchsorted(pts[order], ts)]
        assert np.array_equal(pts[row], ts)
        q_p = cols(poses, "qw qx qy qz")[row]
        t_p = cols(poses, "tx_m ty_m tz_m")[row]
        c = cols(a, "tx_m ty_m tz_m")
        want_c = np.einsum("nij,nj->ni", rotmat(q_p), c) + t_p
        assert np.abs(cols(part, "tx_m ty_m tz_m") - want_c).max() < 1e-9
        want_q = hamilton(q_p, cols(a, "qw qx qy qz"))
        assert np.abs(cols(part, "qw qx qy qz") - want_q).max() < 1e-12
        assert np.array_equal(cols(part, "length_m width_m height_m"),
                              cols(a, "length_m width_m height_m"))
        assert part.column("instance_token").to_pylist() == a.column("track_uuid").to_pylist()
        assert part.column("raw_category").to_pylist() == a.column("category").to_pylist()
        # every category of these logs is one of the 26 classes: class == category
        assert part.column("class_nuscenes_lt3d").to_pylist() == a.column("category").to_pylist()
        assert part.column("class_nuscenes_detection").null_count == n
        assert part.column("num_lidar_pts").to_pylist() == a.column(
            "num_interior_pts").to_pylist()
        assert part.column("visibility_level").null_count == n
        tok = [f"{lg}:{t}:{u}" for t, u in zip(ts.tolist(), a.column("track_uuid").to_pylist(),
                                                strict=True)]
        assert part.column("annotation_token").to_pylist() == tok
        # velocity of one track, by hand: centred difference inside, one-sided at the ends
        track = a.column("track_uuid").to_pylist()
        uuid = max(set(track), key=track.count)
        idx = np.flatnonzero(np.asarray(track) == uuid)
        idx = idx[np.argsort(ts[idx], kind="stable")]
        sec = 1e-6 * (ts[idx] / 1000)  # seconds as the devkit's box_velocity takes them (from µs)
        v = np.column_stack([part.column("vx_m_per_s").to_numpy(),
                             part.column("vy_m_per_s").to_numpy()])[idx]
        mid = len(idx) // 2
        exp_mid = (want_c[idx[mid + 1], :2] - want_c[idx[mid - 1], :2]) / (sec[mid + 1]
                                                                            - sec[mid - 1])
        assert np.allclose(v[mid], exp_mid, rtol=1e-9, atol=1e-9)
        exp_first = (want_c[idx[1], :2] - want_c[idx[0], :2]) / (sec[1] - sec[0])
        assert np.allclose(v[0], exp_first, rtol=1e-9, atol=1e-9)
        prev = part.column("prev").to_pylist()
        assert prev[idx[0]] is None and prev[idx[1]] == tok[idx[0]]


def test_side_tables_are_the_source_files(world: dict) -> None:
    path = world["ds"].path / "av2"
    side = pq.read_table(path / "annotations.parquet")
    parts = []
    for lg in LOGS:
        a = src(world, lg, "annotations.feather")
        parts.append(pa.table({"log_id": pa.array([lg] * a.num_rows), **{
            c: a.column(c) for c in a.column_names}}))
    want = pa.concat_tables(parts)
    assert side.column_names == want.column_names
    assert side.cast(want.schema).equals(want)
    poses = pq.read_table(path / "city_SE3_egovehicle.parquet")
    for lg in LOGS:
        p = src(world, lg, "city_SE3_egovehicle.feather")
        got = poses.filter(pc.equal(poses.column("log_id"), lg)).drop_columns(["log_id"])
        assert got.equals(p.replace_schema_metadata(None).cast(got.schema))
    intr = pq.read_table(path / "intrinsics.parquet")
    assert set(intr.column("log_id").to_pylist()) == {FULL_LOG}  # the other has no calibration
    for lg in LOGS:
        src_map = world["root"] / "val" / lg / "map"
        for f in sorted(src_map.iterdir()):
            assert (path / "maps" / lg / f.name).read_bytes() == f.read_bytes()


def test_calibration_and_cameras(world: dict) -> None:
    log_dir = world["root"] / "val" / FULL_LOG
    sensors = world["ds"].read("sensors")
    ext = feather.read_table(log_dir / "calibration" / "egovehicle_SE3_sensor.feather")
    intr = feather.read_table(log_dir / "calibration" / "intrinsics.feather").to_pylist()
    poses = feather.read_table(log_dir / "city_SE3_egovehicle.feather")
    pts = poses.column("timestamp_ns").to_numpy()
    sweeps = sweep_times(log_dir)
    frames = camera_frames(log_dir)
    lidar = sensors.filter(pc.equal(sensors.column("channel"), "LIDAR_TOP")).to_pylist()
    first = lidar[0]
    assert first["file_path"] == f"val/{FULL_LOG}/sensors/lidar/{sweeps[0]}.feather"
    assert (first["sensor_qw"], first["sensor_qx"], first["sensor_tx_m"]) == (1.0, 0.0, 0.0)
    assert first["camera_intrinsic"] is None and first["modality"] == "lidar"
    for cam in ("ring_front_center", "stereo_front_left"):
        rows = sensors.filter(pc.equal(sensors.column("channel"), cam)).to_pylist()
        e = ext.filter(pc.equal(ext.column("sensor_name"), cam)).to_pylist()[0]
        k = next(r for r in intr if r["sensor_name"] == cam)
        for r in rows:
            sample = r["sample_token"]
            t_sweep = int(sample.rsplit(":", 1)[1])
            st = np.asarray(frames[cam])
            want_t = int(st[np.argmin(np.abs(st - t_sweep))])
            assert r["file_path"] == f"val/{FULL_LOG}/sensors/cameras/{cam}/{want_t}.jpg"
            assert r["sample_data_token"] == f"{sample}:{cam}"
            assert r["timestamp_us"] == (want_t + 500) // 1000
            assert [r[f"sensor_{c}"] for c in ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")] \
                == [e[c] for c in ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")]
            assert r["camera_intrinsic"] == [k["fx_px"], 0.0, k["cx_px"], 0.0, k["fy_px"],
                                             k["cy_px"], 0.0, 0.0, 1.0]
            assert (r["width_px"], r["height_px"]) == (k["width_px"], k["height_px"])
            got_t = np.array([r["ego_tx_m"], r["ego_ty_m"], r["ego_tz_m"]])
            got_q = np.array([r["ego_qw"], r["ego_qx"], r["ego_qy"], r["ego_qz"]])
            hit = np.flatnonzero(pts == want_t)
            if len(hit):  # the pose row at the frame's own time
                p = poses.slice(int(hit[0]), 1).to_pylist()[0]
                assert got_t.tolist() == [p["tx_m"], p["ty_m"], p["tz_m"]]
                assert got_q.tolist() == [p["qw"], p["qx"], p["qy"], p["qz"]]
            else:  # interpolated: lerp + slerp between the poses around it
                o = np.argsort(pts)
                j = int(np.searchsorted(pts[o], want_t))
                lo, hi = o[j - 1], o[j]
                s = (want_t - pts[lo]) / (pts[hi] - pts[lo])
                t0, t1 = cols(poses, "tx_m ty_m tz_m")[[lo, hi]]
                assert np.abs(got_t - (t0 + s * (t1 - t0))).max() < 1e-9
                q0, q1 = cols(poses, "qw qx qy qz")[[lo, hi]]
                if q0 @ q1 < 0:
                    q1 = -q1
                th = np.arccos(min(1.0, q0 @ q1))
                want_q = (q0 if th < 1e-12 else
                          (np.sin((1 - s) * th) * q0 + np.sin(s * th) * q1) / np.sin(th))
                assert np.abs(got_q - want_q).max() < 1e-9
    ring = sensors.filter(pc.equal(sensors.column("channel"), "ring_front_center"))
    assert ring.column("prev").to_pylist()[1] == ring.column("sample_data_token")[0].as_py()
    w = world["res"].warnings
    assert w["camera_poses_interpolated"] == 1 + 2  # ring sweep INTERP_SWEEP, stereo twice
    assert INTERP_SWEEP < len(frames["ring_front_center"])
    far = {cam: int((np.abs(sweeps[:, None] - np.asarray(st)[None, :]).min(axis=1)
                     > CAMERA_TOLERANCE_NS).sum()) for cam, st in frames.items()}
    assert far == {"ring_front_center": 149, "stereo_front_left": 154}  # 6 + 1, and 2 taken
    assert w["camera_frames_missing"] == far
    assert w["lidar_sweeps_without_file"] == 155  # one sweep file of 156 in the fixture


def test_metadata_only_log(world: dict) -> None:
    ds, res = world["ds"], world["res"]
    assert res.warnings["metadata_only_logs"] == 1
    src_rows = {s["log_id"]: s for s in ds.manifest["sources"]}
    assert src_rows[META_LOG]["metadata_only"] and not src_rows[FULL_LOG]["metadata_only"]
    sensors = ds.read("sensors")
    meta = sensors.filter(pc.starts_with(sensors.column("sample_token"), META_LOG))
    assert set(meta.column("channel").to_pylist()) == {"LIDAR_TOP"}
    assert meta.num_rows == len(sweep_times(world["root"] / "val" / META_LOG))


def test_lidar_rows_point_to_the_sweep_files(world: dict) -> None:
    from lt3d.io.av2.sweeps import read_sweep_xyz

    sensors = world["ds"].read("sensors")
    lidar = sensors.filter(pc.equal(sensors.column("channel"), "LIDAR_TOP"))
    root = world["ds"].dataroot
    present = [p for p in lidar.column("file_path").to_pylist() if (root / p).is_file()]
    assert present == [f"val/{FULL_LOG}/sensors/lidar/315966265259836000.feather"]
    raw = feather.read_table(root / present[0])
    xyz = read_sweep_xyz(root / present[0])
    assert xyz.shape == (raw.num_rows, 3) == (99229, 3)
    assert np.array_equal(xyz[:, 2], raw.column("z").to_numpy().astype(np.float64))


def test_calibrated_log_without_sensor_files_is_metadata_only(world: dict) -> None:
    root = world["tmp"] / "no-sensors"
    log = root / "val" / FULL_LOG
    shutil.copytree(world["root"] / "val" / FULL_LOG, log)
    shutil.rmtree(log / "sensors")
    res = ingest_av2(root, "val", world["store"], name="no-sensors")
    assert res.warnings == {"metadata_only_logs": 1}
    ds = world["store"].open_dataset("no-sensors")
    assert ds.manifest["metadata_only"] is True
    assert set(ds.read("sensors").column("channel").to_pylist()) == {"LIDAR_TOP"}
    assert ds.read("annotations").num_rows == src(world, FULL_LOG, "annotations.feather").num_rows


def test_manifest_and_info(world: dict) -> None:
    ds = world["ds"]
    m = ds.manifest
    assert (m["kind"], m["taxonomies"], m["raw_taxonomy"]) == ("av2", ["av2-lt3d"], "av2")
    assert ds.class_column("av2-lt3d") == "class_nuscenes_lt3d"
    s = summarize(ds, None)
    assert s.taxonomy == "av2-lt3d"
    counts = {c: n for c, _, _, n in s.classes}
    cats: dict[str, int] = {}
    for lg in LOGS:
        for d in pc.value_counts(src(world, lg, "annotations.feather").column("category")
                                 ).to_pylist():
            cats[d["values"]] = cats.get(d["values"], 0) + d["counts"]
    assert {c: n for c, n in counts.items() if n} == cats
    assert s.splits == {"val": {"scenes": 2, "samples": 312, "annotations": 23442}}


def _digests(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and not p.name.startswith(".")
            and p.name != "_manifest.json"}


def test_deterministic(world: dict) -> None:
    again = ingest_av2(world["root"], "val", world["store"], name="av2-val-again",
                       logs=[META_LOG, FULL_LOG])
    assert again.fingerprint == world["res"].fingerprint
    assert _digests(again.path) == _digests(world["ds"].path)
    one = ingest_av2(world["root"], "val", world["store"], name="av2-one", logs=[META_LOG])
    assert one.counts["samples"] == 156 and one.fingerprint != world["res"].fingerprint


def test_test_split_log_without_annotations(world: dict) -> None:
    root = world["tmp"] / "test-split"
    log = root / "test" / FULL_LOG
    shutil.copytree(world["root"] / "val" / FULL_LOG, log)
    (log / "annotations.feather").unlink()
    res = ingest_av2(root, "test", world["store"], name="av2-test")
    ds = world["store"].open_dataset("av2-test")
    # one sample per LiDAR sweep file (the fixture has one), no boxes
    lidar = sorted(int(p.stem) for p in (log / "sensors" / "lidar").glob("*.feather"))
    assert ds.read("samples").column("sample_token").to_pylist() == [
        f"{FULL_LOG}:{t}" for t in lidar]
    assert res.counts["annotations"] == 0
    assert pq.read_table(ds.path / "av2" / "annotations.parquet").num_rows == 0
    assert ds.read("scenes").column("split").to_pylist() == ["test"]


def test_sweep_without_its_pose_is_refused(world: dict) -> None:
    from lt3d.errors import InputError

    root = world["tmp"] / "pose-gap"
    log = root / "val" / META_LOG
    shutil.copytree(world["root"] / "val" / META_LOG, log)
    sweep = int(sweep_times(log)[10])
    path = log / "city_SE3_egovehicle.feather"
    _rewrite(path, lambda t: t.filter(pc.not_equal(t.column("timestamp_ns"), sweep)))
    with pytest.raises(InputError) as err:
        ingest_av2(root, "val", world["store"], name="gap")
    msg = str(err.value)
    assert str(path) in msg and f"{META_LOG} timestamp_ns {sweep}" in msg
    assert not (world["store"].datasets_dir / "gap").exists()


# -- bad input: the real command line, exit 2, nothing written --------------------------------
#: The cases run as a subprocess (``python -m lt3d``); the others through typer's runner, in
#: process (the same command, faster).
SUBPROCESS = ("no-poses", "unknown-category")


def _cli(args: list[str], store: Path, case: str) -> tuple[int, str]:
    args = [*args, "--store", str(store)]
    if case in SUBPROCESS:
        env = {**os.environ, "COLUMNS": "200"}
        proc = subprocess.run([sys.executable, "-m", "lt3d", *args], capture_output=True,
                              text=True, env=env, timeout=120)
        return proc.returncode, proc.stderr + proc.stdout
    from typer.testing import CliRunner

    from lt3d.cli import app

    res = CliRunner().invoke(app, args)
    return res.exit_code, res.output


def _bad_root(world: dict, name: str) -> Path:
    root = world["tmp"] / f"bad-{name}"
    shutil.copytree(world["root"], root)
    return root


def _rewrite(path: Path, fn) -> None:  # type: ignore[no-untyped-def]
    feather.write_feather(fn(feather.read_table(path)), path)


@pytest.mark.parametrize(
    ("case", "expect"),
    [
        ("no-poses", [f"log {META_LOG} has no ego poses", "city_SE3_egovehicle.feather"]),
        ("missing-column", ["annotations.feather", "missing ['num_interior_pts']",
                            "field 'num_interior_pts'"]),
        ("wrong-dtype", ["annotations.feather", "field 'timestamp_ns'", "expected an integer"]),
        ("nan", ["annotations.feather", "record row 7", "field 'ty_m'", "finite"]),
        ("unknown-category", ["annotations.feather", "record row 3", "field 'category'",
                              "'SPACESHIP'"]),
        ("unknown-log", ["expected log 'nope' in the split folder", "field '--logs'"]),
    ],
)
def test_bad_input_exits_2(world: dict, case: str, expect: list[str]) -> None:
    root = _bad_root(world, case)
    log = root / "val" / META_LOG
    ann = log / "annotations.feather"
    if case == "no-poses":
        (log / "city_SE3_egovehicle.feather").unlink()
    elif case == "missing-column":
        _rewrite(ann, lambda t: t.drop_columns(["num_interior_pts"]))
    elif case == "wrong-dtype":
        _rewrite(ann, lambda t: t.set_column(0, "timestamp_ns",
                                             pc.cast(t.column(0), pa.float64(), safe=False)))
    elif case == "nan":
        def nan(t: pa.Table) -> pa.Table:
            v = t.column("ty_m").to_numpy().copy()
            v[7] = np.nan
            return t.set_column(t.schema.get_field_index("ty_m"), "ty_m", pa.array(v))
        _rewrite(ann, nan)
    elif case == "unknown-category":
        def unknown(t: pa.Table) -> pa.Table:
            v = t.column("category").to_pylist()
            v[3] = "SPACESHIP"
            return t.set_column(t.schema.get_field_index("category"), "category", pa.array(v))
        _rewrite(ann, unknown)
    store = world["tmp"] / f"store-{case}"
    extra = ["--logs", f"{META_LOG},nope"] if case == "unknown-log" else []
    code, out = _cli(["ingest", "av2", str(root), "--split", "val", *extra], store, case)
    assert code == 2, out
    text = " ".join(out.split())
    assert "Traceback" not in text
    for e in expect:
        assert e in text, text
    datasets = store / "datasets"
    assert not datasets.exists() or not any(datasets.iterdir())


def test_cli_ingest_and_info(world: dict) -> None:
    from typer.testing import CliRunner

    from lt3d.cli import app

    store = str(world["tmp"] / "store-cli")
    runner = CliRunner()
    res = runner.invoke(app, ["ingest", "av2", str(world["root"]), "--split", "val", "--logs",
                              META_LOG, "--name", "meta", "--store", store])
    assert res.exit_code == 0, res.output
    assert "metadata-only" in res.stdout
    info = runner.invoke(app, ["info", "meta", "--json", "--store", store])
    assert info.exit_code == 0, info.output
    doc = json.loads(info.stdout)
    assert doc["taxonomy"] == "av2-lt3d" and doc["raw_taxonomy"] == "av2"
    assert doc["splits"]["val"]["samples"] == 156
