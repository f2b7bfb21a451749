"""The synthetic world's tables follow the nuScenes v1.0 schema and are referentially intact."""

from __future__ import annotations

import json
import re
from collections import Counter
from typing import Any

import numpy as np
import pytest

from lt3d.synth import SUMMARY_FILE

TINY = {"scenes": 2, "samples_per_scene": 3, "seed": 0}  # as the tiny_world fixture
World = Any

HEX32 = re.compile(r"^[0-9a-f]{32}$")
FIELDS = {
    "attribute": {"token", "name", "description"},
    "calibrated_sensor": {"token", "sensor_token", "translation", "rotation", "camera_intrinsic"},
    "category": {"token", "name", "description", "index"},
    "ego_pose": {"token", "timestamp", "rotation", "translation"},
    "instance": {
        "token",
        "category_token",
        "nbr_annotations",
        "first_annotation_token",
        "last_annotation_token",
    },
    "log": {"token", "logfile", "vehicle", "date_captured", "location"},
    "map": {"token", "category", "filename", "log_tokens"},
    "sample": {"token", "timestamp", "prev", "next", "scene_token"},
    "sample_annotation": {
        "token",
        "sample_token",
        "instance_token",
        "visibility_token",
        "attribute_tokens",
        "translation",
        "size",
        "rotation",
        "prev",
        "next",
        "num_lidar_pts",
        "num_radar_pts",
    },
    "sample_data": {
        "token",
        "sample_token",
        "ego_pose_token",
        "calibrated_sensor_token",
        "timestamp",
        "fileformat",
        "is_key_frame",
        "height",
        "width",
        "filename",
        "prev",
        "next",
    },
    "scene": {
        "token",
        "log_token",
        "nbr_samples",
        "first_sample_token",
        "last_sample_token",
        "name",
        "description",
    },
    "sensor": {"token", "channel", "modality"},
    "visibility": {"token", "level", "description"},
}
REFS = [
    ("calibrated_sensor", "sensor_token", "sensor"),
    ("instance", "category_token", "category"),
    ("instance", "first_annotation_token", "sample_annotation"),
    ("instance", "last_annotation_token", "sample_annotation"),
    ("sample", "scene_token", "scene"),
    ("sample_annotation", "sample_token", "sample"),
    ("sample_annotation", "instance_token", "instance"),
    ("sample_annotation", "visibility_token", "visibility"),
    ("sample_data", "sample_token", "sample"),
    ("sample_data", "ego_pose_token", "ego_pose"),
    ("sample_data", "calibrated_sensor_token", "calibrated_sensor"),
    ("scene", "log_token", "log"),
    ("scene", "first_sample_token", "sample"),
    ("scene", "last_sample_token", "sample"),
]
CHANNELS = {
    "LIDAR_TOP",
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
}


def test_all_13_tables_with_the_v1_fields(tiny_world: World) -> None:
    assert set(tiny_world.tables) == set(FIELDS)
    for table, fields in FIELDS.items():
        records = tiny_world.tables[table]
        assert records, table
        for r in records:
            assert set(r) == fields, (table, set(r) ^ fields)


def test_tokens_unique_and_hex(tiny_world: World) -> None:
    for table, records in tiny_world.tables.items():
        tokens = [r["token"] for r in records]
        assert len(set(tokens)) == len(tokens), table
        if table != "visibility":
            assert all(HEX32.match(t) for t in tokens), table
    assert [v["token"] for v in tiny_world.tables["visibility"]] == ["1", "2", "3", "4"]
    assert [v["level"] for v in tiny_world.tables["visibility"]] == [
        "v0-40",
        "v40-60",
        "v60-80",
        "v80-100",
    ]


@pytest.mark.parametrize(("table", "field", "target"), REFS, ids=[f"{t}.{f}" for t, f, _ in REFS])
def test_references_resolve(tiny_world: World, table: str, field: str, target: str) -> None:
    known = tiny_world.index(target)
    for r in tiny_world.tables[table]:
        assert r[field] in known, (table, r["token"], field)


def test_attributes_maps_and_logs(tiny_world: World) -> None:
    attrs = tiny_world.index("attribute")
    names = {a["name"] for a in attrs.values()}
    assert names == {
        "vehicle.moving",
        "vehicle.parked",
        "vehicle.stopped",
        "pedestrian.moving",
        "pedestrian.standing",
        "pedestrian.sitting_lying_down",
        "cycle.with_rider",
        "cycle.without_rider",
    }
    for ann in tiny_world.tables["sample_annotation"]:
        assert len(ann["attribute_tokens"]) <= 1
        assert all(t in attrs for t in ann["attribute_tokens"])
    map_of_log = {}
    for m in tiny_world.tables["map"]:
        assert m["category"] == "semantic_prior"
        assert re.match(r"^maps/[0-9a-f]{32}\.png$", m["filename"])
        assert (tiny_world.root / m["filename"]).is_file()
        for log_token in m["log_tokens"]:
            map_of_log[log_token] = m["token"]
    for log in tiny_world.tables["log"]:
        assert log["token"] in map_of_log
        assert re.match(r"^n0\d\d-\d{4}-\d\d-\d\d-\d\d-\d\d-\d\d[+-]\d{4}$", log["logfile"])
        assert log["vehicle"] == log["logfile"][:4]
        assert log["date_captured"] == log["logfile"][5:15]


def test_sensors_and_calibration(tiny_world: World) -> None:
    sensors = tiny_world.index("sensor")
    assert {s["channel"] for s in sensors.values()} == CHANNELS
    for cs in tiny_world.tables["calibrated_sensor"]:
        sensor = sensors[cs["sensor_token"]]
        assert len(cs["translation"]) == 3
        assert len(cs["rotation"]) == 4
        assert np.isclose(np.linalg.norm(cs["rotation"]), 1.0)
        if sensor["modality"] == "camera":
            k = np.asarray(cs["camera_intrinsic"])
            assert k.shape == (3, 3)
            assert k[2, 2] == 1.0 and k[0, 0] > 500  # CAM_BACK is the widest, f ~ 809 px
        else:
            assert sensor["modality"] == "lidar"
            assert cs["camera_intrinsic"] == []


def test_scene_and_sample_chains(tiny_world: World) -> None:
    samples = tiny_world.index("sample")
    scenes = tiny_world.tables["scene"]
    assert len(scenes) == TINY["scenes"]
    for scene in scenes:
        chain = [scene["first_sample_token"]]
        assert samples[chain[0]]["prev"] == ""
        while samples[chain[-1]]["next"]:
            nxt = samples[chain[-1]]["next"]
            assert samples[nxt]["prev"] == chain[-1]
            chain.append(nxt)
        assert chain[-1] == scene["last_sample_token"]
        assert len(chain) == scene["nbr_samples"] == TINY["samples_per_scene"]
        stamps = [samples[t]["timestamp"] for t in chain]
        assert all(isinstance(t, int) for t in stamps)
        gaps = np.diff(stamps)
        assert np.all((gaps > 490_000) & (gaps < 510_000))  # 2 Hz keyframes
        assert all(samples[t]["scene_token"] == scene["token"] for t in chain)


def test_sample_data_per_channel(tiny_world: World) -> None:
    sd = tiny_world.index("sample_data")
    cs = tiny_world.index("calibrated_sensor")
    sensors = tiny_world.index("sensor")
    poses = tiny_world.index("ego_pose")
    samples = tiny_world.index("sample")
    per_sample: dict[str, dict[str, dict]] = {}
    for rec in sd.values():
        channel = sensors[cs[rec["calibrated_sensor_token"]]["sensor_token"]]["channel"]
        per_sample.setdefault(rec["sample_token"], {})[channel] = rec
        assert rec["is_key_frame"] is True
        assert rec["filename"].startswith(f"samples/{channel}/")
        assert (tiny_world.root / rec["filename"]).is_file()
        assert poses[rec["ego_pose_token"]]["timestamp"] == rec["timestamp"]
        for link in ("prev", "next"):
            if rec[link]:
                other = sd[rec[link]]
                assert other["calibrated_sensor_token"] == rec["calibrated_sensor_token"]
        if channel == "LIDAR_TOP":
            assert (rec["fileformat"], rec["width"], rec["height"]) == ("pcd", 0, 0)
            assert rec["filename"].endswith(".pcd.bin")
        else:
            assert (rec["fileformat"], rec["width"], rec["height"]) == ("jpg", 1600, 900)
    assert set(per_sample) == set(samples)
    for token, recs in per_sample.items():
        assert set(recs) == CHANNELS
        lidar_ts = recs["LIDAR_TOP"]["timestamp"]
        assert lidar_ts == samples[token]["timestamp"]
        for channel, rec in recs.items():
            assert abs(rec["timestamp"] - lidar_ts) < 60_000, channel  # cameras staggered
    # Each channel's chain walks the whole scene in time order.
    starts = [r for r in sd.values() if r["prev"] == ""]
    assert len(starts) == TINY["scenes"] * len(CHANNELS)
    for rec in starts:
        n, cur = 1, rec
        while cur["next"]:
            nxt = sd[cur["next"]]
            assert nxt["prev"] == cur["token"] and nxt["timestamp"] > cur["timestamp"]
            cur, n = nxt, n + 1
        assert n == TINY["samples_per_scene"]


def test_instances_and_annotation_chains(tiny_world: World) -> None:
    anns = tiny_world.index("sample_annotation")
    samples = tiny_world.index("sample")
    per_instance = Counter(a["instance_token"] for a in anns.values())
    for inst in tiny_world.tables["instance"]:
        cur = anns[inst["first_annotation_token"]]
        assert cur["prev"] == ""
        chain = [cur]
        while cur["next"]:
            nxt = anns[cur["next"]]
            assert nxt["prev"] == cur["token"]
            # consecutive keyframes of the same scene
            assert samples[cur["sample_token"]]["next"] == nxt["sample_token"]
            chain.append(nxt)
            cur = nxt
        assert cur["token"] == inst["last_annotation_token"]
        assert len(chain) == inst["nbr_annotations"] == per_instance[inst["token"]]
        assert all(a["instance_token"] == inst["token"] for a in chain)
        assert len({tuple(a["size"]) for a in chain}) == 1
    for a in anns.values():
        w, length, h = a["size"]
        assert 0.2 < w < 4.0 and 0.3 < length < 25.0 and 0.2 < h < 5.0
        assert np.isclose(a["translation"][2], h / 2)
        assert np.isclose(np.linalg.norm(a["rotation"]), 1.0)
        assert a["rotation"][1] == 0.0 and a["rotation"][2] == 0.0
        assert a["num_radar_pts"] == 0 and a["num_lidar_pts"] >= 0


def test_categories_are_the_23_raw_ones(tiny_world: World) -> None:
    names = [c["name"] for c in tiny_world.tables["category"]]
    assert len(names) == 23 and names == sorted(names)
    assert [c["index"] for c in tiny_world.tables["category"]] == list(range(1, 24))


def test_summary_file(tiny_world: World) -> None:
    on_disk = json.loads((tiny_world.root / SUMMARY_FILE).read_text())
    assert on_disk == tiny_world.summary
    s = tiny_world.summary
    assert s["simulated"] is True
    assert s["version"] == "v1.0-mini"
    assert s["seed"] == TINY["seed"]
    assert s["parameters"]["scenes"] == TINY["scenes"]
    for table, records in tiny_world.tables.items():
        assert s["counts"]["tables"][table] == len(records)
    assert set(s["splits"]) == {"mini_train", "mini_val"}
    assert sum(s["counts"]["instances_per_category"].values()) == len(tiny_world.tables["instance"])
    assert sum(s["counts"]["annotations_per_category"].values()) == len(
        tiny_world.tables["sample_annotation"]
    )
    names = {sc["name"] for sc in tiny_world.tables["scene"]}
    assert names == {n for split in s["splits"].values() for n in split["scenes"]}
