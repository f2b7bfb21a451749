"""``lt3d export mcap``: the files read back with the ``mcap`` reader and the official decoders."""

from __future__ import annotations

import json
import shutil
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from typer.testing import CliRunner

from lt3d.cli import app
from lt3d.data import SplitLists
from lt3d.detectors.run import run_detector
from lt3d.errors import InputError, UnknownName
from lt3d.fusion.run import run_fuse
from lt3d.geometry import Boxes3D, PinholeCamera
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.store import Dataset, Store
from lt3d.mcap import export as mx
from lt3d.synth import generate

runner = CliRunner()
#: One xdist worker for the module (``--dist loadgroup``): its fixtures are built once.
pytestmark = pytest.mark.xdist_group("mcap-export")
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT",
           "CAM_FRONT_LEFT")


@dataclass(frozen=True)
class ExportWorld:
    """The synthetic world (2 scenes x 3 samples), ingested; split ``all`` = both scenes."""

    root: Path
    store: Store
    dataset: Dataset
    lidar: str
    camera: str
    fused: str


@pytest.fixture(scope="module")
def xworld(tmp_path_factory: pytest.TempPathFactory) -> ExportWorld:
    base = tmp_path_factory.mktemp("mcap_export_world")
    summary = generate(base / "synth", scenes=2, samples_per_scene=3, seed=0)
    version = summary["version"]
    names = [s["name"] for s in json.loads((base / "synth" / version / "scene.json").read_text())]
    splits = SplitLists("test", "test splits", {"all": tuple(names), "one": (names[0],)}, {})
    ingest_nuscenes(base / "synth", version, base / "store", name="synth", splits=splits)
    store = Store(base / "store")
    lidar = run_detector("sim-lidar", "synth", "all", store).key
    camera = run_detector("sim-camera-2d", "synth", "all", store).key
    fused = run_fuse("mmlf", "synth", "all", lidar, camera, store).key
    return ExportWorld(base, store, store.open_dataset("synth"), lidar, camera, fused)


@dataclass
class Decoded:
    header: Any
    summary: Any
    metadata: dict[str, dict[str, str]]
    messages: list[tuple[str, str, int, Any]]  # topic, schema, log_time, decoded

    def of(self, topic: str) -> list[tuple[int, Any]]:
        return [(t, m) for top, _, t, m in self.messages if top == topic]


def read_mcap(path: Path) -> Decoded:
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summary = reader.get_summary()
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        msgs = [(ch.topic, sch.name if sch is not None else "", msg.log_time, dec)
                for sch, ch, msg, dec in reader.iter_decoded_messages(log_time_order=False)]
    return Decoded(header, summary, meta, msgs)


def us_of(stamp: Any) -> int:
    ns = int(stamp.seconds) * 1_000_000_000 + int(stamp.nanos)
    assert ns % 1000 == 0
    return ns // 1000


def kv(items: Any) -> dict[str, str]:
    return {p.key: p.value for p in items}


@pytest.fixture(scope="module")
def exported(xworld: ExportWorld, tmp_path_factory: pytest.TempPathFactory) -> mx.ExportResult:
    out = tmp_path_factory.mktemp("mcap_export") / "all"
    return mx.export_mcap(xworld.dataset, "all", out, store=xworld.store,
                          detections=[xworld.lidar, xworld.camera, xworld.fused])


def test_files_and_counts(xworld: ExportWorld, exported: mx.ExportResult) -> None:
    ds = xworld.dataset
    scenes = ds.read("scenes").to_pylist()
    assert [f.scene_name for f in exported.files] == [s["scene_name"] for s in scenes]
    assert [f.path.name for f in exported.files] == [f"{s['scene_name']}.mcap" for s in scenes]
    manifest = json.loads((exported.out / mx.MANIFEST).read_text())
    assert manifest["detections"] == [xworld.lidar, xworld.camera, xworld.fused]
    assert manifest["fingerprint"] == ds.fingerprint and manifest["split"] == "all"
    assert exported.missing_files == 0 and exported.sensor_files == 42
    assert not exported.metadata_only
    samples = ds.read("samples").num_rows
    n: Counter[str] = Counter()
    for f in exported.files:
        dec = read_mcap(f.path)
        assert dec.header.profile == ""
        assert all(s.encoding == "protobuf" and s.name.startswith("foxglove.")
                   for s in dec.summary.schemas.values())
        counts = {dec.summary.channels[c].topic: k
                  for c, k in dec.summary.statistics.channel_message_counts.items()}
        assert sum(counts.values()) == f.messages == len(dec.messages)
        n.update(counts)
        times = [t for _, _, t, _ in dec.messages]
        assert times == sorted(times), "messages in log-time order"
    assert n["/lidar_top"] == samples and n[mx.GT_TOPIC] == samples
    for ch in CAMERAS:
        c = ch.lower()
        for topic in (f"/{c}/image_rect_compressed", f"/{c}/camera_info", f"/{c}/annotations",
                      f"/{c}/detections/{xworld.lidar}", f"/{c}/detections/{xworld.camera}",
                      f"/{c}/detections/{xworld.fused}"):
            assert n[topic] == samples, topic
    assert n[mx.detections_topic(xworld.lidar)] == samples
    assert n[mx.detections_topic(xworld.fused)] == samples
    assert mx.detections_topic(xworld.camera) not in n  # a 2D set has image topics only
    # per sample: the key-frame ego pose, 7 extrinsics, the ego pose at each camera's time
    assert n[mx.TF_TOPIC] == samples * (1 + 7 + 6)
    assert dict(n) == dict(exported.topics)


def test_metadata_records(xworld: ExportWorld, exported: mx.ExportResult) -> None:
    ds = xworld.dataset
    scenes = {s["scene_name"]: s for s in ds.read("scenes").to_pylist()}
    samples = ds.read("samples").to_pylist()
    sensors = ds.read("sensors").to_pylist()
    for f in exported.files:
        meta = read_mcap(f.path).metadata
        s = scenes[f.scene_name]
        assert meta["scene-info"] == {
            "name": s["scene_name"], "description": s["description"], "location": s["location"],
            "vehicle": s["vehicle"], "date_captured": s["date_captured"],
            "token": s["scene_token"], "log_token": s["log_token"]}
        assert meta["lt3d-export"]["fingerprint"] == ds.fingerprint
        tokens = meta["lt3d-tokens"]
        mine = sorted((r for r in samples if r["scene_token"] == s["scene_token"]),
                      key=lambda r: r["sample_index"])
        assert [tokens[f"sample.{i}"] for i in range(len(mine))] == [r["sample_token"]
                                                                      for r in mine]
        index = {r["sample_token"]: i for i, r in enumerate(mine)}
        for r in sensors:
            if r["sample_token"] in index:
                i, ch = index[r["sample_token"]], r["channel"]
                assert tokens[f"sample_data.{i}.{ch}"] == r["sample_data_token"]
                assert tokens[f"ego_pose.{i}.{ch}"] == r["ego_pose_token"]
                assert tokens[f"calibrated_sensor.{i}.{ch}"] == r["calibrated_sensor_token"]


def test_transforms_and_sensor_data(xworld: ExportWorld, exported: mx.ExportResult) -> None:
    ds = xworld.dataset
    samples = {r["sample_token"]: r for r in ds.read("samples").to_pylist()}
    sensors = ds.read("sensors").to_pylist()
    ego: dict[int, list[tuple[float, ...]]] = defaultdict(list)
    ext: dict[tuple[int, str], tuple[float, ...]] = {}
    clouds: dict[int, Any] = {}
    images: dict[tuple[int, str], Any] = {}
    infos: dict[tuple[int, str], tuple[int, Any]] = {}
    log_of: dict[tuple[str, int], int] = {}
    for f in exported.files:
        dec = read_mcap(f.path)
        for topic, schema, log_time, m in dec.messages:
            if topic == "/tf":
                assert schema == "foxglove.FrameTransform"
                t, q = m.translation, m.rotation
                pose = (t.x, t.y, t.z, q.w, q.x, q.y, q.z)
                if m.parent_frame_id == "map":
                    assert m.child_frame_id == "base_link"
                    ego[us_of(m.timestamp)].append(pose)
                else:
                    assert m.parent_frame_id == "base_link"
                    ext[(us_of(m.timestamp), m.child_frame_id)] = pose
            elif topic == "/lidar_top":
                clouds[us_of(m.timestamp)] = m
                log_of[("LIDAR_TOP", us_of(m.timestamp))] = log_time
            elif topic.endswith("/image_rect_compressed"):
                images[(us_of(m.timestamp), m.frame_id)] = m
                log_of[(m.frame_id.upper(), us_of(m.timestamp))] = log_time
            elif topic.endswith("/camera_info"):
                infos[(us_of(m.timestamp), m.frame_id)] = (log_time, m)
    cols = ("tx_m", "ty_m", "tz_m", "qw", "qx", "qy", "qz")
    for r in sensors:
        us, ch = r["timestamp_us"], r["channel"]
        key_frame_ns = samples[r["sample_token"]]["timestamp_us"] * 1000
        assert ego[us] == [tuple(r[f"ego_{c}"] for c in cols)], "exact ego pose at capture"
        assert ext[(us, ch.lower())] == tuple(r[f"sensor_{c}"] for c in cols)
        assert log_of[(ch, us)] == key_frame_ns
        data = (ds.dataroot / r["file_path"]).read_bytes()
        if ch == "LIDAR_TOP":
            pc = clouds[us]
            assert pc.frame_id == "lidar_top" and pc.point_stride == 20
            assert [(f.name, f.offset, f.type) for f in pc.fields] == [
                (n, 4 * i, 7) for i, n in enumerate(("x", "y", "z", "intensity", "ring"))]
            assert pc.data == data
        else:
            img = images[(us, ch.lower())]
            assert img.format == "jpeg" and img.data == data
            log_time, info = infos[(us, ch.lower())]
            assert log_time == key_frame_ns
            k = list(r["camera_intrinsic"])
            assert list(info.K) == k
            assert list(info.R) == [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
            assert list(info.P) == [k[0], k[1], k[2], 0, k[3], k[4], k[5], 0, k[6], k[7], k[8], 0]
            assert (info.width, info.height) == (r["width_px"], r["height_px"])
            assert info.distortion_model == "" and list(info.D) == []


def test_gt_boxes(xworld: ExportWorld, exported: mx.ExportResult) -> None:
    ds = xworld.dataset
    samples = ds.read("samples").to_pylist()
    by_time = {r["timestamp_us"] * 1000: r["sample_token"] for r in samples}
    anns = defaultdict(list)
    for a in sorted(ds.read("annotations").to_pylist(), key=lambda a: a["table_index"]):
        anns[a["sample_token"]].append(a)
    seen = 0
    for f in exported.files:
        for log_time, m in read_mcap(f.path).of(mx.GT_TOPIC):
            token = by_time[log_time]
            assert [(d.type, us_of(d.timestamp)) for d in m.deletions] == [(1, log_time // 1000)]
            rows = anns[token]
            assert len(m.entities) == len(rows)
            for e, a in zip(m.entities, rows, strict=True):
                seen += 1
                assert e.frame_id == "map" and e.id == a["instance_token"]
                assert us_of(e.timestamp) == log_time // 1000
                (cube,) = e.cubes
                p, q, s = cube.pose.position, cube.pose.orientation, cube.size
                assert (p.x, p.y, p.z) == (a["tx_m"], a["ty_m"], a["tz_m"])
                assert (q.x, q.y, q.z, q.w) == (a["qx"], a["qy"], a["qz"], a["qw"])
                assert (s.x, s.y, s.z) == (a["length_m"], a["width_m"], a["height_m"])
                meta = kv(e.metadata)
                assert meta["category"] == a["raw_category"]
                assert meta["instance_token"] == a["instance_token"]
                assert meta["annotation_token"] == a["annotation_token"]
                assert meta["sample_token"] == token
                assert int(meta["num_lidar_pts"]) == a["num_lidar_pts"]
                assert meta.get("visibility") == a["visibility_level"]
                assert meta.get("class_nuscenes_lt3d") == a["class_nuscenes_lt3d"]
                assert meta.get("attributes", "") == ",".join(a["attribute_names"])
                if np.isfinite(a["vx_m_per_s"]):
                    assert float(meta["vx_m_per_s"]) == a["vx_m_per_s"]
                else:
                    assert "vx_m_per_s" not in meta
    assert seen == ds.read("annotations").num_rows


def _camera_rows(ds: Dataset) -> dict[tuple[str, str], dict[str, Any]]:
    return {(r["sample_token"], r["channel"]): r for r in ds.read("sensors").to_pylist()
            if r["channel"].startswith("CAM")}


def _bbox(points: Any, w: int, h: int) -> np.ndarray:
    xy = np.array([(p.x, p.y) for p in points])
    return np.array([np.clip(xy[:, 0].min(), 0, w), np.clip(xy[:, 1].min(), 0, h),
                     np.clip(xy[:, 0].max(), 0, w), np.clip(xy[:, 1].max(), 0, h)])


def test_projected_gt_matches_the_projection(xworld: ExportWorld,
                                             exported: mx.ExportResult) -> None:
    """The wireframes' extent in each image is lt3d's projected 2D box (exact clip rule)."""
    ds = xworld.dataset
    by_time = {r["timestamp_us"] * 1000: r["sample_token"] for r in ds.read("samples").to_pylist()}
    anns = ds.read("annotations")
    cams = _camera_rows(ds)
    checked = 0
    for f in exported.files:
        dec = read_mcap(f.path)
        for ch in CAMERAS:
            for log_time, m in dec.of(f"/{ch.lower()}/annotations"):
                token = by_time[log_time]
                row = cams[(token, ch)]
                cam = PinholeCamera.from_sensor_row(row)
                mine = anns.filter(np.array(anns.column("sample_token").to_pylist()) == token)
                mine = mine.sort_by("table_index")
                proj = cam.project_boxes(Boxes3D.from_columns(mine))
                insts = np.array(mine.column("instance_token").to_pylist())[proj.valid]
                assert [kv(p.metadata)["instance_token"] for p in m.points] == insts.tolist()
                assert len(m.texts) == len(m.points)
                assert us_of(m.timestamp) == row["timestamp_us"]
                for p, xyxy in zip(m.points, proj.xyxy[proj.valid], strict=True):
                    assert p.type == 4  # LINE_LIST
                    assert us_of(p.timestamp) == row["timestamp_us"]
                    np.testing.assert_allclose(_bbox(p.points, cam.width_px, cam.height_px),
                                               xyxy, atol=1e-6)
                    checked += 1
    assert checked > 20


def test_detection_topics(xworld: ExportWorld, exported: mx.ExportResult) -> None:
    ds = xworld.dataset
    from lt3d.detections.cache import DetectionCache

    cache = DetectionCache(xworld.store)
    lidar = cache.open(xworld.lidar).to_pylist()
    fused = cache.open(xworld.fused).to_pylist()
    cam2d = cache.open(xworld.camera).to_pylist()
    prov = {(r["sample_token"], r["detection_index"]): r
            for r in cache.open_side(xworld.fused, "provenance").to_pylist()}  # type: ignore[union-attr]
    by_time = {r["timestamp_us"] * 1000: r["sample_token"] for r in ds.read("samples").to_pylist()}
    assert exported.detections == {xworld.lidar: len(lidar), xworld.camera: len(cam2d),
                                   xworld.fused: len(fused)}
    got: dict[str, list[dict[str, str]]] = defaultdict(list)
    boxes2d: dict[tuple[str, str], list[Any]] = defaultdict(list)
    for f in exported.files:
        dec = read_mcap(f.path)
        meta = {c.topic: c.metadata for c in dec.summary.channels.values()}
        for key, table in ((xworld.lidar, "detections_3d"), (xworld.fused, "detections_3d")):
            m = meta[mx.detections_topic(key)]
            assert (m["lt3d.key"], m["lt3d.table"]) == (key, table)
        assert meta[mx.detections_topic(xworld.lidar)]["lt3d.simulated"] == "true"
        m = meta[mx.image_detections_topic("CAM_FRONT", xworld.camera)]
        assert (m["lt3d.key"], m["lt3d.table"]) == (xworld.camera, "detections_2d")
        for key in (xworld.lidar, xworld.fused):
            for log_time, m in dec.of(mx.detections_topic(key)):
                assert [d.type for d in m.deletions] == [1]
                for e in m.entities:
                    md = kv(e.metadata)
                    assert md["sample_token"] == by_time[log_time] and md["key"] == key
                    assert e.id == md["detection_index"] and len(e.cubes) == 1
                    assert len(e.lines) == 1 and len(e.lines[0].points) == 24
                    assert e.texts[0].text.startswith(md["class"])
                    got[key].append(md)
        for ch in CAMERAS:
            for log_time, m in dec.of(mx.image_detections_topic(ch, xworld.camera)):
                boxes2d[(by_time[log_time], ch)] = list(m.points)
    for key, rows in ((xworld.lidar, lidar), (xworld.fused, fused)):
        want = sorted((r["sample_token"], r["detection_index"], r["class_name"], r["score"])
                      for r in rows)
        have = sorted((m["sample_token"], int(m["detection_index"]), m["class"], float(m["score"]))
                      for m in got[key])
        assert have == want
    for m in got[xworld.fused]:
        p = prov[(m["sample_token"], int(m["detection_index"]))]
        assert m["outcome"] == p["outcome"] and m["source"] == p["source"]
        assert float(m["lidar_score"]) == p["lidar_score"]
    rows2d = defaultdict(list)
    for r in cam2d:
        rows2d[(r["sample_token"], r["channel"])].append(r)
    assert sum(len(v) for v in boxes2d.values()) == len(cam2d)
    for k, rows in rows2d.items():
        rows.sort(key=lambda r: r["detection_index"])
        for p, r in zip(boxes2d[k], rows, strict=True):
            assert p.type == 2  # LINE_LOOP
            assert [(q.x, q.y) for q in p.points] == [
                (r["x1_px"], r["y1_px"]), (r["x2_px"], r["y1_px"]), (r["x2_px"], r["y2_px"]),
                (r["x1_px"], r["y2_px"])]
            assert kv(p.metadata)["score"] == repr(r["score"])


def test_same_bytes_twice(xworld: ExportWorld, exported: mx.ExportResult, tmp_path: Path,
                          monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mx, "SCENES_PER_BATCH", 1)  # scene batches do not change the bytes
    again = mx.export_mcap(xworld.dataset, "all", tmp_path / "again", store=xworld.store,
                           detections=[xworld.lidar, xworld.camera, xworld.fused])
    for a, b in zip(exported.files, again.files, strict=True):
        assert a.path.read_bytes() == b.path.read_bytes()
    assert (exported.out / mx.MANIFEST).read_bytes() == (again.out / mx.MANIFEST).read_bytes()


def test_single_file_and_out_rules(xworld: ExportWorld, exported: mx.ExportResult,
                                   tmp_path: Path) -> None:
    name = exported.files[1].scene_name
    one = mx.export_mcap(xworld.dataset, "all", tmp_path / "one.mcap", store=xworld.store,
                         scenes=[name], detections=[xworld.lidar, xworld.camera, xworld.fused])
    assert [f.path for f in one.files] == [tmp_path / "one.mcap"]
    assert (tmp_path / "one.mcap").read_bytes() == exported.files[1].path.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one.mcap"]  # no temporary left
    with pytest.raises(InputError, match="expected one scene"):
        mx.export_mcap(xworld.dataset, "all", tmp_path / "two.mcap", store=xworld.store)
    with pytest.raises(UnknownName, match="scene-nope"):
        mx.export_mcap(xworld.dataset, "all", tmp_path / "x", scenes=["scene-nope"])
    with pytest.raises(UnknownName, match="no detections 'nope'"):
        mx.export_mcap(xworld.dataset, "one", tmp_path / "x", store=xworld.store,
                       detections=["nope"])
    assert not (tmp_path / "x").exists()
    with pytest.raises(UnknownName, match="no scene in split"):
        mx.export_mcap(xworld.dataset, "nosuchsplit", tmp_path / "x")
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("mine")
    with pytest.raises(InputError, match="other files"):
        mx.export_mcap(xworld.dataset, "one", busy, store=xworld.store)
    assert [p.name for p in busy.iterdir()] == ["keep.txt"]
    # an earlier export is replaced as a whole
    mx.export_mcap(xworld.dataset, "all", tmp_path / "re", store=xworld.store)
    res = mx.export_mcap(xworld.dataset, "one", tmp_path / "re", store=xworld.store)
    assert sorted(p.name for p in (tmp_path / "re").iterdir()) == sorted(
        [mx.MANIFEST, res.files[0].path.name])


def test_cli_and_run(xworld: ExportWorld, tmp_path: Path) -> None:
    from lt3d.pipeline.registry import Registry, StageRecord

    store = str(xworld.store.root)
    out = tmp_path / "cli"
    res = runner.invoke(app, ["export", "mcap", "--dataset", "synth", "--split", "one",
                              "--out", str(out), "--store", store, "--detections", xworld.lidar])
    assert res.exit_code == 0, res.output
    assert "exported 1 scene(s) of synth/one" in res.output
    assert f"detections {xworld.lidar}:" in res.output
    res = runner.invoke(app, ["export", "mcap", "--dataset", "synth", "--split", "all",
                              "--out", str(tmp_path / "x.mcap"), "--store", store])
    assert res.exit_code == 2 and "expected one scene" in " ".join(res.output.split())
    res = runner.invoke(app, ["export", "mcap", "--out", str(tmp_path / "y"), "--store", store])
    assert res.exit_code == 2 and "--dataset" in res.output
    # --run: the run's dataset, evaluated split and entries of that split
    reg = Registry(xworld.store)
    reg.start_run("r-export-test", "test", "0" * 16, "{}")
    for stage, slot, key in (("detect", "detect:lidar:all", xworld.lidar),
                             ("detect", "detect:camera_2d:all", xworld.camera),
                             ("fuse", "fuse:mmlf", xworld.fused)):
        reg.add_stage("r-export-test", StageRecord(stage, slot, key, "computed", "new", 0.1, {}))
    reg.set_facts("r-export-test", dataset="synth", evaluate_split="all")
    sel = mx.run_selection(xworld.store, "r-export-test")
    assert sel.keys == (xworld.lidar, xworld.camera, xworld.fused)
    assert (sel.dataset, sel.split) == ("synth", "all")
    res = runner.invoke(app, ["export", "mcap", "--run", "r-export", "--out",
                              str(tmp_path / "run"), "--store", store])
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "run" / mx.MANIFEST).read_text())
    assert doc["detections"] == [xworld.lidar, xworld.camera, xworld.fused]
    assert doc["split"] == "all" and len(doc["files"]) == 2


def _mini(tmp_path: Path, tables: dict[str, list[dict[str, Any]]]) -> Dataset:
    root = tmp_path / "mini"
    (root / "v1.0-mini").mkdir(parents=True)
    for name, rows in tables.items():
        (root / "v1.0-mini" / f"{name}.json").write_text(json.dumps(rows))
    ingest_nuscenes(root, "v1.0-mini", tmp_path / "store", name="mini", sweeps=True)
    return Store(tmp_path / "store").open_dataset("mini")


def test_metadata_only_and_sweeps(tmp_path: Path, nusc_tables: Callable[[], Any]) -> None:
    ds = _mini(tmp_path, nusc_tables())
    res = mx.export_mcap(ds, "mini_val", tmp_path / "meta.mcap")
    assert res.metadata_only and res.missing_files == res.sensor_files == 9
    dec = read_mcap(tmp_path / "meta.mcap")
    topics = {c.topic for c in dec.summary.channels.values()}
    assert topics == {"/tf", "/cam_front/camera_info", mx.GT_TOPIC, "/cam_front/annotations"}
    sweeps = [r for r in ds.read("sweeps").to_pylist() if r["sample_token"] in {
        s["sample_token"] for s in ds.read("samples").to_pylist() if s["split"] == "mini_val"}]
    assert len(sweeps) == 3
    tf = {(t, us_of(m.timestamp)): m for t, m in dec.of("/tf") if m.parent_frame_id == "map"}
    for r in sweeps:  # a non-key frame's ego pose, at its own log time
        m = tf[(r["timestamp_us"] * 1000, r["timestamp_us"])]
        assert (m.translation.x, m.translation.y) == (r["ego_tx_m"], r["ego_ty_m"])
    cli = runner.invoke(app, ["export", "mcap", "--dataset", "mini", "--split", "mini_val",
                              "--out", str(tmp_path / "cli.mcap"), "--store",
                              str(tmp_path / "store")])
    assert cli.exit_code == 0, cli.output
    assert "metadata-only dataset" in " ".join(cli.output.split())
    # now with the LiDAR files (key frames and sweeps) but no image: clouds come back
    for r in ds.read("sensors").to_pylist() + ds.read("sweeps").to_pylist():
        if r["channel"] == "LIDAR_TOP":
            p = ds.dataroot / r["file_path"]
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(np.arange(10, dtype=np.float32).tobytes() * 4)  # 8 points
    res = mx.export_mcap(ds, "mini_val", tmp_path / "lidar.mcap")
    assert not res.metadata_only and res.missing_files == 3
    clouds = read_mcap(tmp_path / "lidar.mcap").of("/lidar_top")
    assert len(clouds) == 6
    assert sorted(t for t, _ in clouds) == sorted(
        [r["timestamp_us"] * 1000 for r in sweeps] + [
            s["timestamp_us"] * 1000 for s in ds.read("samples").to_pylist()
            if s["split"] == "mini_val"])
    bad = ds.dataroot / sweeps[0]["file_path"]
    bad.write_bytes(b"\0" * 21)
    with pytest.raises(InputError, match="20 bytes each") as err:
        mx.export_mcap(ds, "mini_val", tmp_path / "bad.mcap")
    assert str(bad) in str(err.value)
    assert not (tmp_path / "bad.mcap").exists()
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]


def test_detections_of_another_dataset(xworld: ExportWorld, tmp_path: Path,
                                       nusc_tables: Callable[[], Any]) -> None:
    ds = _mini(tmp_path, nusc_tables())
    store = Store(tmp_path / "store")
    (store.root / "detections").mkdir(exist_ok=True)
    shutil.copytree(xworld.store.root / "detections" / xworld.lidar,
                    store.root / "detections" / xworld.lidar)
    with pytest.raises(InputError, match="expected detections of dataset 'mini'") as err:
        mx.export_mcap(ds, "mini_val", tmp_path / "x.mcap", store=store,
                       detections=[xworld.lidar])
    assert xworld.lidar in str(err.value)
