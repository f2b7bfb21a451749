"""The simulated detectors' background false positives take their class's typical size."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lt3d.detectors import get_detector
from lt3d.detectors.scene import load_scene
from lt3d.detectors.sim import _class_sizes
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.store import Store
from lt3d.synth import generate
from lt3d.synth.catalog import load_catalog
from lt3d.taxonomy import load_taxonomy

CLASSES = load_taxonomy("nuscenes-lt3d").classes


def _lwh(raw: str) -> list[float]:
    w, length, h = load_catalog().categories[raw].size_wlh_mean_m
    return [length, w, h]


def test_class_sizes_are_the_catalog_means() -> None:
    sizes = _class_sizes()
    assert sizes.shape == (len(CLASSES), 3) and not sizes.flags.writeable
    assert sizes is _class_sizes()  # computed once
    by = dict(zip(CLASSES, sizes.tolist(), strict=True))
    # One raw category: its synthetic mean size, (w, l, h) -> (l, w, h).
    for cls, raw in (("car", "vehicle.car"), ("adult", "human.pedestrian.adult"),
                     ("traffic_cone", "movable_object.trafficcone"),
                     ("barrier", "movable_object.barrier"), ("trailer", "vehicle.trailer")):
        assert by[cls] == _lwh(raw), cls
    # Two: their mean weighted by the catalog's sampling weights.
    cats = load_catalog().categories
    wb, wr = cats["vehicle.bus.bendy"].weight, cats["vehicle.bus.rigid"].weight
    bus = (wb * np.array(_lwh("vehicle.bus.bendy")) + wr * np.array(_lwh("vehicle.bus.rigid")))
    assert by["bus"] == pytest.approx((bus / (wb + wr)).tolist(), rel=1e-12)
    # Every class its own size (was one 1 x 1 x 1.5 m box for all 18).
    assert len({tuple(s) for s in sizes.tolist()}) == len(CLASSES)
    assert by["bus"][0] > by["car"][0] > by["bicycle"][0] > by["adult"][0]


@pytest.mark.parametrize("name", ["sim-lidar", "sim-camera-3d"])
def test_background_false_positives_have_class_sizes(tmp_path: Path, name: str) -> None:
    summary = generate(tmp_path / "world", scenes=2, samples_per_scene=3, seed=5)
    ingest_nuscenes(tmp_path / "world", summary["version"], tmp_path / "store", name="w")
    ds = Store(tmp_path / "store").open_dataset("w")
    reg = get_detector(name)
    scene = load_scene(ds, ds.read("scenes").column("scene_token")[0].as_py())
    out = reg.run(scene, ds.dataroot, 0, reg.params({"background_fp_per_sample": 8.0}))
    assert out.equals(reg.run(scene, ds.dataroot, 0, reg.params(
        {"background_fp_per_sample": 8.0})))  # deterministic
    cls = np.array([CLASSES.index(c) for c in out.column("class_name").to_pylist()])
    lwh = np.column_stack([out.column(c).to_numpy() for c in ("length_m", "width_m",
                                                             "height_m")])
    # Background boxes are the ones at their class's typical size exactly (the others are
    # GT sizes with noise); there are some, of several classes, each at its own size.
    background = np.all(lwh == _class_sizes()[cls], axis=1)
    assert background.sum() >= 8
    assert len(set(cls[background].tolist())) >= 2
    assert len({tuple(r) for r in lwh[background].tolist()}) == len(set(cls[background].tolist()))
