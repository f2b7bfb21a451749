"""Detection-stage entry points: import a detections file into the cache, export an entry.

An import is a cache run whose detector is the file: its key holds the format, the SHA-256 of
the file (of every ``*.txt`` file, for a folder), of the image list, the category mapping, the
taxonomy and the modality, so importing the same file twice computes nothing, and importing a
changed file makes a new entry. The file is parsed and fully validated before anything is
written: a bad file leaves the cache as it was.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from lt3d.detections.cache import CacheEntry, DetectionCache, DetectorSpec
from lt3d.detections.formats import (
    FORMATS,
    default_categories,
    default_meta,
    read_coco,
    read_nusc,
    read_txt,
    write_coco,
    write_nusc,
)
from lt3d.detections.tables import Detections2D, Detections3D
from lt3d.errors import InputError
from lt3d.io.store import Dataset, file_digest


def source_digest(path: Path) -> str:
    """SHA-256 of a file, or of a folder's ``*.txt`` files (names and digests, sorted)."""
    try:
        if path.is_dir():
            h = hashlib.sha256()
            for p in sorted(path.glob("*.txt")):
                h.update(f"{p.name}:{file_digest(p)}\n".encode())
            return h.hexdigest()
        return file_digest(path)
    except OSError as exc:
        raise InputError(f"cannot read detections: {exc.strerror}", file=str(path)) from None


def import_spec(
    fmt: str,
    path: Path,
    name: str,
    *,
    version: str = "import",
    modality: str | None = None,
    taxonomy: str = "nuscenes-lt3d",
    image_list: Path | None = None,
    categories: Mapping[int, str] | None = None,
) -> DetectorSpec:
    """The detector spec of an import (see the module docstring).

    Raises:
        InputError: an unknown format, or a modality the format cannot have.
    """
    if fmt not in FORMATS:
        raise InputError(f"expected a format of {list(FORMATS)}, got {fmt!r}", field="format")
    kind = "3d" if fmt == "nusc" else "2d"
    modality = modality or ("lidar" if kind == "3d" else "camera")
    if kind == "2d" and modality != "camera":
        raise InputError(
            f"expected modality 'camera' for {fmt} (2D) detections, got {modality!r}",
            field="modality",
        )
    if fmt == "nusc" and (image_list is not None or categories is not None):
        raise InputError(
            "expected no image list or categories for nusc detections",
            field="image_list/categories",
        )
    config: dict[str, Any] = {"format": fmt, "source_sha256": source_digest(path)}
    if image_list is not None:
        config["image_list_sha256"] = source_digest(image_list)
    if kind == "2d":
        cats = (
            categories
            if categories is not None
            else default_categories(taxonomy, 1 if fmt == "coco" else 0)
        )
        config["categories"] = {str(k): v for k, v in sorted(cats.items())}
    try:
        return DetectorSpec(
            name=name,
            version=version,
            config=config,
            taxonomy=taxonomy,
            kind=kind,
            modality=modality,
        )
    except ValueError as exc:
        raise InputError(str(exc)) from None


def import_detections(
    cache: DetectionCache,
    fmt: str,
    path: str | Path,
    dataset: Dataset,
    split: str,
    name: str,
    *,
    version: str = "import",
    modality: str | None = None,
    taxonomy: str = "nuscenes-lt3d",
    image_list: str | Path | None = None,
    categories: Mapping[int, str] | None = None,
) -> CacheEntry:
    """Import a detections file (``nusc``, ``coco`` or ``txt``) into the cache.

    Args:
        cache: the detection cache.
        fmt: ``nusc`` (nuScenes submission JSON, 3D), ``coco`` (COCO results JSON, 2D) or
            ``txt`` (the reference per-image text files, 2D; ``path`` is their folder).
        path: the file (folder for ``txt``).
        dataset: the dataset the detections are of.
        split: the split their samples are in.
        name: the detector name (prefixes the key).
        version: the detector version.
        modality: ``lidar`` or ``camera``; default ``lidar`` for nusc, ``camera`` otherwise.
        taxonomy: the taxonomy of the classes.
        image_list: for ``coco``: an image list mapping image ids to images.
        categories: for ``coco``/``txt``: category id -> class name (default the taxonomy's
            classes from 1 for COCO, from 0 for txt).

    Returns:
        The cache entry (``cached`` if this file was imported before with the same options).

    Raises:
        InputError: bad input, naming the file, the record and the field; nothing is cached.
    """
    path = Path(path)
    il = Path(image_list) if image_list is not None else None
    if il is not None and fmt != "coco":
        raise InputError(f"expected no image list for {fmt} detections", field="image_list")
    spec = import_spec(
        fmt,
        path,
        name,
        version=version,
        modality=modality,
        taxonomy=taxonomy,
        image_list=il,
        categories=categories,
    )
    notes = {"source": str(path.resolve()), "format": fmt}
    if il is not None:
        notes["image_list"] = str(il.resolve())
    key = cache.key(spec, dataset, split)
    if cache.has(key):
        return cache.run(spec, dataset, split, _nothing, notes=notes)
    cats = {int(k): v for k, v in spec.config.get("categories", {}).items()}
    dets: Detections3D | Detections2D
    if fmt == "nusc":
        dets = read_nusc(path, dataset, split, taxonomy)
    elif fmt == "coco":
        dets = read_coco(path, dataset, split, taxonomy, image_list=il, categories=cats)
    else:
        dets = read_txt(path, dataset, split, taxonomy, categories=cats)
    by_scene = _rows_by_scene(dets)
    empty = np.zeros(0, dtype=np.int64)
    return cache.run(
        spec, dataset, split, lambda scene: dets.take(by_scene.get(scene, empty)), notes=notes
    )


def _nothing(scene: str) -> Detections3D:  # pragma: no cover - only called on a cache miss
    raise RuntimeError(f"scene {scene}: the entry is committed; nothing to compute")


def _rows_by_scene(dets: Detections3D | Detections2D) -> dict[str, Any]:
    enc = dets.scene_token.dictionary_encode()
    codes = np.asarray(enc.indices.to_numpy(zero_copy_only=False), dtype=np.int64)
    order = np.argsort(codes, kind="stable")
    bounds = np.searchsorted(codes[order], np.arange(len(enc.dictionary) + 1))
    return {
        scene: order[bounds[i] : bounds[i + 1]]
        for i, scene in enumerate(enc.dictionary.to_pylist())
    }


def export_detections(
    cache: DetectionCache,
    key: str,
    fmt: str,
    out: str | Path,
    *,
    dataset: Dataset | None = None,
    categories: Mapping[int, str] | None = None,
) -> Path:
    """Export a cache entry to a nuScenes submission (3D) or COCO results (2D) file.

    Args:
        cache: the detection cache.
        key: the entry's key (or a unique prefix).
        fmt: ``nusc`` or ``coco``.
        out: the output file (written atomically).
        dataset: the dataset; default the entry's dataset, opened from the cache's store.
        categories: for ``coco``: category id -> class name (default: the import's category
            list for an entry imported from COCO, else the taxonomy's classes from 1).

    Raises:
        InputError: a format the entry's kind cannot be written in, or a dataset whose
            fingerprint is not the entry's.
        UnknownName: no such entry or dataset.
    """
    entry = cache.get(key)
    ds = (
        dataset
        if dataset is not None
        else cache.store.open_dataset(entry.manifest["dataset"]["name"])
    )
    want_fp = entry.manifest["inputs"]["dataset_fingerprint"]
    if ds.fingerprint != want_fp:
        raise InputError(
            f"expected dataset fingerprint {want_fp[:12]}..., got {ds.fingerprint[:12]}... "
            f"(dataset {ds.name!r} changed since the detections were stored)",
            file=str(entry.path),
            field="dataset",
        )
    dets = cache.detections(entry.key)
    if fmt == "nusc":
        if not isinstance(dets, Detections3D):
            raise InputError(
                "expected 3D detections for the nusc format, got 2D",
                file=str(entry.path),
                field="format",
            )
        modality = entry.manifest["inputs"]["detector"]["modality"]
        return write_nusc(dets, out, ds, entry.manifest["split"], meta=default_meta(modality))
    if fmt == "coco":
        if not isinstance(dets, Detections2D):
            raise InputError(
                "expected 2D detections for the coco format, got 3D",
                file=str(entry.path),
                field="format",
            )
        config = entry.manifest["inputs"]["detector"]["config"]
        if categories is None and config.get("format") == "coco" and "categories" in config:
            categories = {int(k): v for k, v in config["categories"].items()}
        return write_coco(dets, out, ds, categories=categories)
    raise InputError(f"expected an export format of ['nusc', 'coco'], got {fmt!r}", field="format")
