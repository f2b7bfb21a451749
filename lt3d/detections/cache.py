"""The detection cache: every detector run or import, stored once under a content key.

Key. ``<detector name>-<16 hex>``, the hex being the start of the SHA-256 of the canonical JSON
(sorted keys, no spaces, no NaN) of the key inputs: the detector's name, version, config,
weights digest (SHA-256 of the weights file, or ``"none"``), taxonomy, output kind (3d / 2d) and
modality; the dataset's fingerprint; the split; the schema version. Change any of them and the
key changes (the old entry stays until removed).

Layout, under ``<store>/detections/``::

    <key>/_manifest.json                    inputs, config hash, row counts per scene, schema
                                            version, score domain, creation time, status
                                            (written last)
    <key>/scene=<scene_token>/part.parquet  the scene's detections (possibly no rows)
    <key>/scene=<scene_token>/<side>.parquet  the scene's side tables, if the detector has any
                                            (a fused entry: ``provenance.parquet``)
    <key>.partial/...                       the staging area of a run not yet committed

Side tables. A detector may produce, per scene, tables stored beside its detections
(:attr:`DetectorSpec.side_tables`: file stem -> a table schema of :mod:`lt3d.io.schemas`, or
one a module of :data:`SIDE_SCHEMA_MODULES` registers there), such as the fusion provenance:
its ``compute_scene`` returns a :class:`SceneOutput`. They are staged, recorded and committed
with the scene (written before ``part.parquet``, which marks the scene done, so a scene is
reused only with all its side tables), covered by the entry's file record, and their rows are
put in the canonical order below. The manifest lists them per scene.

Score domain. The manifest's ``score_domain`` (one of :data:`SCORE_DOMAINS`) says where the
entry's scores may lie; a run gives it in its notes (``notes["score_domain"]``), and a manifest
without it means ``[0, 1]`` (:func:`score_domain`). The data checks test scores against it.

Commit. A run writes each scene's file atomically into ``<key>.partial/`` as soon as the scene is
computed, writes the manifest there last, then renames the folder to ``<key>``: an entry is
visible complete or not at all. A run that dies keeps its finished scenes in the staging area;
the next run with the same key reuses them and computes only the missing scenes (status
``resumed (k of n scenes reused)``). A run whose key is committed computes nothing (``cached``).

One writer per key. A run holds the key's lock (:mod:`lt3d.io.locks`) while it computes and
commits; a second process asking for the same key waits, then finds the entry committed and
reads it. Scenes computed by fanned-out tasks (:meth:`DetectionCache.stage_scene`) hold the key's
lock shared and their scene's lock exclusive, so tasks of one run work in parallel while two runs
never write one scene file.

Integrity. The committed folder carries its file record (:mod:`lt3d.io.integrity`); a cache hit
checks the file set and sizes (and the SHA-256 of any file whose size or time changed). A damaged
entry is reported with its key, moved aside and recomputed.

Rows of each scene are in canonical order (sample-table order, then channel for 2D, then
``detection_index``), so the same detections give the same bytes whatever order the detector
returned them in.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import logging
import re
import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

import lt3d
from lt3d.detections.formats import canonical_order
from lt3d.detections.lookup import (
    camera_images,
    check_taxonomy,
    dataset_samples,
    image_key,
    split_scenes,
)
from lt3d.detections.tables import Detections2D, Detections3D
from lt3d.errors import InputError, LT3DError, SchemaError, UnknownName
from lt3d.io.integrity import record_files, verify
from lt3d.io.parquet import conform, read_table, write_table
from lt3d.io.schemas import SCHEMA_VERSION, schema_of
from lt3d.io.store import (
    Dataset,
    Store,
    commit_dir,
    file_digest,
    remove_dir,
    write_bytes_atomic,
    write_manifest,
)

log = logging.getLogger(__name__)

MANIFEST = "_manifest.json"
_INPUTS = "_inputs.json"
_PARTIAL = ".partial"
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_TOKEN_RE = re.compile(r"^[A-Za-z0-9._-]+$")
KINDS = ("3d", "2d")
MODALITIES = ("lidar", "camera")

#: Score domains an entry may declare (manifest ``score_domain``), narrowest first: scores in
#: [0, 1]; non-negative (e.g. linear 2D-score factors above 1); any finite number (raw margins).
SCORE_DOMAINS = ("[0, 1]", "[0, inf)", "real")
#: The domain of an entry whose manifest declares none (every entry made before the field).
DEFAULT_SCORE_DOMAIN = "[0, 1]"
_SIDE_RE = re.compile(r"^[a-z][a-z0-9_]*$")
#: Side-table schemas declared outside :mod:`lt3d.io.schemas`, and the module that registers each
#: (imported before such a table is read, so any reader of the cache can read it).
SIDE_SCHEMA_MODULES = {"fusion_provenance": "lt3d.fusion.provenance"}


def _side_schema(table: str) -> pa.Schema:
    """The schema of a side table, registering it first where a module declares it."""
    module = SIDE_SCHEMA_MODULES.get(table)
    if module is not None:
        importlib.import_module(module)
    return schema_of(table)


def score_domain(manifest: Mapping[str, Any]) -> str:
    """The score domain an entry's manifest declares (``[0, 1]`` when it declares none)."""
    value = manifest.get("score_domain")
    return str(value) if value in SCORE_DOMAINS else DEFAULT_SCORE_DOMAIN


def widest_domain(*domains: str) -> str:
    """The narrowest of :data:`SCORE_DOMAINS` holding every domain given (``[0, 1]`` if none)."""
    return SCORE_DOMAINS[max((SCORE_DOMAINS.index(d) for d in domains), default=0)]


@dataclass(frozen=True)
class SceneOutput:
    """What ``compute_scene`` returns for a detector with side tables.

    Attributes:
        detections: the scene's detections (a container, or a table of the spec's schema).
        side: file stem -> the scene's side table (one per :attr:`DetectorSpec.side_tables`).
    """

    detections: Detections3D | Detections2D | pa.Table
    side: Mapping[str, pa.Table] = field(default_factory=dict)


#: scene token -> that scene's detections, as a container or as a table of the spec's schema
#: (a :class:`SceneOutput` when the spec has side tables).
ComputeScene = Callable[[str], Detections3D | Detections2D | pa.Table | SceneOutput]


def canonical_json(value: Any) -> str:
    """Canonical JSON text: sorted keys, no spaces, ASCII, no NaN or infinity.

    Raises:
        ValueError: the value is not representable in JSON.
    """
    try:
        return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"expected a JSON-serialisable value, got {value!r:.80} ({exc})") from None


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class DetectorSpec:
    """What identifies a detector run (all of it goes into the cache key).

    Attributes:
        name: detector name ([A-Za-z0-9._-], starting with a letter or digit); prefixes the key.
        version: detector version.
        config: the detector's configuration (JSON-serialisable; hashed as canonical JSON, so
            ``1`` and ``1.0`` are different configs).
        weights: the weights file whose SHA-256 goes into the key, or None (``"none"``).
        taxonomy: the taxonomy of the output classes.
        kind: ``3d`` (Detections3D) or ``2d`` (Detections2D).
        modality: ``lidar`` or ``camera`` (``2d`` requires ``camera``).
        side_tables: per-scene tables stored beside the detections: file stem ([a-z0-9_],
            not ``part``) -> table name of :mod:`lt3d.io.schemas`; in the key when not empty.
    """

    name: str
    version: str
    config: Mapping[str, Any] = field(default_factory=dict, hash=False)
    weights: Path | None = None
    taxonomy: str = "nuscenes-lt3d"
    kind: str = "3d"
    modality: str = "lidar"
    side_tables: Mapping[str, str] = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        if not _NAME_RE.match(self.name):
            raise ValueError(f"DetectorSpec.name: expected [A-Za-z0-9._-], got {self.name!r}")
        if self.kind not in KINDS:
            raise ValueError(f"DetectorSpec.kind: expected one of {KINDS}, got {self.kind!r}")
        if self.modality not in MODALITIES:
            raise ValueError(
                f"DetectorSpec.modality: expected one of {MODALITIES}, got {self.modality!r}"
            )
        if self.kind == "2d" and self.modality != "camera":
            raise ValueError(
                f"DetectorSpec: 2d detections need modality 'camera', got {self.modality!r}"
            )
        for stem, table in self.side_tables.items():
            if not _SIDE_RE.match(stem) or stem == "part":
                raise ValueError(f"DetectorSpec.side_tables: expected a file stem of "
                                 f"[a-z0-9_] other than 'part', got {stem!r}")
            try:
                _side_schema(table)
            except UnknownName as exc:
                raise ValueError(f"DetectorSpec.side_tables[{stem!r}]: {exc}") from None
        self.config_json()

    @property
    def table(self) -> str:
        """The schema of the output: ``detections_3d`` or ``detections_2d``."""
        return "detections_3d" if self.kind == "3d" else "detections_2d"

    def config_json(self) -> str:
        """The config as canonical JSON."""
        return canonical_json(dict(self.config))

    def config_hash(self) -> str:
        """SHA-256 of :meth:`config_json`."""
        return _sha256(self.config_json())

    def weights_digest(self) -> str:
        """SHA-256 of the weights file, or ``"none"``.

        Raises:
            InputError: the weights file cannot be read.
        """
        if self.weights is None:
            return "none"
        try:
            return file_digest(Path(self.weights))
        except OSError as exc:
            raise InputError(
                f"cannot read weights: {exc.strerror}", file=str(self.weights)
            ) from None

    def key_inputs(self, dataset: Dataset, split: str) -> dict[str, Any]:
        """Everything the cache key is derived from (``side_tables`` only when there are any)."""
        detector: dict[str, Any] = {
            "name": self.name,
            "version": self.version,
            "config": dict(self.config),
            "weights_sha256": self.weights_digest(),
            "taxonomy": self.taxonomy,
            "kind": self.kind,
            "modality": self.modality,
        }
        if self.side_tables:
            detector["side_tables"] = {k: self.side_tables[k] for k in sorted(self.side_tables)}
        return {
            "detector": detector,
            "dataset_fingerprint": dataset.fingerprint,
            "split": split,
            "schema_version": SCHEMA_VERSION,
        }


def key_of(name: str, inputs: Mapping[str, Any]) -> str:
    """The cache key of a detector name and its key inputs."""
    return f"{name}-{_sha256(canonical_json(dict(inputs)))[:16]}"


@dataclass(frozen=True)
class CacheEntry:
    """A committed cache entry.

    Attributes:
        key: the cache key.
        path: the entry's folder.
        status: ``computed``, ``cached`` or ``resumed (k of n scenes reused)``.
        manifest: the entry's manifest.
    """

    key: str
    path: Path
    status: str
    manifest: Mapping[str, Any]

    @property
    def table(self) -> str:
        """``detections_3d`` or ``detections_2d``."""
        return str(self.manifest["table"])

    @property
    def rows(self) -> int:
        """Number of detections."""
        return int(self.manifest["rows"])

    @property
    def scenes(self) -> list[dict[str, Any]]:
        """Per scene: ``scene_token``, ``file``, ``rows``, ``sha256``."""
        return list(self.manifest["scenes"])

    @property
    def taxonomy(self) -> str:
        """The taxonomy of the classes."""
        return str(self.manifest["inputs"]["detector"]["taxonomy"])

    @property
    def score_domain(self) -> str:
        """Where the scores may lie (one of :data:`SCORE_DOMAINS`; ``[0, 1]`` if undeclared)."""
        return score_domain(self.manifest)

    @property
    def side_tables(self) -> dict[str, str]:
        """The entry's side tables: file stem -> table name (none for most entries)."""
        return dict(self.manifest.get("side_tables") or {})


class DetectionCache:
    """The detection cache of a store (see the module docstring).

    Args:
        store: the store, or its root (default ``$LT3D_STORE``, else ``./data``).
    """

    def __init__(self, store: Store | str | Path | None = None) -> None:
        self.store = store if isinstance(store, Store) else Store(store)
        self.root = self.store.root / "detections"

    # -- keys ----------------------------------------------------------------------------------
    def key(self, spec: DetectorSpec, dataset: Dataset, split: str) -> str:
        """The key a run of ``spec`` on ``dataset``/``split`` is stored under."""
        return key_of(spec.name, spec.key_inputs(dataset, split))

    def has(self, key: str) -> bool:
        """Whether ``key`` is committed."""
        return _TOKEN_RE.match(key) is not None and (self.root / key / MANIFEST).is_file()

    # -- running -------------------------------------------------------------------------------
    def run(
        self,
        spec: DetectorSpec,
        dataset: Dataset,
        split: str,
        compute_scene: ComputeScene,
        *,
        notes: Mapping[str, Any] | None = None,
        force: bool = False,
    ) -> CacheEntry:
        """Return the entry of ``spec`` on the split, computing only what is not stored.

        Args:
            spec: the detector.
            dataset: the dataset.
            split: the split; its scenes are computed in scene-table order.
            compute_scene: scene token -> the detections of that scene's samples: a
                :class:`Detections3D` for kind ``3d``, :class:`Detections2D` for ``2d``, or an
                Arrow table of the spec's schema (``detections_3d`` / ``detections_2d``) whose
                classes are names of the spec's taxonomy.
            notes: extra facts recorded in the manifest, not part of the key (e.g. a source
                path).
            force: recompute the entry even when it is committed (and intact).

        Returns:
            The committed entry; ``status`` says whether it was ``computed``, ``cached`` or
            ``resumed (k of n scenes reused)``.

        Raises:
            InputError: the split is empty, the taxonomy is not the dataset's, or
                ``compute_scene`` returned detections of the wrong type or taxonomy, or of
                samples (images) that are not the scene's.
            Exception: whatever ``compute_scene`` raises; the scenes finished before are kept
                in the staging area for the next run.
        """
        check_taxonomy(dataset, spec.taxonomy)
        inputs = spec.key_inputs(dataset, split)
        key = key_of(spec.name, inputs)
        final = self.root / key
        if not force:
            hit = self._hit(key)
            if hit is not None:
                return hit
        with self.store.lock("detections", key):
            if force:
                self._discard(key, "recomputing (--force)")
            hit = self._hit(key)
            if hit is not None:  # committed by another run while this one waited
                return hit
            return self._run_locked(spec, dataset, split, compute_scene, inputs, key, final,
                                    notes)

    def _hit(self, key: str) -> CacheEntry | None:
        """The committed entry of ``key`` when it is intact; a damaged one is moved aside."""
        final = self.root / key
        if not (final / MANIFEST).is_file():
            return None
        problems = verify(final)
        if not problems:
            try:
                manifest = _read_manifest(final)
            except SchemaError as exc:
                problems = [str(exc)]
            else:
                log.info("%s: cached", key)
                return CacheEntry(key, final, "cached", manifest)
        with self.store.lock("detections", key):
            if final.exists() and verify(final) == problems:
                self._discard(key, f"damaged ({'; '.join(problems[:3])}); recomputing")
        return None

    def _discard(self, key: str, why: str) -> None:
        """Move a committed entry aside and delete it (the caller holds the key's lock)."""
        final = self.root / key
        if not final.exists():
            return
        log.warning("detections %s: %s", key, why)
        remove_dir(final)

    def _run_locked(self, spec: DetectorSpec, dataset: Dataset, split: str,
                    compute_scene: ComputeScene, inputs: dict[str, Any], key: str, final: Path,
                    notes: Mapping[str, Any] | None) -> CacheEntry:
        scenes = split_scenes(dataset, split)
        for scene in scenes:
            if not _TOKEN_RE.match(scene):
                raise InputError(
                    "expected a scene token of [A-Za-z0-9._-] (it names a folder), got another",
                    file=str(dataset.table_path("scenes")),
                    record=scene,
                    field="scene_token",
                )
        notes = dict(notes or {})
        domain = notes.pop("score_domain", DEFAULT_SCORE_DOMAIN)
        if domain not in SCORE_DOMAINS:
            raise InputError(f"expected a score domain of {list(SCORE_DOMAINS)}, got {domain!r}",
                             record=key, field="score_domain")
        checker = _SceneChecker(spec, dataset)
        staging = self._stage(key, inputs)
        reused = 0
        records: list[dict[str, Any]] = []
        for i, scene in enumerate(scenes):
            staged = _read_staged_scene(staging, spec, scene)
            if staged is not None:
                reused += 1
                table, sides = staged
            else:
                log.info("%s: computing scene %d of %d (%s)", key, i + 1, len(scenes), scene)
                table, sides = _write_scene(staging, spec, checker, compute_scene(scene), scene)
            rel = _part(scene)
            record: dict[str, Any] = {
                "scene_token": scene,
                "file": rel,
                "rows": table.num_rows,
                "sha256": file_digest(staging / rel),
            }
            if sides:
                record["side"] = {
                    stem: {"file": _side(scene, stem), "rows": t.num_rows,
                           "sha256": file_digest(staging / _side(scene, stem))}
                    for stem, t in sides.items()
                }
            records.append(record)
        status = "computed" if reused == 0 else f"resumed ({reused} of {len(scenes)} scenes reused)"
        manifest = {
            "key": key,
            "status": "complete",
            "table": spec.table,
            "inputs": inputs,
            "config_hash": spec.config_hash(),
            "dataset": {"name": dataset.name, "fingerprint": dataset.fingerprint},
            "split": split,
            "scenes": records,
            "rows": sum(r["rows"] for r in records),
            "score_domain": domain,
            **({"side_tables": {k: spec.side_tables[k] for k in sorted(spec.side_tables)}}
               if spec.side_tables else {}),
            "schema_version": SCHEMA_VERSION,
            "lt3d_version": lt3d.__version__,
            "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
            "run": {
                "status": status,
                "scenes_reused": reused,
                "scenes_computed": len(scenes) - reused,
            },
            "notes": notes,
        }
        write_manifest(staging / MANIFEST, manifest)
        (staging / _INPUTS).unlink(missing_ok=True)
        self._commit(staging, final)
        log.info("%s: %s (%d detections, %d scenes)", key, status, manifest["rows"], len(scenes))
        return CacheEntry(key, final, status, manifest)

    def missing_scenes(self, spec: DetectorSpec, dataset: Dataset, split: str) -> list[str]:
        """The split's scenes a run of ``spec`` would compute (none when the key is committed).

        Scenes already staged by an unfinished run of the same inputs are not missing.
        """
        inputs = spec.key_inputs(dataset, split)
        key = key_of(spec.name, inputs)
        if self._hit(key) is not None:
            return []
        staging = self.root / f"{key}{_PARTIAL}"
        same = staging.is_dir() and _staged_inputs(staging) == _inputs_text(inputs)
        return [s for s in split_scenes(dataset, split)
                if not (same and _read_staged_scene(staging, spec, s) is not None)]

    def stage_scene(self, spec: DetectorSpec, dataset: Dataset, split: str, scene: str,
                    compute_scene: ComputeScene) -> None:
        """Compute one scene of a run into the staging area (for runners that fan out).

        The scene's file is written atomically; :meth:`run` then finds it staged and reuses it,
        so a run fanned out scene by scene commits the same bytes as a sequential one. A scene
        already staged (or a committed key) computes nothing.
        """
        check_taxonomy(dataset, spec.taxonomy)
        inputs = spec.key_inputs(dataset, split)
        key = key_of(spec.name, inputs)
        if (self.root / key / MANIFEST).is_file():
            return
        if scene not in split_scenes(dataset, split):
            raise InputError(f"expected a scene of split {split!r}", record=scene,
                             field="scene_token")
        with self.store.lock("detections", key, shared=True), \
                self.store.lock("detections", f"{key}.scene={scene}"):
            if (self.root / key / MANIFEST).is_file():  # committed while this task waited
                return
            staging = self._stage(key, inputs)
            if _read_staged_scene(staging, spec, scene) is not None:
                return
            _write_scene(staging, spec, _SceneChecker(spec, dataset), compute_scene(scene), scene)

    def _stage(self, key: str, inputs: Mapping[str, Any]) -> Path:
        """The staging folder of ``key``, emptied if it holds another run's inputs."""
        staging = self.root / f"{key}{_PARTIAL}"
        text = _inputs_text(inputs)
        marker = staging / _INPUTS
        if staging.exists() and _staged_inputs(staging) not in (text, None):
            shutil.rmtree(staging)
        elif staging.exists():
            log.info("%s: resuming from %s", key, staging)
        staging.mkdir(parents=True, exist_ok=True)
        if not marker.is_file():
            write_bytes_atomic(marker, text.encode())
        return staging

    def _commit(self, staging: Path, final: Path) -> None:
        """Record the staged files and put the folder in place (the caller holds the lock)."""
        record_files(staging)
        commit_dir(staging, final)

    # -- reading -------------------------------------------------------------------------------
    def entries(self) -> list[CacheEntry]:
        """The committed entries, by key."""
        if not self.root.is_dir():
            return []
        out = []
        for p in sorted(self.root.iterdir()):
            if p.name.startswith(".") or p.name.endswith(_PARTIAL):
                continue
            if (p / MANIFEST).is_file():
                out.append(CacheEntry(p.name, p, "cached", _read_manifest(p)))
        return out

    def partial_keys(self) -> dict[str, int]:
        """Keys of interrupted runs -> number of scenes finished in their staging area."""
        if not self.root.is_dir():
            return {}
        return {
            p.name.removesuffix(_PARTIAL): len(list(p.glob("scene=*/part.parquet")))
            for p in sorted(self.root.iterdir())
            if p.is_dir() and p.name.endswith(_PARTIAL)
        }

    def resolve(self, key: str) -> str:
        """The committed key equal to ``key``, or the only one starting with it.

        Raises:
            UnknownName: no such key, or a prefix of several.
        """
        keys = [e.name for e in self.root.iterdir()] if self.root.is_dir() else []
        committed = sorted(
            k for k in keys if not k.endswith(_PARTIAL) and (self.root / k / MANIFEST).is_file()
        )
        if key in committed:
            return key
        matches = [k for k in committed if key and k.startswith(key)]
        if len(matches) == 1:
            return matches[0]
        if matches:
            raise UnknownName(f"detection key prefix {key!r} matches several entries: {matches}")
        raise UnknownName(
            f"no detections {key!r} in store {self.store.root}; entries here: {committed}"
        )

    def get(self, key: str, *, check: bool = True) -> CacheEntry:
        """The committed entry of ``key`` (or of a unique key prefix).

        Raises:
            UnknownName: no such entry.
            SchemaError: the entry is damaged (``check``: its files differ from its record).
        """
        key = self.resolve(key)
        path = self.root / key
        if check:
            problems = verify(path)
            if problems:
                raise SchemaError(
                    f"detections {key} are damaged: {'; '.join(problems[:3])}"
                    f"{' ...' if len(problems) > 3 else ''}; re-run the command that made them "
                    f"(it recomputes a damaged entry) or remove it with `lt3d detections rm "
                    f"{key}`")
        return CacheEntry(key, path, "cached", _read_manifest(path))

    def verify(self, key: str, *, deep: bool = False) -> list[str]:
        """What is wrong with a committed entry (:func:`lt3d.io.integrity.verify`)."""
        return verify(self.root / self.resolve(key), deep=deep)

    def open(self, key: str) -> pa.Table:
        """All detections of an entry, scene after scene, as one table of its schema."""
        entry = self.get(key)
        parts = [read_table(entry.path / s["file"], entry.table) for s in entry.scenes]
        if not parts:
            return schema_of(entry.table).empty_table()
        return pa.concat_tables(parts)

    def open_side(self, key: str, stem: str) -> pa.Table | None:
        """A side table of an entry (e.g. ``provenance``), scene after scene; None if it has none.

        Raises:
            UnknownName: no such entry.
            SchemaError: the entry is damaged, or a side file does not match its schema.
        """
        entry = self.get(key)
        table = entry.side_tables.get(stem)
        if table is None:
            return None
        schema = _side_schema(table)
        parts = [read_table(entry.path / s["side"][stem]["file"], table) for s in entry.scenes
                 if stem in (s.get("side") or {})]
        if not parts:
            return schema.empty_table()
        return pa.concat_tables(parts)

    def detections(self, key: str) -> Detections3D | Detections2D:
        """All detections of an entry as a container."""
        entry = self.get(key)
        cls = Detections3D if entry.table == "detections_3d" else Detections2D
        return cls.from_arrow(self.open(entry.key), entry.taxonomy, origin=str(entry.path))

    def remove(self, key: str) -> str:
        """Remove a committed entry (or the staging area of an interrupted run, by exact key).

        Returns:
            The key removed.

        Raises:
            UnknownName: no such entry.
        """
        staging = self.root / f"{key}{_PARTIAL}"
        if key in self.partial_keys() and not self.has(key):
            with self.store.lock("detections", key):
                shutil.rmtree(staging, ignore_errors=True)
            return key
        key = self.resolve(key)
        with self.store.lock("detections", key):
            remove_dir(self.root / key)
            staging = self.root / f"{key}{_PARTIAL}"
            if staging.exists():
                shutil.rmtree(staging, ignore_errors=True)
        return key


def _inputs_text(inputs: Mapping[str, Any]) -> str:
    return json.dumps(dict(inputs), indent=2, sort_keys=True) + "\n"


def _staged_inputs(staging: Path) -> str | None:
    """The key inputs a staging folder was made for (None if unknown)."""
    marker = staging / _INPUTS
    try:
        if marker.is_file():
            return marker.read_text()
        if (staging / MANIFEST).is_file():  # died between the manifest and the rename
            return _inputs_text(json.loads((staging / MANIFEST).read_text())["inputs"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return None


def _read_manifest(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads((path / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SchemaError(f"{path / MANIFEST}: unreadable cache manifest ({exc})") from None
    if not isinstance(doc, dict):
        raise SchemaError(f"{path / MANIFEST}: expected a JSON object")
    return doc


def _part(scene: str) -> str:
    """A scene's detections file, relative to the entry folder."""
    return f"scene={scene}/part.parquet"


def _side(scene: str, stem: str) -> str:
    """A scene's side-table file, relative to the entry folder."""
    return f"scene={scene}/{stem}.parquet"


def _read_staged_scene(staging: Path, spec: DetectorSpec, scene: str
                       ) -> tuple[pa.Table, dict[str, pa.Table]] | None:
    """A scene finished by an earlier run (detections and every side table), or None."""
    sides: dict[str, pa.Table] = {}
    for stem, table in spec.side_tables.items():
        path = staging / _side(scene, stem)
        if not path.is_file():
            return None
        try:
            _side_schema(table)
            sides[stem] = read_table(path, table)
        except (LT3DError, OSError, pa.ArrowException) as exc:
            log.warning("%s: not reusable (%s); recomputing the scene", path, exc)
            return None
    dets = _read_staged(staging / _part(scene), spec.table, scene)
    return None if dets is None else (dets, sides)


def _write_scene(staging: Path, spec: DetectorSpec, checker: _SceneChecker,
                 output: Detections3D | Detections2D | pa.Table | SceneOutput, scene: str
                 ) -> tuple[pa.Table, dict[str, pa.Table]]:
    """Check a computed scene and write it: the side tables first, ``part.parquet`` last."""
    if isinstance(output, SceneOutput):
        dets, side = output.detections, dict(output.side)
    else:
        dets, side = output, {}
    table = checker.check(dets, scene)
    sides = checker.check_side(side, scene)
    for stem, t in sides.items():
        write_table(t, staging / _side(scene, stem), spec.side_tables[stem])
    write_table(table, staging / _part(scene), spec.table)
    return table, sides


def _read_staged(path: Path, table: str, scene: str) -> pa.Table | None:
    """A scene file finished by an earlier run, or None if absent or unusable."""
    if not path.is_file():
        return None
    try:
        t = read_table(path, table)
    except (LT3DError, OSError, pa.ArrowException) as exc:
        log.warning("%s: not reusable (%s); recomputing the scene", path, exc)
        return None
    if t.num_rows and not pc.all(pc.equal(t.column("scene_token"), scene)).as_py():
        log.warning("%s: holds detections of another scene; recomputing it", path)
        return None
    return t


class _SceneChecker:
    """Checks a detector's output for one scene against the dataset; returns it canonical."""

    def __init__(self, spec: DetectorSpec, dataset: Dataset) -> None:
        self.spec = spec
        self.origin = f"detector {spec.name} {spec.version}"
        self.samples = dataset_samples(dataset)
        self.images = camera_images(dataset) if spec.kind == "2d" else None

    def _fail(self, dets: Detections3D | Detections2D, mask: Any, field: str, msg: str) -> None:
        bad = np.nonzero(np.asarray(mask))[0]
        if len(bad):
            raise InputError(
                msg, file=self.origin, record=dets.records([int(bad[0])])[0], field=field
            )

    def check(self, dets: Detections3D | Detections2D | pa.Table, scene: str) -> pa.Table:
        want = Detections3D if self.spec.kind == "3d" else Detections2D
        if isinstance(dets, pa.Table):
            dets = want.from_arrow(dets, self.spec.taxonomy, origin=self.origin)
        if not isinstance(dets, want):
            raise InputError(
                f"expected {want.__name__} for scene {scene}, got {type(dets).__name__}",
                file=self.origin,
            )
        if dets.taxonomy != self.spec.taxonomy:
            raise InputError(
                f"expected classes of taxonomy {self.spec.taxonomy!r}, got {dets.taxonomy!r}",
                file=self.origin,
                record=scene,
            )
        self._fail(
            dets,
            ~np.asarray(pc.equal(dets.scene_token, scene).to_numpy(zero_copy_only=False)),
            "scene_token",
            f"expected scene {scene}, got another",
        )
        pos = pc.index_in(dets.sample_token, value_set=self.samples.column("sample_token"))
        self._fail(
            dets,
            ~np.asarray(pos.is_valid().to_numpy(zero_copy_only=False)),
            "sample_token",
            "expected a sample of the dataset, got an unknown token",
        )
        of_scene = self.samples.column("scene_token").combine_chunks().take(pos)
        self._fail(
            dets,
            ~np.asarray(pc.equal(of_scene, scene).to_numpy(zero_copy_only=False)),
            "sample_token",
            f"expected a sample of scene {scene}, got one of another scene",
        )
        if isinstance(dets, Detections2D) and self.images is not None:
            keys = image_key(self.images.column("sample_token"), self.images.column("channel"))
            img = pc.index_in(image_key(dets.sample_token, dets.channel), value_set=keys)
            self._fail(
                dets,
                ~np.asarray(img.is_valid().to_numpy(zero_copy_only=False)),
                "channel",
                "expected a camera image of the sample, got no camera record",
            )
            sdt = self.images.column("sample_data_token").combine_chunks().take(img)
            same = pc.equal(sdt, dets.sample_data_token).to_numpy(zero_copy_only=False)
            self._fail(
                dets,
                ~np.asarray(same),
                "sample_data_token",
                "expected the sample_data token of the sample's camera image, got another",
            )
        return dets.take(canonical_order(dets, self.samples)).to_arrow()

    def check_side(self, side: Mapping[str, pa.Table], scene: str) -> dict[str, pa.Table]:
        """A scene's side tables, checked and in canonical order.

        One per declared stem, each of its schema, its rows of the scene's samples and, with a
        ``detection_index``, one row per (sample_token, detection_index).
        """
        want = dict(self.spec.side_tables)
        if set(side) != set(want):
            raise InputError(
                f"expected the side tables {sorted(want)} for scene {scene}, got {sorted(side)}",
                file=self.origin, record=scene)
        out: dict[str, pa.Table] = {}
        for stem in sorted(want):
            origin = f"{self.origin} ({stem} of scene {scene})"
            try:
                t = conform(side[stem], want[stem], origin=origin)
            except SchemaError as exc:
                raise InputError(str(exc), file=self.origin, record=scene) from None
            if "sample_token" in t.column_names and t.num_rows:
                pos = pc.index_in(t.column("sample_token"),
                                  value_set=self.samples.column("sample_token"))
                of_scene = self.samples.column("scene_token").combine_chunks().take(pos)
                ok = pc.fill_null(pc.equal(of_scene, scene), False)
                if not pc.all(ok).as_py():
                    i = int(np.nonzero(~np.asarray(ok.to_numpy(zero_copy_only=False)))[0][0])
                    raise InputError(f"expected a sample of scene {scene}, got another",
                                     file=origin, record=str(t.column("sample_token")[i]),
                                     field="sample_token")
                if "detection_index" in t.column_names:
                    p = np.asarray(pos.to_numpy(zero_copy_only=False), dtype=np.int64)
                    di = np.asarray(t.column("detection_index").to_numpy(), dtype=np.int64)
                    order = np.lexsort((di, p))
                    same = (p[order][1:] == p[order][:-1]) & (di[order][1:] == di[order][:-1])
                    if same.any():
                        i = int(order[1:][same][0])
                        raise InputError(
                            f"expected one row per sample and detection_index, got "
                            f"detection_index {di[i]} twice", file=origin,
                            record=str(t.column("sample_token")[i]), field="detection_index")
                    t = t.take(pa.array(order, type=pa.int64()))
            out[stem] = t
        return out
