"""Fixtures of the detection-stage tests: a small synthetic dataset and detection builders."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lt3d.data import SplitLists
from lt3d.detections.lookup import camera_images, dataset_samples
from lt3d.detections.tables import Detections2D, Detections3D
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.store import Dataset, Store
from lt3d.synth import generate


@dataclass(frozen=True)
class World:
    """The synthetic dataset: 3 scenes x 2 samples x 6 cameras.

    Splits: ``all`` (every scene), ``one`` (the first scene only).
    """

    store_root: Path
    dataset: Dataset
    scenes: list[str]  # scene tokens, scene-table order
    samples: list[str]  # sample tokens, sample-table order
    sample_scene: dict[str, str]
    images: list[dict[str, Any]]  # camera images: sample_data_token, sample_token, channel, path

    def copy_into(self, root: Path) -> Store:
        """A store at ``root`` holding a copy of the dataset (for CLI tests)."""
        dst = root / "datasets" / self.dataset.name
        shutil.copytree(self.dataset.path, dst)
        return Store(root)


@pytest.fixture(scope="session")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    base = tmp_path_factory.mktemp("detections_world")
    summary = generate(base / "synth", scenes=3, samples_per_scene=2, seed=0)
    version = summary["version"]
    names = [s["name"] for s in json.loads((base / "synth" / version / "scene.json").read_text())]
    splits = SplitLists("test", "test splits", {"all": tuple(names), "one": (names[0],)}, {})
    ingest_nuscenes(base / "synth", version, base / "store", name="synth", splits=splits)
    ds = Store(base / "store").open_dataset("synth")
    samples = dataset_samples(ds, "all")
    scenes = ds.read("scenes").column("scene_token").to_pylist()
    return World(
        store_root=base / "store",
        dataset=ds,
        scenes=scenes,
        samples=samples.column("sample_token").to_pylist(),
        sample_scene=dict(zip(samples.column("sample_token").to_pylist(),
                              samples.column("scene_token").to_pylist(), strict=True)),
        images=camera_images(ds).to_pylist(),
    )


CLASSES = ("car", "adult", "barrier", "truck", "traffic_cone")


def _dets3d(world: World, samples: list[str], per_sample: int, seed: int) -> Detections3D:
    rng = np.random.default_rng(seed)
    tokens = [s for s in samples for _ in range(per_sample)]
    n = len(tokens)
    yaw = rng.uniform(-np.pi, np.pi, n)
    vel = rng.normal(0.0, 3.0, (n, 2))
    vel[::4] = np.nan  # some boxes without a velocity
    attrs: list[str | None] = [["vehicle.moving", None, "pedestrian.standing"][i % 3]
                               for i in range(n)]
    return Detections3D.from_columns(
        "nuscenes-lt3d",
        sample_token=tokens,
        scene_token=[world.sample_scene[t] for t in tokens],
        class_name=[CLASSES[i % len(CLASSES)] for i in range(n)],
        score=rng.uniform(0.0, 1.0, n),
        tx_m=rng.uniform(-50, 50, n) + 600.0, ty_m=rng.uniform(-50, 50, n) + 1600.0,
        tz_m=rng.uniform(0, 2, n),
        length_m=rng.uniform(0.5, 5, n), width_m=rng.uniform(0.5, 3, n),
        height_m=rng.uniform(0.5, 3, n),
        qw=np.cos(yaw / 2), qx=np.zeros(n), qy=np.zeros(n), qz=np.sin(yaw / 2),
        vx_m_per_s=vel[:, 0], vy_m_per_s=vel[:, 1],
        attribute_name=attrs,
    )


def _dets2d(world: World, images: list[dict[str, Any]], per_image: int, seed: int) -> Detections2D:
    rng = np.random.default_rng(seed)
    rows = [im for im in images for _ in range(per_image)]
    n = len(rows)
    x1 = rng.uniform(0, 1500, n)
    y1 = rng.uniform(0, 800, n)
    return Detections2D.from_columns(
        "nuscenes-lt3d",
        sample_token=[r["sample_token"] for r in rows],
        scene_token=[world.sample_scene[r["sample_token"]] for r in rows],
        sample_data_token=[r["sample_data_token"] for r in rows],
        channel=[r["channel"] for r in rows],
        class_name=[CLASSES[i % len(CLASSES)] for i in range(n)],
        score=rng.uniform(0.2, 1.0, n),
        x1_px=x1, y1_px=y1, x2_px=x1 + rng.uniform(1, 100, n), y2_px=y1 + rng.uniform(1, 100, n),
    )


@pytest.fixture
def make_3d(world: World) -> Callable[..., Detections3D]:
    """``make_3d(samples=None, per_sample=3, seed=0)``: random valid 3D detections."""

    def make(samples: list[str] | None = None, per_sample: int = 3, seed: int = 0) -> Detections3D:
        return _dets3d(world, world.samples if samples is None else samples, per_sample, seed)

    return make


@pytest.fixture
def make_2d(world: World) -> Callable[..., Detections2D]:
    """``make_2d(images=None, per_image=2, seed=0)``: random valid 2D detections."""

    def make(images: list[dict[str, Any]] | None = None, per_image: int = 2,
             seed: int = 0) -> Detections2D:
        return _dets2d(world, world.images if images is None else images, per_image, seed)

    return make


@pytest.fixture
def submission(world: World) -> Callable[..., dict[str, Any]]:
    """``submission(per_sample=2)``: a valid nuScenes submission dict over split ``all``."""

    def make(per_sample: int = 2) -> dict[str, Any]:
        results: dict[str, list[dict[str, Any]]] = {}
        for k, token in enumerate(world.samples):
            results[token] = [
                {"sample_token": token, "translation": [600.0 + i, 1600.5, 1.25 * k],
                 "size": [1.9, 4.5, 1.6], "rotation": [0.0, 0.0, 0.0, 1.0],
                 "velocity": [0.5 * i, float("nan") if i == 1 else -1.0],
                 "detection_name": CLASSES[(k + i) % len(CLASSES)],
                 "detection_score": 0.9 - 0.1 * i,
                 "attribute_name": "vehicle.parked" if i % 2 == 0 else ""}
                for i in range(per_sample)
            ]
        results[world.samples[-1]] = []  # a sample without detections
        return {"meta": {"use_lidar": True, "use_camera": False}, "results": results}

    return make
