"""Round trip: the synthetic world exported to MCAP and ingested back gives the tables of
``lt3d ingest nuscenes`` of the same world, and the same metrics.

``ref``: the synthetic world ingested from its nuScenes tables; ``rt``: ``ref`` exported with
``lt3d export mcap`` (one file per scene) and ingested with ``lt3d ingest mcap``. Rows are matched
by their natural keys (scene name, sample index, channel, position of the box in its sample),
tokens compared apart. Tolerances: boxes 1e-6 m, rotations 1e-9; camera ego poses exact, since
the export carries the ego pose at each capture time (the converter's files carry only the
key-frame pose: 1 cm there).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
from typer.testing import CliRunner

from lt3d.cli import app
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.store import Dataset, Store
from lt3d.mcap.export import export_mcap
from lt3d.synth import generate

#: One xdist worker for the module (``make test``'s ``--dist loadgroup``): its fixtures are built
#: once, not once per worker.
pytestmark = pytest.mark.xdist_group("mcap-roundtrip")

POSE = ("tx_m", "ty_m", "tz_m", "qw", "qx", "qy", "qz")
BOX_M = ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m")
BOX_Q = ("qw", "qx", "qy", "qz")


@dataclass(frozen=True)
class RoundTrip:
    store: Store
    ref: Dataset
    rt: Dataset
    files: list[Path]
    ingest_output: str


@pytest.fixture(scope="module")
def trip(tmp_path_factory: pytest.TempPathFactory) -> RoundTrip:
    base = tmp_path_factory.mktemp("mcap_roundtrip")
    summary = generate(base / "synth", scenes=2, samples_per_scene=4, seed=0)
    ingest_nuscenes(base / "synth", summary["version"], base / "store", name="ref")
    store = Store(base / "store")
    ref = store.open_dataset("ref")
    files: list[Path] = []
    for split in sorted(set(ref.read("scenes").column("split").to_pylist())):
        files += [f.path for f in export_mcap(ref, split, base / "mcap" / split).files]
    res = CliRunner().invoke(app, ["ingest", "mcap", *map(str, files), "--name", "rt",
                                   "--store", str(store.root)])
    assert res.exit_code == 0, res.output
    return RoundTrip(store, ref, store.open_dataset("rt"), files, res.output)


def _rows(ds: Dataset, table: str) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = ds.read(table).to_pylist()
    return rows


def _sample_keys(ds: Dataset) -> dict[str, tuple[str, int]]:
    return {r["sample_token"]: (r["scene_name"], r["sample_index"]) for r in _rows(ds, "samples")}


def _close(a: dict[str, Any], b: dict[str, Any], cols: tuple[str, ...], atol: float,
           what: str) -> None:
    x = np.array([a[c] for c in cols], dtype=np.float64)
    y = np.array([b[c] for c in cols], dtype=np.float64)
    np.testing.assert_allclose(y, x, rtol=0, atol=atol, equal_nan=True, err_msg=what)


def test_scenes(trip: RoundTrip) -> None:
    ref = {r["scene_name"]: r for r in _rows(trip.ref, "scenes")}
    rt = {r["scene_name"]: r for r in _rows(trip.rt, "scenes")}
    assert sorted(rt) == sorted(ref)
    for name, a in ref.items():
        b = rt[name]
        for c in ("description", "location", "vehicle", "date_captured", "nbr_samples",
                  "splits", "split"):
            assert b[c] == a[c], (name, c)
        # ``split``: the split of the nuScenes version the lt3d-export record carries
        # (v1.0-mini: mini_train / mini_val, not train / val)
        assert b["split"].startswith("mini_"), name


def test_samples(trip: RoundTrip) -> None:
    ref = {(r["scene_name"], r["sample_index"]): r for r in _rows(trip.ref, "samples")}
    rt = {(r["scene_name"], r["sample_index"]): r for r in _rows(trip.rt, "samples")}
    assert sorted(rt) == sorted(ref)
    for k, a in ref.items():
        b = rt[k]
        assert (b["timestamp_us"], b["split"], b["splits"]) == (
            a["timestamp_us"], a["split"], a["splits"]), k
        _close(a, b, tuple(f"ego_{c}" for c in POSE), 1e-9, f"sample {k} ego pose")


def test_sensors(trip: RoundTrip) -> None:
    kr, kt = _sample_keys(trip.ref), _sample_keys(trip.rt)
    ref = {(*kr[r["sample_token"]], r["channel"]): r for r in _rows(trip.ref, "sensors")}
    rt = {(*kt[r["sample_token"]], r["channel"]): r for r in _rows(trip.rt, "sensors")}
    assert sorted(rt) == sorted(ref)
    worst = 0.0
    for k, a in ref.items():
        b = rt[k]
        for c in ("timestamp_us", "modality", "is_key_frame", "width_px", "height_px",
                  "camera_intrinsic"):
            assert b[c] == a[c], (k, c)
        _close(a, b, tuple(f"sensor_{c}" for c in POSE), 1e-9, f"{k} extrinsics")
        # the ego pose at the capture time: exact here (the export carries it)
        _close(a, b, tuple(f"ego_{c}" for c in POSE), 1e-9, f"{k} ego pose at capture")
        worst = max(worst, float(np.hypot(a["ego_tx_m"] - b["ego_tx_m"],
                                          a["ego_ty_m"] - b["ego_ty_m"])))
        # the sensor file: the same bytes (clouds without NaN points, JPEGs as they are)
        src = (trip.ref.dataroot / a["file_path"]).read_bytes()
        root = trip.rt.dataroot if trip.rt.dataroot.is_absolute() else trip.rt.path
        assert (root / b["file_path"]).read_bytes() == src, (k, b["file_path"])
    assert worst < 0.01


def _annotations_by_key(ds: Dataset) -> dict[tuple[str, int, int], dict[str, Any]]:
    keys = _sample_keys(ds)
    rows = sorted(_rows(ds, "annotations"), key=lambda r: r["table_index"])
    out: dict[tuple[str, int, int], dict[str, Any]] = {}
    seen: dict[str, int] = {}
    for r in rows:
        i = seen.get(r["sample_token"], 0)
        seen[r["sample_token"]] = i + 1
        out[(*keys[r["sample_token"]], i)] = r
    return out


def test_boxes(trip: RoundTrip) -> None:
    ref, rt = _annotations_by_key(trip.ref), _annotations_by_key(trip.rt)
    assert len(ref) > 100 and sorted(rt) == sorted(ref)
    instance: dict[str, str] = {}
    for k, a in ref.items():
        b = rt[k]
        for c in ("raw_category", "class_nuscenes_lt3d", "class_nuscenes_detection",
                  "num_lidar_pts"):
            assert b[c] == a[c], (k, c)
        _close(a, b, BOX_M, 1e-6, f"box {k}")
        _close(a, b, BOX_Q, 1e-9, f"box rotation {k}")
        _close(a, b, ("vx_m_per_s", "vy_m_per_s"), 1e-9, f"box velocity {k}")
        # instances: the same grouping of boxes into tracks
        assert instance.setdefault(a["instance_token"], b["instance_token"]) == b[
            "instance_token"], k
    assert len(set(instance.values())) == len(instance)


def test_box_visibility_and_attributes(trip: RoundTrip) -> None:
    """Carried in the entity metadata (``visibility``, ``attributes``): not in the converter."""
    ref, rt = _annotations_by_key(trip.ref), _annotations_by_key(trip.rt)
    for k, a in ref.items():
        b = rt[k]
        for c in ("visibility_level", "attribute_name", "attribute_names", "num_radar_pts"):
            assert b[c] == a[c], (k, c)


SCENE_TOKENS = ("scene_token", "log_token", "first_sample_token", "last_sample_token")
SAMPLE_TOKENS = ("sample_token", "scene_token", "prev", "next", "lidar_token")
SENSOR_TOKENS = ("sample_data_token", "sample_token", "ego_pose_token",
                 "calibrated_sensor_token", "prev", "next")


def _same_tokens(ref: Dataset, rt: Dataset) -> None:
    """Every record token comes back: scene-info, entity metadata and the lt3d-tokens record."""
    def by(ds: Dataset, table: str, key: tuple[str, ...], cols: tuple[str, ...]
           ) -> dict[tuple[Any, ...], tuple[Any, ...]]:
        return {tuple(r[c] for c in key): tuple(r[c] for c in cols) for r in _rows(ds, table)}

    for table, key, cols in (("scenes", ("scene_name",), SCENE_TOKENS),
                             ("samples", ("scene_name", "sample_index"), SAMPLE_TOKENS)):
        a, b = by(ref, table, key, cols), by(rt, table, key, cols)
        assert a and b == a, table
    ka, kb = _sample_keys(ref), _sample_keys(rt)
    a = {(*ka[r["sample_token"]], r["channel"]): tuple(r[c] for c in SENSOR_TOKENS)
         for r in _rows(ref, "sensors")}
    b = {(*kb[r["sample_token"]], r["channel"]): tuple(r[c] for c in SENSOR_TOKENS)
         for r in _rows(rt, "sensors")}
    assert a and b == a
    ra, rb = _annotations_by_key(ref), _annotations_by_key(rt)
    for k, x in ra.items():
        assert tuple(rb[k][c] for c in ("annotation_token", "instance_token", "prev", "next")) == (
            x["annotation_token"], x["instance_token"], x["prev"], x["next"]), k


def test_tokens(trip: RoundTrip) -> None:
    _same_tokens(trip.ref, trip.rt)


def _summary(out: Path) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads((out / "metrics_summary.json").read_text())
    for k in ("eval_time", "dataset", "meta", "cfg", "preset", "warnings"):
        doc.pop(k, None)
    return doc


def _equal(a: Any, b: Any, path: str = "") -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), path
        for k in a:
            _equal(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _equal(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert (np.isnan(a) and np.isnan(b)) or abs(a - b) <= 1e-12, (path, a, b)
    else:
        assert a == b, (path, a, b)


@pytest.mark.parametrize("preset", ["lt3d", "nuscenes"])
def test_same_metrics(trip: RoundTrip, tmp_path: Path, preset: str) -> None:
    """The same detections (one submission, its sample tokens mapped by scene and index) and
    the simulated LiDAR detector run on each dataset score the same on both."""
    from lt3d.detections.cache import DetectionCache
    from lt3d.detections.stage import export_entry
    from lt3d.detectors.run import run_detector
    from lt3d.metrics.run import run_evaluate

    split = "mini_val"
    cache = DetectionCache(trip.store)
    ref_key = run_detector("sim-lidar", "ref", split, trip.store).key
    rt_key = run_detector("sim-lidar", "rt", split, trip.store).key
    a = run_evaluate(ref_key, "ref", split, preset, tmp_path / "ref", trip.store)
    b = run_evaluate(rt_key, "rt", split, preset, tmp_path / "rt", trip.store)
    assert a.summary["mean_ap"] > 0.1
    _equal(_summary(tmp_path / "ref"), _summary(tmp_path / "rt"))
    # one submission scored on both datasets (the same sample tokens: test_tokens)
    sub = tmp_path / "ref.json"
    export_entry(cache, ref_key, "nusc", sub,
                 taxonomy="nuscenes-detection" if preset == "nuscenes" else None)
    run_evaluate(sub, "rt", split, preset, tmp_path / "rt2", trip.store)
    _equal(_summary(tmp_path / "ref"), _summary(tmp_path / "rt2"))
    del b


def test_ingest_reports_no_warnings(trip: RoundTrip) -> None:
    """Our files need no tolerance: nothing out of order, extrapolated, missing or unknown; the
    image annotations (a known schema ingest does not use) are listed per file, not warned of."""
    assert trip.rt.manifest["warnings"] == {}
    for source in trip.rt.manifest["sources"]:
        assert set(source["unused_channels"].values()) == {"foxglove.ImageAnnotations"}
        assert source["warnings"] == {}


def test_tables_have_the_nuscenes_schema(trip: RoundTrip) -> None:
    for t in ("scenes", "samples", "sensors", "annotations"):
        a, b = trip.ref.read(t), trip.rt.read(t)
        assert isinstance(b, pa.Table) and b.schema.equals(a.schema, check_metadata=False), t
        assert b.num_rows == a.num_rows, t


@pytest.fixture(scope="module")
def meta_files(trip: RoundTrip) -> list[Path]:
    """The round trip's world without its sensor files (its tables alone, as a nuScenes
    metadata-only download: dataset ``meta``), exported to MCAP: no point cloud or image topic."""
    base = trip.store.root.parent
    tables = base / "meta" / "v1.0-mini"
    tables.mkdir(parents=True)
    for f in (base / "synth" / "v1.0-mini").glob("*.json"):
        shutil.copy(f, tables / f.name)
    ingest_nuscenes(base / "meta", "v1.0-mini", trip.store, name="meta")
    meta = trip.store.open_dataset("meta")
    files: list[Path] = []
    for split in ("mini_train", "mini_val"):
        res = export_mcap(meta, split, base / "mcap-meta" / split)
        assert res.metadata_only
        files += [f.path for f in res.files]
    return files


def test_metadata_only_export_ingests_as_a_metadata_only_dataset(
        trip: RoundTrip, meta_files: list[Path], tmp_path: Path) -> None:
    """A metadata-only export comes back as a metadata-only dataset: the same scenes, samples,
    sensor records (capture times, poses, calibrations; no files) and boxes, the same metrics;
    a warning says so."""
    from lt3d.detectors.run import run_detector
    from lt3d.metrics.run import run_evaluate

    out = CliRunner().invoke(app, ["ingest", "mcap", *map(str, meta_files), "--name", "rtmeta",
                                   "--store", str(trip.store.root)])
    assert out.exit_code == 0, out.output
    rt = trip.store.open_dataset("rtmeta")
    assert rt.manifest["metadata_only"] is True
    assert rt.manifest["warnings"] == {"metadata_only_scenes": 2}
    assert rt.manifest["counts"] == trip.ref.manifest["counts"]
    # Scenes and samples: every column; sensors: every column but the file (there is none).
    for table, key in (("scenes", ("scene_name",)), ("samples", ("scene_name", "sample_index"))):
        a = {tuple(r[c] for c in key): r for r in _rows(trip.ref, table)}
        b = {tuple(r[c] for c in key): r for r in _rows(rt, table)}
        assert sorted(b) == sorted(a), table
        for k, r in a.items():
            assert repr(b[k]) == repr(r), (table, k)
    a = {r["sample_data_token"]: r for r in _rows(trip.ref, "sensors")}
    b = {r["sample_data_token"]: r for r in _rows(rt, "sensors")}
    assert sorted(b) == sorted(a)
    for tok, r in a.items():
        x = b[tok]
        assert not (rt.dataroot / x["file_path"]).exists()
        assert {**x, "file_path": r["file_path"]} == r, tok
    assert not [p for p in rt.path.rglob("*") if p.is_file() and p.parent != rt.path]
    # Boxes: every column (tokens, classes, counts, visibility, velocities).
    ra, rb = _annotations_by_key(trip.ref), _annotations_by_key(rt)
    assert sorted(rb) == sorted(ra)
    for k, r in ra.items():
        assert repr({**rb[k], "table_index": 0}) == repr({**r, "table_index": 0}), k
    # Boxes for evaluation: the same metrics.
    ref_key = run_detector("sim-lidar", "ref", "mini_val", trip.store).key
    rt_key = run_detector("sim-lidar", "rtmeta", "mini_val", trip.store).key
    run_evaluate(ref_key, "ref", "mini_val", "lt3d", tmp_path / "ref", trip.store)
    run_evaluate(rt_key, "rtmeta", "mini_val", "lt3d", tmp_path / "rt", trip.store)
    _equal(_summary(tmp_path / "ref"), _summary(tmp_path / "rt"))


def test_a_file_without_sensors_or_export_record_is_still_refused(
        meta_files: list[Path], tmp_path: Path) -> None:
    """Only an lt3d export may lack sensor channels: the same file without its lt3d-export
    record is refused, naming its channels (as talker.mcap is)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    plain = tmp_path / "plain.mcap"
    with meta_files[0].open("rb") as f, plain.open("wb") as o:
        reader = make_reader(f)
        w = Writer(o)
        w.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding,
                    schemas.get(channel.schema_id, 0), channel.metadata)
            w.add_message(channels[channel.id], message.log_time, message.data,
                          message.publish_time)
        w.finish()
    out = CliRunner().invoke(app, ["ingest", "mcap", str(plain), "--name", "plain", "--store",
                                   str(tmp_path / "store")])
    text = " ".join(out.output.split())
    assert out.exit_code == 2 and "no point cloud or image channel" in text, out.output
    assert "/markers/annotations (foxglove.SceneUpdate)" in text
    assert not (tmp_path / "store" / "datasets" / "plain").exists()


BENCH_TOML = """
name = "{name}"
[dataset]
name = "{name}"
source = {source}
[splits]
calibrate = "mini_train"
evaluate = "mini_val"
[detectors]
lidar = {{ name = "sim-lidar" }}
camera_2d = {{ name = "sim-camera-2d" }}
camera_3d = {{ name = "sim-camera-3d" }}
[fusion]
methods = ["lidar-only", "mmf", "mmlf"]
calibrate = ["mmlf"]
[evaluation]
presets = ["lt3d", "nuscenes"]
[report]
enabled = false
"""


def test_whole_benchmark_same_metrics(tmp_path: Path) -> None:
    """``lt3d benchmark`` on the synthetic source and on its MCAP export (an ``mcap`` source):
    every metric of every method, preset, class, LCA level and threshold is the same.

    Nothing here depends on the clock, the order tests run in or another test's files: its own
    store, explicit run ids (not the time-stamped random ones), and the MCAP files listed in
    the synthetic dataset's scene order (a folder would list them by name), so both datasets
    hold the same scenes in the same order and their detections are scored in the same order
    (tied scores are ranked by that order, as the devkit does).
    """
    from lt3d.config import parse_config
    from lt3d.pipeline.benchmark import run_benchmark
    from lt3d.pipeline.registry import Registry

    store = Store(tmp_path / "store")
    synth = parse_config(BENCH_TOML.format(
        name="bsynth", source='{ kind = "synth", scenes = 4, samples_per_scene = 3, seed = 3 }'),
        "test_roundtrip.py")
    a = run_benchmark(synth, store, run_id="run-of-bsynth")
    ds = store.open_dataset("bsynth")
    scenes = ds.read("scenes").to_pylist()
    files: dict[str, str] = {}
    for split in sorted({r["split"] for r in scenes}):
        for f in export_mcap(ds, split, tmp_path / "mcap" / split).files:
            files[f.scene_name] = str(f.path)
    assert {r["split"] for r in scenes} == {"mini_train", "mini_val"}
    paths = [files[r["scene_name"]] for r in scenes]
    mcap = parse_config(BENCH_TOML.format(
        name="bmcap", source="{ kind = \"mcap\", paths = " + json.dumps(paths) + " }"),
        "test_roundtrip.py")
    b = run_benchmark(mcap, store, run_id="run-of-bmcap")
    assert [r["scene_name"] for r in store.open_dataset("bmcap").read("scenes").to_pylist()] == [
        r["scene_name"] for r in scenes]
    reg = Registry(store)

    def metrics(run_id: str) -> dict[tuple[Any, ...], float]:
        t = reg.metrics(run_id).to_pylist()
        out = {(r["method"], r["preset"], r["metric"], r["class_name"], r["group_name"],
                r["lca"], r["dist_th_m"]): r["value"] for r in t}
        assert len(out) == len(t), "one value per key"
        return out

    ma, mb = metrics(a.run_id), metrics(b.run_id)
    assert len(ma) > 500 and set(ma) == set(mb)
    assert any(v > 0.1 for k, v in ma.items() if k[2] == "map")
    for k, v in ma.items():
        w = mb[k]
        assert (np.isnan(v) and np.isnan(w)) or abs(v - w) <= 1e-12, (k, v, w)
