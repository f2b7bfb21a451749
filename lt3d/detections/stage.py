"""Detection-stage entry points: import a detections file into the cache, export an entry.

An import is a cache run whose detector is the file: its key holds the format, the SHA-256 of
the file (of every ``*.txt`` file, for a folder), of the image list, the category mapping, the
taxonomy and the modality, so importing the same file twice computes nothing, and importing a
changed file makes a new entry. The file is parsed and fully validated before anything is
written: a bad file leaves the cache as it was.

Score domain. An import records where its scores may lie (the manifest's ``score_domain``) as
its format says (:data:`FORMAT_SCORE_DOMAINS`): a nuScenes submission's ``detection_score`` is
in [0, 1], the reference text files hold probabilities, COCO results bound no score (raw
margins are COCO results too). ``score_domain=`` declares another one; it is then part of the
key. A nuScenes import also records the file's ``meta`` flags (``notes["submission_meta"]``),
which its exports keep.

An export writes an entry as a nuScenes submission (3D) or COCO results (2D), in the entry's
taxonomy or translated to another one (``taxonomy=``, e.g. ``nuscenes-detection``: the official
10 classes, so that the official tools and ``lt3d evaluate --preset nuscenes`` take the file):
each class maps through its raw categories (:func:`lt3d.taxonomy.class_translation`, the
translation ``lt3d evaluate KEY`` applies), and a detection whose class has no counterpart is
dropped and counted (:class:`ExportResult`). A submission's ``meta`` flags say what the
detections were computed from (:func:`submission_meta`): the entry's modality, the flags an
imported file declared, and for a fused entry those of its inputs.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from lt3d.detections.cache import SCORE_DOMAINS, CacheEntry, DetectionCache, DetectorSpec
from lt3d.detections.formats import (
    FORMATS,
    META_FLAGS,
    default_categories,
    read_av2,
    read_coco,
    read_nusc_file,
    read_txt,
    write_av2,
    write_coco,
    write_nusc,
)
from lt3d.detections.tables import Detections2D, Detections3D
from lt3d.errors import InputError, UnknownName
from lt3d.io.store import Dataset, file_digest
from lt3d.taxonomy import class_translation, load_taxonomy

#: The score domain each import format gives its scores (module docstring).
FORMAT_SCORE_DOMAINS = {"nusc": "[0, 1]", "coco": "real", "txt": "[0, 1]", "av2": "[0, 1]"}
#: The 3D import formats (the others are 2D).
FORMATS_3D = ("nusc", "av2")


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
    kind = "3d" if fmt in FORMATS_3D else "2d"
    modality = modality or ("lidar" if kind == "3d" else "camera")
    if kind == "2d" and modality != "camera":
        raise InputError(
            f"expected modality 'camera' for {fmt} (2D) detections, got {modality!r}",
            field="modality",
        )
    if fmt in FORMATS_3D and (image_list is not None or categories is not None):
        raise InputError(
            f"expected no image list or categories for {fmt} detections",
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
    score_domain: str | None = None,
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
        score_domain: where the scores lie, one of :data:`~lt3d.detections.cache.SCORE_DOMAINS`
            (default: the format's, :data:`FORMAT_SCORE_DOMAINS`); given, it enters the key.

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
    if score_domain is not None:
        if score_domain not in SCORE_DOMAINS:
            raise InputError(f"expected a score domain of {list(SCORE_DOMAINS)}, got "
                             f"{score_domain!r}", field="score_domain")
        spec = replace(spec, config={**spec.config, "score_domain": score_domain})
    notes: dict[str, Any] = {
        "source": str(path.resolve()), "format": fmt,
        "score_domain": score_domain or FORMAT_SCORE_DOMAINS.get(fmt, "[0, 1]"),
    }
    if il is not None:
        notes["image_list"] = str(il.resolve())
    key = cache.key(spec, dataset, split)
    if cache.has(key):
        return cache.run(spec, dataset, split, _nothing, notes=notes)
    cats = {int(k): v for k, v in spec.config.get("categories", {}).items()}
    dets: Detections3D | Detections2D
    if fmt == "nusc":
        sub = read_nusc_file(path, dataset, split, taxonomy)
        dets = sub.detections
        flags = {k: v for k, v in (sub.meta if isinstance(sub.meta, dict) else {}).items()
                 if k in META_FLAGS and isinstance(v, bool)}
        notes["submission_meta"] = flags
    elif fmt == "av2":
        dets = read_av2(path, dataset, split, taxonomy)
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


@dataclass(frozen=True)
class ExportResult:
    """What an export wrote.

    Attributes:
        path: the file written.
        format: ``nusc`` or ``coco``.
        rows: detections written.
        taxonomy: the taxonomy of the written classes.
        source_taxonomy: the entry's taxonomy.
        written: detections written per class (of ``taxonomy``).
        dropped: detections dropped per class of the entry (no counterpart in ``taxonomy``).
        meta: the submission's ``meta`` block (``nusc``), else None.
    """

    path: Path
    format: str
    rows: int
    taxonomy: str
    source_taxonomy: str
    written: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    meta: dict[str, bool] | None = None

    def summary(self) -> dict[str, Any]:
        """The export as a JSON-ready mapping."""
        return {
            "path": str(self.path), "format": self.format, "rows": self.rows,
            "taxonomy": self.taxonomy, "source_taxonomy": self.source_taxonomy,
            "written": dict(self.written), "dropped": dict(self.dropped),
            "dropped_rows": sum(self.dropped.values()), "meta": self.meta,
        }


def export_detections(
    cache: DetectionCache,
    key: str,
    fmt: str,
    out: str | Path,
    *,
    dataset: Dataset | None = None,
    categories: Mapping[int, str] | None = None,
    taxonomy: str | None = None,
) -> Path:
    """Export a cache entry to a nuScenes submission (3D) or COCO results (2D) file.

    The file written; :func:`export_entry` (same arguments) also says what was written and
    dropped.
    """
    return export_entry(cache, key, fmt, out, dataset=dataset, categories=categories,
                        taxonomy=taxonomy).path


def export_entry(
    cache: DetectionCache,
    key: str,
    fmt: str,
    out: str | Path,
    *,
    dataset: Dataset | None = None,
    categories: Mapping[int, str] | None = None,
    taxonomy: str | None = None,
) -> ExportResult:
    """Export a cache entry to a nuScenes submission (3D) or COCO results (2D) file.

    Args:
        cache: the detection cache.
        key: the entry's key (or a unique prefix).
        fmt: ``nusc`` or ``coco``.
        out: the output file (written atomically).
        dataset: the dataset; default the entry's dataset, opened from the cache's store.
        categories: for ``coco``: category id -> class name (default: the import's category
            list for an entry imported from COCO and exported in its taxonomy, else the
            written taxonomy's classes from 1).
        taxonomy: the taxonomy of the written classes (default the entry's); another one
            translates the classes and drops what has no counterpart (module docstring).

    Raises:
        InputError: a format the entry's kind cannot be written in, or a dataset whose
            fingerprint is not the entry's.
        UnknownName: no such entry, dataset or taxonomy.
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
    if fmt not in ("nusc", "coco", "av2"):
        raise InputError(f"expected an export format of ['nusc', 'coco', 'av2'], got {fmt!r}",
                         field="format")
    want = "detections_3d" if fmt in FORMATS_3D else "detections_2d"
    if entry.table != want:
        raise InputError(
            f"expected {want[-2:].upper()} detections for the {fmt} format, got "
            f"{entry.table[-2:].upper()}",
            file=str(entry.path),
            field="format",
        )
    dets = cache.detections(entry.key)
    source = dets.taxonomy
    target = taxonomy if taxonomy is not None else source
    dropped: dict[str, int] = {}
    if target != source:
        dets, dropped = translate(dets, target)
    written = _counts(dets)
    if fmt == "av2" and isinstance(dets, Detections3D):
        path = write_av2(dets, out, ds)
        return ExportResult(path, fmt, len(dets), target, source, written, dropped)
    if isinstance(dets, Detections3D):
        meta = submission_meta(cache, entry)
        path = write_nusc(dets, out, ds, entry.manifest["split"], meta=meta)
        return ExportResult(path, fmt, len(dets), target, source, written, dropped, meta)
    config = entry.manifest["inputs"]["detector"]["config"]
    if (categories is None and target == source and config.get("format") == "coco"
            and "categories" in config):
        categories = {int(k): v for k, v in config["categories"].items()}
    path = write_coco(dets, out, ds, categories=categories)
    return ExportResult(path, fmt, len(dets), target, source, written, dropped)


def translate(
    dets: Detections3D | Detections2D, taxonomy: str
) -> tuple[Detections3D | Detections2D, dict[str, int]]:
    """``dets`` with their classes translated to ``taxonomy`` through the raw categories.

    Returns:
        The detections that have a class in ``taxonomy`` (rows in order, ``detection_index``
        kept), and the count of dropped detections per class of ``dets``.

    Raises:
        UnknownName: no such taxonomy.
    """
    load_taxonomy(taxonomy)
    tr = class_translation(dets.taxonomy, taxonomy)
    mapped = [tr.get(c) for c in dets.classes]
    keep = np.array([m is not None for m in mapped], dtype=bool)[dets.class_index]
    counts = np.bincount(dets.class_index[~keep], minlength=len(dets.classes))
    dropped = {c: int(k) for c, k in zip(dets.classes, counts.tolist(), strict=True) if k}
    table = dets.to_arrow()
    names = pa.array([m if m is not None else "" for m in mapped], pa.string())
    table = table.set_column(table.schema.get_field_index("class_name"), "class_name",
                             names.take(pa.array(dets.class_index)))
    table = table.filter(pa.array(keep))
    return type(dets).from_arrow(table, taxonomy), dropped


def _counts(dets: Detections3D | Detections2D) -> dict[str, int]:
    counts = np.bincount(dets.class_index, minlength=len(dets.classes))
    return {c: int(k) for c, k in zip(dets.classes, counts.tolist(), strict=True) if k}


def submission_meta(cache: DetectionCache, entry: CacheEntry) -> dict[str, bool]:
    """The ``meta`` flags of an entry's nuScenes export: what its detections were computed from.

    ``use_lidar`` / ``use_camera`` from the entry's modality; what an imported submission
    declared (``notes["submission_meta"]``); for an entry computed from others (a fused entry:
    its config's ``lidar`` and ``camera`` keys), the flags of those, recursively (an input no
    longer in the cache counts as its sensor). A flag is true if any source sets it.
    """
    flags = dict.fromkeys(META_FLAGS, False)
    _gather_flags(cache, entry.manifest, flags, {entry.key})
    return flags


def _gather_flags(
    cache: DetectionCache, manifest: Mapping[str, Any], flags: dict[str, bool], seen: set[str]
) -> None:
    detector = manifest["inputs"]["detector"]
    flags["use_camera" if detector.get("modality") == "camera" else "use_lidar"] = True
    declared = (manifest.get("notes") or {}).get("submission_meta")
    if isinstance(declared, Mapping):
        for k in META_FLAGS:
            if declared.get(k) is True:
                flags[k] = True
    config = detector.get("config") or {}
    for option in ("lidar", "camera"):
        key = config.get(option)
        if not isinstance(key, str) or key in seen:
            continue
        seen.add(key)
        try:
            source = cache.get(key, check=False)
        except UnknownName:
            flags[f"use_{option}"] = True
            continue
        _gather_flags(cache, source.manifest, flags, seen)
