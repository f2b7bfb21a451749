"""The data files of lt3d.synth: categories.toml and the nuScenes rig."""

from __future__ import annotations

import copy
import importlib.util
import json
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lt3d.synth.catalog import load_catalog, parse_catalog
from lt3d.synth.geometry import quat_wxyz_to_matrix
from lt3d.synth.rig import CAMERA_CHANNELS, load_rig

REPO = Path(__file__).resolve().parents[3]


def _raw_catalog() -> dict[str, Any]:
    text = resources.files("lt3d.synth").joinpath("data/categories.toml").read_text("utf-8")
    return tomllib.loads(text)


def test_covers_the_23_raw_nuscenes_categories() -> None:
    taxonomy = resources.files("lt3d.taxonomy").joinpath("data/nuscenes-lt3d.toml")
    raw = tomllib.loads(taxonomy.read_text("utf-8"))["raw_categories"]
    catalog = load_catalog()
    assert len(raw) == 23
    assert list(catalog.categories) == sorted(raw)
    assert [c.index for c in catalog.categories.values()] == list(range(1, 24))


def test_frequencies_are_long_tailed_and_sizes_realistic() -> None:
    cats = load_catalog().categories
    total = sum(c.weight for c in cats.values())
    share = {n: c.weight / total for n, c in cats.items()}
    assert share["vehicle.car"] > 0.4
    assert 0.15 < share["human.pedestrian.adult"] < 0.25
    assert share["movable_object.barrier"] > 0.1 and share["movable_object.trafficcone"] > 0.05
    for rare in (
        "human.pedestrian.stroller",
        "human.pedestrian.personal_mobility",
        "human.pedestrian.police_officer",
        "human.pedestrian.child",
        "vehicle.emergency.ambulance",
        "vehicle.emergency.police",
        "movable_object.debris",
    ):
        assert share[rare] < 0.005, rare
        assert cats[rare].min_per_split >= 1
    w, length, h = cats["vehicle.car"].size_wlh_mean_m
    assert 1.8 < w < 2.1 and 4.3 < length < 4.9 and 1.5 < h < 1.9
    assert cats["human.pedestrian.child"].size_wlh_mean_m[2] < 1.4
    assert (
        cats["vehicle.bus.bendy"].size_wlh_mean_m[1] > cats["vehicle.bus.rigid"].size_wlh_mean_m[1]
    )


def test_siblings_look_different() -> None:
    """A camera detector can tell siblings apart by shape or colour."""
    catalog = load_catalog()
    cats = catalog.categories

    def look(name: str) -> tuple[str, frozenset[tuple[int, int, int]]]:
        cat = cats[name]
        colours = frozenset(c for slot in cat.palette.values() for c in slot)
        return cat.shape, colours

    peds = [
        "human.pedestrian.adult",
        "human.pedestrian.child",
        "human.pedestrian.police_officer",
        "human.pedestrian.construction_worker",
    ]
    torsos = [set(cats[n].palette["torso"]) for n in peds]
    for i in range(len(peds)):
        for j in range(i + 1, len(peds)):
            assert not torsos[i] & torsos[j], (peds[i], peds[j])
    car, ambulance, police = (
        look(n) for n in ("vehicle.car", "vehicle.emergency.ambulance", "vehicle.emergency.police")
    )
    assert len({car[0], ambulance[0], police[0]}) == 3


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["category"]["vehicle.car"].update(shape="blob"), "expected a known shape"),
        (
            lambda d: d["category"]["vehicle.car"]["behaviours"][0].update(zone="sky"),
            "zone: expected one of",
        ),
        (
            lambda d: d["category"]["vehicle.car"]["behaviours"][0].update(attribute="car.flying"),
            "expected a known attribute",
        ),
        (
            lambda d: d["shape"]["sedan"]["parts"][1].update(z=[0.1, 0.6]),
            "expected disjoint parts",
        ),
        (lambda d: d["shape"]["sedan"]["parts"][0].update(x=[-0.6, 0.5]), "expected x, y within"),
        (lambda d: d["category"]["vehicle.car"].update(group="swarm"), "group: expected one of"),
        (lambda d: d["colours"].update(tyre=[0, 0, 300]), r"expected \[r, g, b\]"),
        (lambda d: d["category"]["vehicle.car"]["palette"].pop("body"), "colour slot 'body'"),
    ],
    ids=["shape", "zone", "attribute", "overlap", "extent", "group", "rgb", "palette"],
)
def test_malformed_catalog_is_rejected(edit: Any, message: str) -> None:
    raw = copy.deepcopy(_raw_catalog())
    edit(raw)
    with pytest.raises(ValueError, match=message):
        parse_catalog(raw)


def test_rig_is_the_real_nuscenes_rig() -> None:
    rig = load_rig()
    assert rig.provenance["sample_token"] == "ca9a282c9e77460f8360f564131a8af5"
    assert rig.provenance["commit"] == "fe25f7a51d36e3702f961e198894580d83c4387b"
    assert "CC BY-NC-SA 4.0" in rig.provenance["licence"]
    assert tuple(c.channel for c in rig.cameras) == CAMERA_CHANNELS
    front = rig.cameras[0]
    assert front.channel == "CAM_FRONT"
    # CAM_FRONT of nuScenes log n015-2018-07-24-11-22-45+0800.
    np.testing.assert_allclose(front.translation_m, [1.70079, 0.01595, 1.51096], atol=1e-4)
    np.testing.assert_allclose(front.intrinsic[0, 0], 1266.4172, atol=1e-3)
    np.testing.assert_allclose(rig.lidar.translation_m, [0.94371, 0.0, 1.84023], atol=1e-4)
    for cam in rig.cameras:
        assert (cam.width_px, cam.height_px) == (1600, 900)
        assert -50_000 < cam.timestamp_offset_us <= 0
        # Camera optical axis (z) is horizontal in the ego frame.
        z_ego = quat_wxyz_to_matrix(np.asarray(cam.rotation_wxyz))[:, 2]
        assert abs(z_ego[2]) < 0.05


def _script() -> Any:
    spec = importlib.util.spec_from_file_location(
        "extract_nuscenes_rig", REPO / "scripts" / "extract_nuscenes_rig.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_extraction_script_quaternions() -> None:
    module = _script()
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        rot = quat_wxyz_to_matrix(q)
        back = np.asarray(module.quat_wxyz_from_rotation(rot.tolist()))
        assert back[0] >= 0
        np.testing.assert_allclose(quat_wxyz_to_matrix(back), rot, atol=1e-12)


def test_extraction_script_reproduces_the_committed_rig(tmp_path: Path) -> None:
    """An mmdet3d-style info file built from the committed rig extracts back to it."""
    rig_file = resources.files("lt3d.synth").joinpath("data/nuscenes_rig.json")
    committed = json.loads(rig_file.read_text("utf-8"))
    lidar_us = 1532402927647951

    def mat(rec: dict[str, Any]) -> list[list[float]]:
        m = np.eye(4)
        m[:3, :3] = quat_wxyz_to_matrix(np.asarray(rec["rotation_wxyz"]))
        m[:3, 3] = rec["translation_m"]
        return m.tolist()

    sensors = committed["sensors"]
    offsets = {cam: sensors[cam]["timestamp_offset_us"] for cam in CAMERA_CHANNELS}
    info = {
        "data_list": [
            {
                "lidar_points": {
                    "lidar_path": f"log__LIDAR_TOP__{lidar_us}.pcd.bin",
                    "lidar2ego": mat(sensors["LIDAR_TOP"]),
                },
                "images": {
                    cam: {
                        "img_path": f"log__{cam}__{lidar_us + offsets[cam]}.jpg",
                        "cam2img": sensors[cam]["camera_intrinsic"],
                        "cam2ego": mat(sensors[cam]),
                    }
                    for cam in CAMERA_CHANNELS
                },
            }
        ]
    }
    path = tmp_path / "info.json"
    path.write_text(json.dumps(info))
    got = _script().extract(path)
    assert got["provenance"] == committed["provenance"]
    assert set(got["sensors"]) == set(sensors)
    for name, rec in sensors.items():
        out = got["sensors"][name]
        assert out["modality"] == rec["modality"]
        np.testing.assert_allclose(out["translation_m"], rec["translation_m"], atol=1e-12)
        np.testing.assert_allclose(out["rotation_wxyz"], rec["rotation_wxyz"], atol=1e-12)
        assert out.get("timestamp_offset_us") == rec.get("timestamp_offset_us")
        assert out["camera_intrinsic"] == rec["camera_intrinsic"]
