"""The per-scene inputs a detector sees, read once from an ingested dataset."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.io.groups import RowGroups, group_by_sample_scene, group_rows
from lt3d.io.store import Dataset


@dataclass(frozen=True)
class SceneInputs:
    """One scene of a dataset.

    Attributes:
        scene_token: the scene.
        samples: the scene's samples (``samples`` columns), by time.
        annotations: the scene's GT (``annotations`` columns) with ``_sample`` (row of the sample
            in ``samples``) and ``ego_dist_m`` (BEV distance to the ego at the key frame).
        cameras: the scene's key-frame camera records (``sensors`` columns), with ``_sample``.
        lidar: the scene's key-frame LiDAR records (``sensors`` columns), then its LiDAR
            sweeps (``sweeps`` rows, when the dataset has them), for the learned detectors.
    """

    scene_token: str
    samples: pa.Table
    annotations: pa.Table
    cameras: pa.Table
    lidar: pa.Table | None = None


def scene_seed(seed: int, scene_token: str) -> np.random.Generator:
    """A random stream that depends only on the seed and the scene (not on the order of runs)."""
    h = int.from_bytes(hashlib.sha256(scene_token.encode()).digest()[:8], "little")
    return np.random.default_rng([seed, h])


@dataclass(frozen=True)
class _SceneTables:
    key: tuple[str, str]
    samples: RowGroups
    annotations: RowGroups
    cameras: RowGroups
    lidar: RowGroups | None = None


#: The last dataset's tables grouped by scene: a stage computing many scenes reads each table
#: once, not once per scene (which made a stage's time grow with scenes x rows).
_TABLES: list[_SceneTables] = []


def _scene_tables(dataset: Dataset) -> _SceneTables:
    key = (str(dataset.path.resolve()), dataset.fingerprint)
    if _TABLES and _TABLES[0].key == key:
        return _TABLES[0]
    _TABLES.clear()  # one dataset at a time: memory stays bounded by one set of tables
    samples = dataset.read("samples")
    annotations = dataset.read("annotations")
    sensors = dataset.read("sensors")
    cams = sensors.filter(pc.field("modality") == "camera")
    lidar = sensors.filter(pc.field("modality") == "lidar")
    if int(dataset.manifest.get("counts", {}).get("sweeps", 0)):
        sweeps = dataset.read("sweeps")
        lidar = pa.concat_tables([lidar, sweeps.filter(pc.field("modality") == "lidar")])
    tables = _SceneTables(key, group_rows(samples, samples.column("scene_token")),
                          group_rows(annotations, annotations.column("scene_token")),
                          group_by_sample_scene(cams, samples),
                          group_by_sample_scene(lidar, samples))
    _TABLES.append(tables)
    return tables


def load_scene(dataset: Dataset, scene_token: str) -> SceneInputs:
    """Read one scene's samples, annotations and camera records.

    The dataset's tables are read once and grouped by scene (:func:`_scene_tables`): the rows
    are those of filtering each table on the scene, in the same order.
    """
    tables = _scene_tables(dataset)
    samples = tables.samples.rows(scene_token).sort_by("sample_index")
    tokens = samples.column("sample_token")
    ann = tables.annotations.rows(scene_token)
    pos = pc.index_in(ann.column("sample_token"), value_set=tokens)
    ann = ann.append_column("_sample", pos)
    s = pos.to_numpy(zero_copy_only=False).astype(np.int64) if ann.num_rows else np.zeros(0, int)
    ex = samples.column("ego_tx_m").to_numpy()[s] if ann.num_rows else np.zeros(0)
    ey = samples.column("ego_ty_m").to_numpy()[s] if ann.num_rows else np.zeros(0)
    dx = ann.column("tx_m").to_numpy() - ex
    dy = ann.column("ty_m").to_numpy() - ey
    ann = ann.append_column("ego_dist_m", pa.array(np.sqrt(dx * dx + dy * dy)))
    cams = tables.cameras.rows(scene_token)
    cams = cams.append_column("_sample", pc.index_in(cams.column("sample_token"), value_set=tokens))
    lidar = tables.lidar.rows(scene_token) if tables.lidar is not None else None
    return SceneInputs(scene_token, samples, ann, cams, lidar)
