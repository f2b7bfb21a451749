"""The detection stage: run a registered detector over a split, scene by scene, into the cache."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa

from lt3d.detections.cache import CacheEntry, DetectionCache, DetectorSpec
from lt3d.detectors.registry import get_detector
from lt3d.detectors.scene import load_scene
from lt3d.detectors.sim import detector_params, taxonomy_of_dataset
from lt3d.io.store import Store


def run_detector(
    name: str,
    dataset: str,
    split: str,
    store: Store | str | Path | None = None,
    *,
    seed: int = 0,
    overrides: dict[str, Any] | None = None,
    on_scene: Callable[[str], None] | None = None,
    force: bool = False,
) -> CacheEntry:
    """Run detector ``name`` on ``split`` of ``dataset``; return its cache entry.

    The cache key covers the detector's name, profile version, parameters (with ``overrides``),
    seed and the dataset's fingerprint and split: a second run with the same inputs computes
    nothing; an interrupted run resumes with the missing scenes; ``force`` recomputes it.
    """
    store = store if isinstance(store, Store) else Store(store)
    ds = store.open_dataset(dataset)
    reg = get_detector(name)
    taxonomy = taxonomy_of_dataset(ds)
    params, version = detector_params(reg, overrides, taxonomy)
    weights, key_params = reg.identity(params) if reg.identity is not None else (None, params)
    spec = DetectorSpec(
        name=name,
        version=version,
        config={"params": key_params, "seed": seed, "simulated": reg.simulated},
        weights=weights,
        taxonomy=taxonomy,
        kind="3d" if reg.table == "detections_3d" else "2d",
        modality="lidar" if reg.modality == "lidar" else "camera",
    )

    def compute(scene_token: str) -> pa.Table:
        table = reg.run(load_scene(ds, scene_token), ds.dataroot, seed, params)
        if on_scene is not None:
            on_scene(scene_token)
        return table

    return DetectionCache(store).run(
        spec, ds, split, compute,
        notes={"simulated": reg.simulated, "description": reg.description,
               # the registered detectors give probabilities (the cache's default domain)
               "score_domain": getattr(reg, "score_domain", "[0, 1]")}, force=force,
    )
