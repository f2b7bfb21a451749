"""The fusion stage: fuse cached detections scene by scene into a new cache entry.

Each scene's fused detections are stored with their provenance beside them
(``scene=<token>/provenance.parquet``, :mod:`lt3d.fusion.provenance`: one row per LiDAR
detection, the suppressed ones included), and the entry's manifest records the score domain its
rules can give (:func:`lt3d.fusion.domain.fused_score_domain`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

from lt3d.detections.cache import (
    DEFAULT_SCORE_DOMAIN,
    CacheEntry,
    ComputeScene,
    DetectionCache,
    DetectorSpec,
    SceneOutput,
)
from lt3d.errors import InputError
from lt3d.fusion.api import fuse
from lt3d.fusion.domain import fused_score_domain
from lt3d.fusion.params import resolve_params
from lt3d.fusion.points import LIDAR_CHANNEL, load_points
from lt3d.fusion.provenance import SIDE_TABLES
from lt3d.io.groups import RowGroups, group_by_sample_scene, group_rows
from lt3d.io.store import Dataset, Store


def run_fuse(
    method: str,
    dataset: str,
    split: str,
    lidar_key: str,
    camera_key: str | None = None,
    store: Store | str | Path | None = None,
    *,
    params: dict[str, Any] | None = None,
    calibration: str | None = None,
    force: bool = False,
) -> CacheEntry:
    """Fuse the LiDAR entry ``lidar_key`` with the camera entry ``camera_key`` by ``method``.

    ``camera_key`` holds 2D detections for the late-fusion methods and camera-3D detections for
    ``mmf``. The result is a ``detections_3d`` cache entry whose key covers the method, its
    resolved parameters and both input keys (so a changed input or parameter re-fuses, and an
    unchanged one is ``cached``).

    ``calibration`` names a calibration artifact (:func:`lt3d.fusion.calibrate.calibrate`, by key
    or JSON path) of ``method``: its parameters are applied first, then ``params`` on top
    (per-class tables merged class by class).
    """
    store = store if isinstance(store, Store) else Store(store)
    spec, ds, split, compute, notes = fuse_job(method, dataset, split, lidar_key, camera_key,
                                               store, params=params, calibration=calibration)
    return DetectionCache(store).run(spec, ds, split, compute, notes=notes, force=force)


def check_entry_matches(entry: CacheEntry, dataset: Dataset, split: str, option: str) -> None:
    """Refuse an input entry computed on another dataset or split than the one fused.

    Fusing scene by scene, such an entry would give no detection in any scene: an empty (but
    valid-looking) fused entry.

    Raises:
        InputError: the entry's manifest ``dataset.name`` or ``split`` differs, naming the key
            (``--<option>``) and the field.
    """
    manifest = entry.manifest
    got_ds = (manifest.get("dataset") or {}).get("name")
    if got_ds != dataset.name:
        raise InputError(
            f"expected detections of dataset {dataset.name!r} (given to --{option}), got "
            f"detections of dataset {got_ds!r}",
            file=str(entry.path / "_manifest.json"), record=entry.key, field="dataset.name",
        )
    got_split = manifest.get("split")
    if got_split != split:
        raise InputError(
            f"expected detections of split {split!r} (given to --{option}), got detections of "
            f"split {got_split!r}; run the detector on {split!r} or fuse --split {got_split}",
            file=str(entry.path / "_manifest.json"), record=entry.key, field="split",
        )


def fuse_job(
    method: str,
    dataset: str,
    split: str,
    lidar_key: str,
    camera_key: str | None = None,
    store: Store | str | Path | None = None,
    *,
    params: dict[str, Any] | None = None,
    calibration: str | None = None,
) -> tuple[DetectorSpec, Dataset, str, ComputeScene, dict[str, Any]]:
    """What :func:`run_fuse` runs, for runners that fan the scenes out.

    Returns the fused entry's spec, the dataset, the split, the per-scene computation and the
    manifest notes.
    """
    store = store if isinstance(store, Store) else Store(store)
    ds = store.open_dataset(dataset)
    cache = DetectionCache(store)
    calibration_key = None
    if calibration is not None:
        from lt3d.fusion.calibrate import load_calibration

        cal = load_calibration(calibration, store)
        if cal.method != method:
            raise InputError(f"expected a calibration of {method!r}, got one of {cal.method!r}",
                             record=cal.key, field="calibration")
        merged: dict[str, Any] = cal.params
        for k, v in (params or {}).items():
            merged[k] = {**merged[k], **v} if isinstance(v, dict) and isinstance(
                merged.get(k), dict) else v
        params = merged
        calibration_key = cal.key
    resolved = resolve_params(method, params)
    lidar_entry = cache.get(lidar_key)
    if lidar_entry.table != "detections_3d":
        raise InputError(f"expected LiDAR 3D detections, got {lidar_entry.table}",
                         record=lidar_key, field="lidar")
    cam_entry = cache.get(camera_key) if camera_key else None
    for entry, option in ((lidar_entry, "lidar"), (cam_entry, "camera")):
        if entry is not None:
            check_entry_matches(entry, ds, split, option)
    lidar = cache.open(lidar_entry.key)
    camera = cache.open(cam_entry.key) if cam_entry else None
    sensors = ds.read("sensors")
    needs_points = resolved.needs_points
    is_camera = pc.field("modality") == "camera"
    # mmlf-3d (center_3d matching) also needs the LIDAR_TOP rows: poses and point files.
    sensors = sensors.filter(is_camera | (pc.field("channel") == LIDAR_CHANNEL)
                             if needs_points else is_camera)
    spec = DetectorSpec(
        name=f"fused-{method}",
        version=str(resolved.version),
        config={
            "method": method,
            "params": resolved.as_dict(),
            "lidar": lidar_entry.key,
            "camera": cam_entry.key if cam_entry else None,
        },
        taxonomy=lidar_entry.taxonomy,
        kind="3d",
        modality="lidar",
        side_tables=SIDE_TABLES,
    )

    grouped: list[tuple[RowGroups, RowGroups | None, RowGroups]] = []

    def by_scene() -> tuple[RowGroups, RowGroups | None, RowGroups]:
        # Grouped by scene once, on the first scene (lt3d.io.groups): each scene's rows are
        # those of filtering the whole table on it, in the same order, without a pass over
        # every row per scene.
        if not grouped:
            ds_samples = ds.read("samples", columns=["sample_token", "scene_token"])
            grouped.append((
                group_rows(lidar, lidar.column("scene_token")),
                group_rows(camera, camera.column("scene_token")) if camera is not None else None,
                group_by_sample_scene(sensors, ds_samples)))
        return grouped[0]

    def compute(scene: str) -> SceneOutput:
        lidar_by, camera_by, sensors_by = by_scene()
        lid = lidar_by.rows(scene)
        cam = camera_by.rows(scene) if camera_by is not None else None
        samples = lid.column("sample_token").unique()
        sens = sensors_by.rows(scene).filter(pc.field("sample_token").isin(samples))
        cam2d = cam if cam_entry is not None and cam_entry.table == "detections_2d" else None
        cam3d = cam if cam_entry is not None and cam_entry.table == "detections_3d" else None
        points = None
        if needs_points and cam2d is not None:
            with_dets = set(cam2d.column("sample_token").unique().to_pylist())
            tokens = sorted(str(t) for t in samples.to_pylist() if t in with_dets)
            points = load_points(ds.dataroot, sens, tokens)
        result = fuse(method, lid, cam2d, cam3d, sens, params, points=points)
        provenance = pa.concat_tables([result.provenance, result.suppressed])
        return SceneOutput(result.detections, {"provenance": provenance})

    domain = fused_score_domain(
        resolved, lidar_entry.score_domain,
        cam_entry.score_domain if cam_entry is not None else DEFAULT_SCORE_DOMAIN)
    notes = {"method": method, "lidar": lidar_entry.key,
             "camera": cam_entry.key if cam_entry else None,
             **({"calibration": calibration_key} if calibration_key else {}),
             "score_domain": domain}
    return spec, ds, split, compute, notes
