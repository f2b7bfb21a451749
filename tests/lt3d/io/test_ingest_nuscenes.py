from __future__ import annotations

import json
import logging
import math
import shutil
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lt3d.data import SplitLists, load_splits
from lt3d.errors import InputError, UnknownName
from lt3d.io.ingest.nuscenes import box_velocity, ingest_nuscenes
from lt3d.io.store import Store

FIXTURES = Path(__file__).parents[2] / "fixtures"
Tables = dict[str, list[dict[str, Any]]]


def _write(root: Path, tables: Tables, version: str = "v1.0-mini") -> Path:
    folder = root / version
    folder.mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (folder / f"{name}.json").write_text(json.dumps(rows, indent=0))
    return root


def _assert_store_clean(store: Path) -> None:
    ds = store / "datasets"
    assert not ds.exists() or [p.name for p in ds.iterdir()] == []


# -- the happy path ---------------------------------------------------------------------
def test_minimal_tables(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    root = _write(tmp_path / "src", nusc_tables())
    res = ingest_nuscenes(root, "v1.0-mini", tmp_path / "store", sweeps=True)
    assert res.name == "nuscenes-v1.0-mini"
    assert res.counts == {"samples": 6, "scenes": 2, "sensors": 12, "sweeps": 6,
                          "annotations": 10}
    assert res.warnings == {}
    ds = Store(tmp_path / "store").open_dataset(res.name)
    scenes = ds.read("scenes").to_pylist()
    assert [(s["scene_name"], s["split"]) for s in scenes] == [
        ("scene-0061", "mini_train"), ("scene-0103", "mini_val")]
    official = load_splits("nuscenes").splits
    assert scenes[0]["splits"] == [k for k, v in official.items() if "scene-0061" in v]
    assert "train" in scenes[0]["splits"] and "mini_train" in scenes[0]["splits"]
    assert scenes[1]["splits"] == ["val", "mini_val"]
    samples = ds.read("samples").to_pylist()
    assert [s["sample_index"] for s in samples] == [0, 1, 2, 0, 1, 2]
    assert samples[1]["ego_tx_m"] == 105.0 and samples[1]["prev"] == samples[0]["sample_token"]
    assert samples[0]["prev"] is None and samples[2]["next"] is None
    sensors = ds.read("sensors").to_pylist()
    cam = next(s for s in sensors if s["channel"] == "CAM_FRONT")
    assert cam["camera_intrinsic"] == [1266.4, 0.0, 816.3, 0.0, 1266.4, 491.5, 0.0, 0.0, 1.0]
    assert (cam["width_px"], cam["height_px"], cam["sensor_qw"]) == (1600, 900, 0.5)
    lidar = next(s for s in sensors if s["channel"] == "LIDAR_TOP")
    assert lidar["camera_intrinsic"] is None and lidar["width_px"] is None
    sweeps = ds.read("sweeps").to_pylist()
    assert all(not s["is_key_frame"] for s in sweeps)
    assert sweeps[0]["prev"] == lidar["sample_data_token"]
    ann = ds.read("annotations").to_pylist()
    assert [a["table_index"] for a in ann] == list(range(10))
    car = ann[0]
    assert (car["raw_category"], car["class_nuscenes_lt3d"], car["class_nuscenes_detection"]) == (
        "vehicle.car", "car", "car")
    # nuScenes size is [w, l, h]; lt3d names them.
    assert (car["width_m"], car["length_m"], car["height_m"]) == (1.9, 4.5, 1.6)
    assert car["attribute_name"] == "vehicle.moving"
    assert car["attribute_names"] == ["vehicle.moving"]
    assert car["visibility_level"] == "v80-100"
    adult = next(a for a in ann if a["raw_category"] == "human.pedestrian.adult")
    assert adult["class_nuscenes_detection"] == "pedestrian" and adult["attribute_name"] is None
    assert math.isnan(adult["vx_m_per_s"])  # no neighbours
    rack = next(a for a in ann if a["raw_category"] == "static_object.bicycle_rack")
    assert rack["class_nuscenes_lt3d"] is None and rack["num_lidar_pts"] == 0


def test_key_frames_only_by_default(
    tmp_path: Path, nusc_tables: Callable[[], Tables]
) -> None:
    tables = nusc_tables()
    root = _write(tmp_path / "src", tables)
    res = ingest_nuscenes(root, "v1.0-mini", tmp_path / "store")
    assert res.counts["sweeps"] == 0 and res.counts["sensors"] == 12
    ds = Store(tmp_path / "store").open_dataset(res.name)
    assert ds.manifest["sweeps_ingested"] is False
    assert "dangling_pointers" not in res.warnings  # key frames pointing to sweeps is fine
    with_sweeps = ingest_nuscenes(root, "v1.0-mini", tmp_path / "s2", sweeps=True)
    a = Store(tmp_path / "s2").open_dataset(with_sweeps.name).read("sensors")
    assert a.equals(ds.read("sensors"))  # the key frames do not depend on the option


def test_velocity_exactly_as_devkit(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    tables = nusc_tables()
    # Irregular times: scene 0 sample 2 comes 2.0 s after sample 1 (centred diff allowed up to
    # 3 s; the one-sided difference at the last annotation is over 1.5 s and is NaN).
    tables["sample"][2]["timestamp"] = tables["sample"][1]["timestamp"] + 2_000_000
    root = _write(tmp_path / "src", tables)
    ds = Store(tmp_path / "s").open_dataset(ingest_nuscenes(root, "v1.0-mini", tmp_path / "s").name)
    ann = ds.read("annotations").to_pylist()
    ts = [s["timestamp"] for s in tables["sample"][:3]]
    xs = [a["translation"] for a in tables["sample_annotation"][:3]]

    def devkit(first: int, last: int) -> tuple[float, float]:
        # nuscenes-devkit box_velocity: seconds first, then the difference
        dt = 1e-6 * ts[last] - 1e-6 * ts[first]
        return ((xs[last][0] - xs[first][0]) / dt, (xs[last][1] - xs[first][1]) / dt)

    assert (ann[0]["vx_m_per_s"], ann[0]["vy_m_per_s"]) == devkit(0, 1)  # bit-exact
    assert (ann[1]["vx_m_per_s"], ann[1]["vy_m_per_s"]) == devkit(0, 2)  # 2.5 s <= 3 s
    assert math.isnan(ann[2]["vx_m_per_s"]) and math.isnan(ann[2]["vy_m_per_s"])  # 2 s > 1.5 s
    assert abs(ann[0]["vx_m_per_s"] - 10.0) < 1e-6


def test_box_velocity_vectorised_rules() -> None:
    trans = np.array([[0.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0], [7.0, 7, 0]])
    t_us = np.array([0.0, 1e6, 2e6, 5e6])
    prev = np.array([-1, 0, 1, -1])
    nxt = np.array([1, 2, -1, -1])
    v = box_velocity(trans, t_us, prev, nxt)
    assert v[0].tolist() == [1.0, 0.0]  # (1 - 0) / 1
    assert v[1].tolist() == [1.5, 0.0]  # (3 - 0) / 2, centred
    assert v[2].tolist() == [2.0, 0.0]  # (3 - 1) / 1
    assert np.isnan(v[3]).all()  # alone


def test_deterministic_bytes(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    root = _write(tmp_path / "src", nusc_tables())
    a = ingest_nuscenes(root, "v1.0-mini", tmp_path / "a")
    b = ingest_nuscenes(root, "v1.0-mini", tmp_path / "b")
    assert a.fingerprint == b.fingerprint
    files = sorted(a.path.iterdir())
    assert [f.name for f in files if f.name.startswith(".")] == [".files.json"]  # times inside
    for f in files:
        if not f.name.startswith("."):
            assert f.read_bytes() == (b.path / f.name).read_bytes(), f.name


def test_reingest_replaces_and_failure_keeps_old(
    tmp_path: Path, nusc_tables: Callable[[], Tables]
) -> None:
    tables = nusc_tables()
    root = _write(tmp_path / "src", tables)
    store = tmp_path / "store"
    first = ingest_nuscenes(root, "v1.0-mini", store)
    tables["sample"][0]["scene_token"] = "nope"
    _write(root, tables)
    with pytest.raises(InputError):
        ingest_nuscenes(root, "v1.0-mini", store)
    kept = Store(store).open_dataset(first.name)
    assert kept.fingerprint == first.fingerprint
    assert [p.name for p in (store / "datasets").iterdir()] == [first.name]


def test_check_files(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    tables = nusc_tables()
    root = _write(tmp_path / "src", tables)
    with pytest.raises(InputError, match=r"18 sensor file\(s\) missing") as exc:
        ingest_nuscenes(root, "v1.0-mini", tmp_path / "s", check_files=True, sweeps=True)
    assert exc.value.field == "filename"
    _assert_store_clean(tmp_path / "s")
    for sd in tables["sample_data"]:
        (root / sd["filename"]).parent.mkdir(parents=True, exist_ok=True)
        (root / sd["filename"]).write_bytes(b"")
    ingest_nuscenes(root, "v1.0-mini", tmp_path / "s", check_files=True, sweeps=True)
    # A symlink that leaves the root is refused even though the file exists.
    outside = tmp_path / "outside.bin"
    outside.write_bytes(b"x")
    link = root / tables["sample_data"][0]["filename"]
    link.unlink()
    link.symlink_to(outside)
    with pytest.raises(InputError, match="resolves outside the dataset root"):
        ingest_nuscenes(root, "v1.0-mini", tmp_path / "s2", check_files=True)
    # Only the ingested files are checked: a missing sweep does not matter without sweeps.
    link.unlink()
    link.write_bytes(b"")
    (root / tables["sample_data"][2]["filename"]).unlink()  # a sweep
    ingest_nuscenes(root, "v1.0-mini", tmp_path / "s3", check_files=True)


# -- tolerated defects ------------------------------------------------------------------
def test_dangling_pointers_end_chains(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    tables = nusc_tables()
    tables["sample_annotation"][1]["next"] = "f" * 32  # middle car annotation of scene 0
    tables["sample"][0]["next"] = "e" * 32
    tables["instance"][0]["last_annotation_token"] = "d" * 32
    root = _write(tmp_path / "src", tables)
    res = ingest_nuscenes(root, "v1.0-mini", tmp_path / "s")
    assert res.warnings["dangling_pointers"] == {
        "sample.next": 1, "sample_annotation.next": 1, "instance.last_annotation_token": 1}
    ann = Store(tmp_path / "s").open_dataset(res.name).read("annotations").to_pylist()
    assert ann[1]["next"] is None
    # The chain ends at annotation 1: its velocity is the one-sided difference to annotation 0.
    assert abs(ann[1]["vx_m_per_s"] - 10.0) < 1e-6


def test_unknown_category_kept_with_null_class(
    tmp_path: Path, nusc_tables: Callable[[], Tables]
) -> None:
    tables = nusc_tables()
    tables["category"][1]["name"] = "human.pedestrian.astronaut"
    res = ingest_nuscenes(_write(tmp_path / "src", tables), "v1.0-mini", tmp_path / "s")
    assert res.warnings["unknown_categories"] == {"human.pedestrian.astronaut": 2}
    ann = Store(tmp_path / "s").open_dataset(res.name).read("annotations").to_pylist()
    astro = [a for a in ann if a["raw_category"] == "human.pedestrian.astronaut"]
    assert len(astro) == 2 and all(a["class_nuscenes_lt3d"] is None for a in astro)


# -- bad input: a clear error, nothing written ------------------------------------------
def _set(table: str, i: int, field: str, value: Any) -> Callable[[Tables], None]:
    def f(t: Tables) -> None:
        t[table][i][field] = value

    return f


def _dup(t: Tables) -> None:
    t["sample_annotation"][4]["token"] = t["sample_annotation"][0]["token"]


def _drop(t: Tables) -> None:
    del t["sample"][0]["scene_token"]


BAD_CASES: list[tuple[str, Callable[[Tables], None], str, int | None, str | None, str]] = [
    ("sample->scene", _set("sample", 0, "scene_token", "x" * 32), "sample.json", 0,
     "scene_token", "no scene record"),
    ("sample_data->sample", _set("sample_data", 1, "sample_token", "x" * 32),
     "sample_data.json", 1, "sample_token", "no sample record"),
    ("sample_data->ego_pose", _set("sample_data", 0, "ego_pose_token", "x" * 32),
     "sample_data.json", 0, "ego_pose_token", "no ego_pose record"),
    ("sample_data->calibrated_sensor", _set("sample_data", 3, "calibrated_sensor_token", "x"),
     "sample_data.json", 3, "calibrated_sensor_token", "no calibrated_sensor record"),
    ("annotation->sample", _set("sample_annotation", 3, "sample_token", "x"),
     "sample_annotation.json", 3, "sample_token", "no sample record"),
    ("annotation->instance", _set("sample_annotation", 0, "instance_token", "x"),
     "sample_annotation.json", 0, "instance_token", "no instance record"),
    ("instance->category", _set("instance", 1, "category_token", "x"), "instance.json", 1,
     "category_token", "no category record"),
    ("annotation->attribute", _set("sample_annotation", 0, "attribute_tokens", ["zz"]),
     "sample_annotation.json", 0, "attribute_tokens", "no attribute record"),
    ("nan-translation", _set("sample_annotation", 2, "translation", [1.0, float("nan"), 2.0]),
     "sample_annotation.json", 2, "translation", "expected 3 finite numbers"),
    ("short-translation", _set("ego_pose", 0, "translation", [1.0, 2.0]), "ego_pose.json", 0,
     "translation", "expected 3 finite numbers"),
    ("non-unit-quaternion", _set("ego_pose", 3, "rotation", [0.9, 0.1, 0.0, 0.0]),
     "ego_pose.json", 3, "rotation", "expected a unit quaternion"),
    ("zero-quaternion", _set("sample_annotation", 1, "rotation", [0.0, 0.0, 0.0, 0.0]),
     "sample_annotation.json", 1, "rotation", "expected a unit quaternion"),
    ("negative-size", _set("sample_annotation", 1, "size", [1.0, -4.0, 1.5]),
     "sample_annotation.json", 1, "size", "expected positive sizes"),
    ("duplicate-token", _dup, "sample_annotation.json", 0, "token", "duplicate token"),
    ("missing-field", _drop, "sample.json", 0, "scene_token", "missing or null"),
    ("path-escapes-root", _set("sample_data", 4, "filename", "samples/../../etc/passwd"),
     "sample_data.json", 4, "filename", "stay inside the dataset root"),
    ("absolute-path", _set("sample_data", 0, "filename", "/etc/passwd"), "sample_data.json", 0,
     "filename", "stay inside the dataset root"),
    ("bad-intrinsic", _set("calibrated_sensor", 1, "camera_intrinsic", [[1.0, 0.0], [0.0]]),
     "calibrated_sensor.json", 1, "camera_intrinsic", "3x3 matrix"),
    ("wrong-type", _set("sample", 2, "timestamp", "yesterday"), "sample.json", 2, "timestamp",
     "expected double, got str"),
]


@pytest.mark.parametrize(
    ("mutate", "file", "row", "field", "message"),
    [c[1:] for c in BAD_CASES],
    ids=[c[0] for c in BAD_CASES],
)
def test_bad_input(
    tmp_path: Path,
    nusc_tables: Callable[[], Tables],
    mutate: Callable[[Tables], None],
    file: str,
    row: int | None,
    field: str | None,
    message: str,
) -> None:
    tables = nusc_tables()
    table = file.removesuffix(".json")
    token = tables[table][row]["token"] if row is not None else None
    mutate(tables)
    root = _write(tmp_path / "src", tables)
    with pytest.raises(InputError, match=message) as exc:
        ingest_nuscenes(root, "v1.0-mini", tmp_path / "store")
    err = exc.value
    assert err.file is not None and err.file.endswith(file)
    assert err.record == token
    assert err.field == field
    assert token in str(err) and repr(field)[1:-1] in str(err)
    _assert_store_clean(tmp_path / "store")


def test_malformed_json(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    root = _write(tmp_path / "src", nusc_tables())
    p = root / "v1.0-mini" / "sample.json"
    p.write_text(p.read_text()[:-40])
    with pytest.raises(InputError, match=r"sample\.json: malformed JSON at line \d+ column"):
        ingest_nuscenes(root, "v1.0-mini", tmp_path / "store")
    _assert_store_clean(tmp_path / "store")


def test_not_an_array(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    root = _write(tmp_path / "src", nusc_tables())
    (root / "v1.0-mini" / "scene.json").write_text('{"token": "a"}')
    with pytest.raises(InputError, match="expected a JSON array of records, got dict"):
        ingest_nuscenes(root, "v1.0-mini", tmp_path / "store")


def test_missing_table(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    root = _write(tmp_path / "src", nusc_tables())
    (root / "v1.0-mini" / "instance.json").unlink()
    with pytest.raises(InputError, match=r"instance\.json: missing table instance\.json"):
        ingest_nuscenes(root, "v1.0-mini", tmp_path / "store")
    _assert_store_clean(tmp_path / "store")
    with pytest.raises(InputError, match=r"no table folder 'v1\.0-trainval'"):
        ingest_nuscenes(root, "v1.0-trainval", tmp_path / "store")


# -- real data --------------------------------------------------------------------------
LYFT = FIXTURES / "lyft_v1.01"
LYFT_SCENE = "host-a101-lidar0-1240710366399037786-1240710391298976894"


def _lyft_raw_counts(table_dir: Path) -> Counter[str]:
    """Annotations per raw category, from the tables (annotation -> instance -> category)."""
    raw = {t: json.loads((table_dir / f"{t}.json").read_text())
           for t in ("sample_annotation", "instance", "category")}
    cat = {c["token"]: c["name"] for c in raw["category"]}
    inst = {i["token"]: cat[i["category_token"]] for i in raw["instance"]}
    return Counter(inst[a["instance_token"]] for a in raw["sample_annotation"])


def _class_counts(ann: list[dict[str, Any]], col: str) -> Counter[str | None]:
    return Counter(a[col] for a in ann)


def test_lyft_tables(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Real, truncated Lyft tables in the nuScenes schema (tests/fixtures/README.md)."""
    src = LYFT
    with caplog.at_level(logging.WARNING, logger="lt3d.io.ingest.nuscenes"):
        res = ingest_nuscenes(src, "v1.01-train", tmp_path / "s", sweeps=True)
    assert res.counts == {"samples": 1, "scenes": 1, "sensors": 10, "sweeps": 0,
                          "annotations": 4}
    # Truncated export: every chain pointer dangles.
    assert res.warnings["dangling_pointers"]["sample_annotation.prev"] == 4
    assert res.warnings["dangling_pointers"]["sample_data.next"] == 10
    assert res.warnings["fractional_timestamps_rounded"] == {"sample": 1, "sample_data": 3}
    # The version picks the lyft map: every category is a Lyft one, and the cars have a class.
    assert res.raw_taxonomy == "lyft" and "unknown_categories" not in res.warnings
    # lt3d has no Lyft split lists: the scene is in no split, and that is said.
    assert res.warnings["scenes_without_split"] == 1
    assert "1 of 1 scene(s) in no split" in caplog.text and "--splits" in caplog.text
    ds = Store(tmp_path / "s").open_dataset(res.name)
    assert ds.manifest["raw_taxonomy"] == "lyft"
    assert ds.manifest["warnings"]["scenes_without_split"] == 1
    ann = ds.read("annotations").to_pylist()
    assert _lyft_raw_counts(src / "v1.01-train") == Counter({"car": 4})  # the fixture's tables
    assert _class_counts(ann, "raw_category") == Counter({"car": 4})
    assert _class_counts(ann, "class_nuscenes_lt3d") == Counter({"car": 4})
    assert _class_counts(ann, "class_nuscenes_detection") == Counter({"car": 4})
    raw = {t: json.loads((src / "v1.01-train" / f"{t}.json").read_text())
           for t in ("sample_data", "ego_pose", "calibrated_sensor", "sample_annotation")}
    ego = {e["token"]: e for e in raw["ego_pose"]}
    cal = {c["token"]: c for c in raw["calibrated_sensor"]}
    sensors = ds.read("sensors").to_pylist()
    assert len({s["channel"] for s in sensors}) == 10
    for s, sd in zip(sensors, raw["sample_data"], strict=True):
        e, c = ego[sd["ego_pose_token"]], cal[sd["calibrated_sensor_token"]]
        assert [s["ego_tx_m"], s["ego_ty_m"], s["ego_tz_m"]] == e["translation"]
        assert [s["sensor_qw"], s["sensor_qx"], s["sensor_qy"], s["sensor_qz"]] == c["rotation"]
        assert s["timestamp_us"] == round(sd["timestamp"])
        assert s["file_path"] == sd["filename"]
    ann = ds.read("annotations").to_pylist()
    for a, r in zip(ann, raw["sample_annotation"], strict=True):
        assert [a["tx_m"], a["ty_m"], a["tz_m"]] == r["translation"]
        assert [a["width_m"], a["length_m"], a["height_m"]] == r["size"]
        assert a["num_lidar_pts"] == r["num_lidar_pts"]
        assert math.isnan(a["vx_m_per_s"])  # neighbours not in the export
    samples = ds.read("samples").to_pylist()
    assert samples[0]["lidar_token"] is not None and samples[0]["split"] is None


def test_lyft_every_category_mapped(tmp_path: Path) -> None:
    """The fixture's 4 instances re-pointed at other real Lyft categories of its table."""
    src = tmp_path / "lyft"
    shutil.copytree(LYFT, src)
    tables = src / "v1.01-train"
    cats = {c["name"]: c["token"] for c in json.loads((tables / "category.json").read_text())}
    inst = json.loads((tables / "instance.json").read_text())
    names = ["pedestrian", "other_vehicle", "animal", "emergency_vehicle"]
    for i, name in zip(inst, names, strict=True):
        i["category_token"] = cats[name]
    (tables / "instance.json").write_text(json.dumps(inst))
    res = ingest_nuscenes(src, "v1.01-train", tmp_path / "s")
    assert "unknown_categories" not in res.warnings
    ann = Store(tmp_path / "s").open_dataset(res.name).read("annotations").to_pylist()
    raw = _lyft_raw_counts(tables)
    assert sum(raw.values()) == 4 and set(raw) == set(names)
    assert _class_counts(ann, "raw_category") == raw
    # lyft.toml: pedestrian -> adult / pedestrian; emergency_vehicle -> itself / no class;
    # other_vehicle and animal -> no class.
    assert _class_counts(ann, "class_nuscenes_lt3d") == Counter(
        {"adult": raw["pedestrian"], "emergency_vehicle": raw["emergency_vehicle"],
         None: raw["other_vehicle"] + raw["animal"]})
    assert _class_counts(ann, "class_nuscenes_detection") == Counter(
        {"pedestrian": raw["pedestrian"],
         None: raw["other_vehicle"] + raw["animal"] + raw["emergency_vehicle"]})


def test_taxonomy_named(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    # Naming nuscenes for Lyft tables reads their categories as nuScenes ones: none is known.
    res = ingest_nuscenes(LYFT, "v1.01-train", tmp_path / "s", taxonomy="nuscenes")
    assert res.raw_taxonomy == "nuscenes" and res.warnings["unknown_categories"] == {"car": 4}
    ann = Store(tmp_path / "s").open_dataset(res.name).read("annotations").to_pylist()
    assert _class_counts(ann, "class_nuscenes_lt3d") == Counter({None: 4})
    # And lyft for nuScenes tables reads theirs as Lyft ones.
    root = _write(tmp_path / "src", nusc_tables())
    res = ingest_nuscenes(root, "v1.0-mini", tmp_path / "s", name="mini", taxonomy="lyft")
    assert res.warnings["unknown_categories"] == {
        "human.pedestrian.adult": 2, "static_object.bicycle_rack": 2, "vehicle.car": 6}
    with pytest.raises(UnknownName, match="unknown raw taxonomy 'kitti'"):
        ingest_nuscenes(root, "v1.0-mini", tmp_path / "s2", taxonomy="kitti")
    with pytest.raises(UnknownName, match="no category map maps av2"):
        ingest_nuscenes(root, "v1.0-mini", tmp_path / "s2", taxonomy="av2")
    _assert_store_clean(tmp_path / "s2")


def test_scenes_in_no_split_warn(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    # A split list naming the Lyft scene (mmdetection3d's Lyft val.txt, as in the fixture).
    val = (LYFT / "val.txt").read_text().split()
    assert val == [LYFT_SCENE]
    splits = SplitLists.from_doc({"splits": {"val": val}})
    res = ingest_nuscenes(LYFT, "v1.01-train", tmp_path / "s", splits=splits)
    assert "scenes_without_split" not in res.warnings
    scene = Store(tmp_path / "s").open_dataset(res.name).read("scenes").to_pylist()[0]
    assert (scene["scene_name"], scene["split"], scene["splits"]) == (LYFT_SCENE, "val", ["val"])
    # Lists that miss it: warned as well.
    other = SplitLists.from_doc({"splits": {"val": ["host-a000"]}})
    res = ingest_nuscenes(LYFT, "v1.01-train", tmp_path / "s", name="other", splits=other)
    assert res.warnings["scenes_without_split"] == 1
    # A nuScenes version whose official lists do not name one of its scenes.
    tables = nusc_tables()
    tables["scene"][1]["name"] = "scene-9999"
    res = ingest_nuscenes(_write(tmp_path / "src", tables), "v1.0-mini", tmp_path / "s")
    assert res.warnings == {"scenes_without_split": 1}
    ds = Store(tmp_path / "s").open_dataset(res.name)
    assert ds.manifest["warnings"] == {"scenes_without_split": 1}
    assert [s["split"] for s in ds.read("scenes").to_pylist()] == ["mini_train", None]


def _quat_to_matrix(q: list[float]) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def test_real_nuscenes_sample(tmp_path: Path) -> None:
    """The real nuScenes key frame ca9a282c... (scene-0061): poses, calibration and 69 boxes."""
    src = FIXTURES / "nuscenes_sample"
    res = ingest_nuscenes(src, "v1.0-mini", tmp_path / "s")
    assert res.counts["annotations"] == 69 and res.counts["sensors"] == 7
    ds = Store(tmp_path / "s").open_dataset(res.name)
    sample = ds.read("samples").to_pylist()[0]
    assert sample["sample_token"] == "ca9a282c9e77460f8360f564131a8af5"
    assert sample["timestamp_us"] == 1532402927647951 and sample["split"] == "mini_train"
    sensors = {s["channel"]: s for s in ds.read("sensors").to_pylist()}
    assert sensors["CAM_FRONT"]["sample_data_token"] == "e3d495d4ac534d54b321f50006683844"
    k = np.array(sensors["CAM_FRONT"]["camera_intrinsic"]).reshape(3, 3)
    assert k[0, 0] == 1266.417203046554 and k[1, 2] == 491.50706579294757
    assert sensors["CAM_FRONT"]["file_path"].startswith("samples/CAM_FRONT/n015-2018-07-24")
    # Known extrinsics of the real CAM_FRONT (cam2ego of the mmdet3d info), to float32 precision.
    cam = sensors["CAM_FRONT"]
    r = _quat_to_matrix([cam["sensor_qw"], cam["sensor_qx"], cam["sensor_qy"], cam["sensor_qz"]])
    assert np.allclose(r[:, 2], [0.99996793, 0.0056801485, -0.0056413338], atol=1e-6)
    assert np.allclose([cam["sensor_tx_m"], cam["sensor_ty_m"], cam["sensor_tz_m"]],
                       [1.70079124, 0.01594563, 1.51095760], atol=1e-7)
    ann = ds.read("annotations").to_pylist()
    counts: dict[str | None, int] = {}
    for a in ann:
        counts[a["class_nuscenes_detection"]] = counts.get(a["class_nuscenes_detection"], 0) + 1
    assert counts == {"pedestrian": 30, "barrier": 22, "car": 8, "traffic_cone": 3, "truck": 2,
                      "bicycle": 1, "bus": 1, "construction_vehicle": 1, None: 1}
    assert sum(a["num_lidar_pts"] for a in ann) == 1009  # the fixture README's total


def test_store_names_are_checked(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    root = _write(tmp_path / "src", nusc_tables())
    with pytest.raises(InputError, match="dataset name"):
        ingest_nuscenes(root, "v1.0-mini", tmp_path / "s", name="../evil")
    shutil.rmtree(tmp_path / "src")
