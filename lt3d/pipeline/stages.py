"""The stage functions: ingest, detect, calibrate, fuse, evaluate, report.

Every stage function has the same shape: ``stage(step, upstream, store) -> StageResult``. It
computes the key of its artifact from its inputs (upstream keys and its small config), returns
at once with status ``cached`` when that artifact exists, and otherwise computes it, writing it
atomically (temporary path, then rename). Results name artifacts by key; they never carry
arrays. The caches are lt3d's own (content keys over Parquet), not Prefect's.

Stages that fan out per scene (``detect``, ``fuse``) also expose ``scenes(step, upstream,
store)`` and ``scene(step, upstream, scene, store)``: a runner may compute the scenes anywhere
(e.g. on Dask workers sharing the store), then call the stage function, which finds them staged
and commits the entry (the same bytes as a sequential run).

Why a stage ran is recorded per *slot* (e.g. ``detect:camera_2d:mini_val``): the key inputs
of the slot's last result in this store are kept in ``<store>/artifacts/slots/<config>/``, and
a computed stage names the inputs that changed since (``camera_2d: sim-camera-2d-3f.. ->
sim-camera-2d-9a..``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pyarrow as pa

import lt3d
from lt3d.detections.cache import DetectionCache, canonical_json
from lt3d.errors import InputError, LT3DError
from lt3d.io import faults
from lt3d.io.schemas import SCHEMA_VERSION
from lt3d.io.store import Store, remove_dir, write_json_atomic
from lt3d.pipeline.summary import is_av2_summary

log = logging.getLogger(__name__)

#: Bumped when a stage's output for the same inputs changes.
STAGE_VERSIONS = {"ingest": 2, "detect": 1, "calibrate": 1, "fuse": 1, "evaluate": 2,
                  "ablate": 2, "report": 3}


@dataclass(frozen=True)
class Step:
    """One stage call of a benchmark plan.

    Attributes:
        stage: the stage function's name (``ingest``, ``detect``, ...).
        slot: the step's id, unique in the plan (``detect:lidar:mini_val``).
        needs: upstream slots, by role (``{"dataset": "ingest", "lidar": "detect:lidar:..."}``).
        params: the step's small config (JSON values only).
    """

    stage: str
    slot: str
    needs: Mapping[str, str] = field(default_factory=dict)
    params: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class StageResult:
    """What a stage returns: its artifact's key and reference, and whether it was computed.

    Attributes:
        stage: the stage.
        slot: the step's slot.
        key: the artifact key.
        status: ``computed``, ``cached`` or ``resumed (...)``.
        reason: why (``unchanged``, ``new``, or the key inputs that changed).
        seconds: wall time of the stage call.
        inputs: the key inputs (flat: name -> key, hash or value).
        ref: small facts downstream stages need (dataset name, paths, ...).
    """

    stage: str
    slot: str
    key: str
    status: str
    reason: str
    seconds: float
    inputs: Mapping[str, Any]
    ref: Mapping[str, Any] = field(default_factory=dict)

    @property
    def computed(self) -> bool:
        """Whether the stage computed (part of) its artifact."""
        return self.status != "cached"


Upstream = Mapping[str, StageResult]

#: Callables told ``(slot, scenes done, scenes in all)`` as a stage computes scene by scene in
#: this process (the CLI's progress bar listens here).
SCENE_PROGRESS: list[Callable[[str, int, int], None]] = []


def _counting(slot: str, total: int, fn: Callable[[str], Any]) -> Callable[[str], Any]:
    """``fn`` of a scene, telling :data:`SCENE_PROGRESS` after each call."""
    done = [0]

    def call(scene: str) -> Any:
        out = fn(scene)
        done[0] += 1
        for listener in SCENE_PROGRESS:
            listener(slot, done[0], total)
        return out

    return call


def _hash(value: Any) -> str:
    return hashlib.sha256(canonical_json(value).encode()).hexdigest()[:16]




# -- slots: why a stage ran ------------------------------------------------------------------
def _slot_path(store: Store, config: str, slot: str) -> Path:
    safe = slot.replace(":", "__").replace("/", "_")
    return store.root / "artifacts" / "slots" / config / f"{safe}.json"


def explain(store: Store, config: str, slot: str, key: str, inputs: Mapping[str, Any],
            status: str) -> str:
    """Why a slot's stage has this status, from the slot's last recorded inputs."""
    path = _slot_path(store, config, slot)
    prev: dict[str, Any] | None = None
    if path.is_file():
        try:
            prev = json.loads(path.read_text())
        except ValueError:
            prev = None
    if prev is None:
        return "found in the cache" if status == "cached" else "new (no earlier run)"
    if prev.get("key") == key:
        if status == "cached":
            return "unchanged"
        return "inputs unchanged; artifact missing or unfinished"
    old = prev.get("inputs", {})
    changed = [k for k in sorted(set(old) | set(inputs)) if old.get(k) != inputs.get(k)]
    text = ", ".join(f"{k}: {old.get(k)} -> {inputs.get(k)}" for k in changed)
    return ("changed back to cached inputs; " if status == "cached" else "changed ") + (
        text or "key version")


def remember(store: Store, config: str, result: StageResult) -> None:
    """Record a slot's latest key inputs (for :func:`explain` next time)."""
    write_json_atomic(_slot_path(store, config, result.slot),
                 {"key": result.key, "inputs": dict(result.inputs)})


# -- ingest ----------------------------------------------------------------------------------
def _ingest_inputs(params: Mapping[str, Any]) -> dict[str, Any]:
    source = dict(params["source"])
    inputs: dict[str, Any] = {"dataset": params["dataset"], "source": _hash(source),
                              "source_kind": source["kind"],
                              "version": STAGE_VERSIONS["ingest"],
                              "schema_version": SCHEMA_VERSION}
    if source["kind"] == "nuscenes":
        root = Path(source["dataroot"]) / source["version"]
        if not root.is_dir():
            raise InputError("expected a folder of nuScenes tables", file=str(root))
        digest = hashlib.sha256()
        for p in sorted(root.glob("*.json")):
            digest.update(p.name.encode())
            with p.open("rb") as f:
                for chunk in iter(lambda: f.read(1 << 22), b""):
                    digest.update(chunk)
        inputs["tables"] = digest.hexdigest()[:16]
        if source.get("splits"):
            inputs["splits"] = _splits_digest(Path(source["splits"]))
    if source["kind"] == "mcap":
        inputs.update(_mcap_digests(source))
    if source["kind"] == "av2":
        inputs["files"] = _av2_digest(Path(source["dataroot"]), _av2_split_list(params),
                                      source.get("logs"))
    if "split" in params:  # the AV2 split, or the list of them (lt3d ingest av2 --split ...)
        split = params["split"]
        inputs["split"] = str(split) if isinstance(split, str) else [str(s) for s in split]
    return inputs


def _av2_split_list(params: Mapping[str, Any]) -> list[str]:
    """The AV2 splits an ingest step ingests (``split``: one name, or a list of them)."""
    split = params["split"]
    return [str(split)] if isinstance(split, str) else [str(s) for s in split]


def _av2_digest(root: Path, splits: list[str], logs: Any) -> str:
    """Digest of AV2 splits' annotation, pose, calibration and map files (not the sensors).

    One split gives the digest it always had (the files' paths relative to ``root`` name their
    split); several are digested one after another into the same hash.
    """
    digest = hashlib.sha256()
    for split in splits:
        folder = root / split
        if not folder.is_dir():
            raise InputError(f"expected the AV2 split folder {split!r}", file=str(folder),
                             field="dataset.source.dataroot")
        names = sorted(logs) if logs else sorted(d.name for d in folder.iterdir() if d.is_dir())
        for log_id in names:
            log_dir = folder / log_id
            files = [log_dir / "annotations.feather", log_dir / "city_SE3_egovehicle.feather",
                     *sorted((log_dir / "calibration").glob("*.feather")),
                     *sorted((log_dir / "map").glob("*"))]
            for f in files:
                if f.is_file():
                    digest.update(f"{f.relative_to(root)}\0".encode())
                    with f.open("rb") as fh:
                        while chunk := fh.read(1 << 22):
                            digest.update(chunk)
    return digest.hexdigest()[:16]


def _mcap_digests(source: Mapping[str, Any]) -> dict[str, Any]:
    """The content digests of an MCAP source: each file's, the mapping's and the splits'."""
    from lt3d.io.store import file_digest
    from lt3d.mcap.ingest import expand_paths

    files = expand_paths(source["paths"])
    digest = hashlib.sha256()
    for f in files:
        try:
            digest.update(f"{f.name}:{file_digest(f)}\n".encode())
        except OSError as exc:
            raise InputError(f"cannot read the MCAP file: {exc.strerror or exc}", file=str(f),
                             field="dataset.source.paths") from None
    out: dict[str, Any] = {"files": digest.hexdigest()[:16]}
    if source.get("mapping"):
        try:
            out["mapping"] = file_digest(Path(source["mapping"]))[:16]
        except OSError as exc:
            raise InputError(f"cannot read the mapping: {exc.strerror or exc}",
                             file=str(source["mapping"]), field="dataset.source.mapping") from None
    if source.get("splits"):
        out["splits"] = _splits_digest(Path(source["splits"]))
    return out


def _splits_digest(path: Path) -> str:
    """SHA-256 (first 16 hex) of a nuScenes source's split-lists file (part of the ingest key)."""
    from lt3d.io.store import file_digest

    try:
        return file_digest(path)[:16]
    except OSError as exc:
        raise InputError(f"cannot read the split lists: {exc.strerror or exc}", file=str(path),
                         field="dataset.source.splits") from None


def _split_lists(path: Path) -> Any:
    """The :class:`lt3d.data.SplitLists` of a split-lists JSON file (``lt3d ingest --splits``)."""
    from lt3d.data import SplitLists

    try:
        return SplitLists.from_doc(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise InputError(f"expected a split-lists JSON file ({exc})", file=str(path),
                         field="dataset.source.splits") from None


def ingest(step: Step, upstream: Upstream, store: Store) -> StageResult:
    """Generate (synthetic source) and ingest the dataset; ``ref``: ``dataset``, ``fingerprint``.

    Key: the dataset name, the source config (and, for nuScenes, a digest of its table files;
    for MCAP, of its files, mapping and split lists), the stage and schema versions. Cached
    when the key's record exists and the store's dataset still has the recorded fingerprint.
    """
    from lt3d.io.ingest.nuscenes import ingest_nuscenes

    t0 = time.perf_counter()
    p = step.params
    inputs = _ingest_inputs(p)
    key = f"{p['dataset']}-{_hash(inputs)}"
    record = store.root / "artifacts" / "ingest" / f"{key}.json"
    name = str(p["dataset"])
    force = bool(p.get("_force"))
    source_dir = store.root / "sources" / key if p["source"]["kind"] == "synth" else None
    hit = None if force else _ingested(store, name, record, source_dir)
    if hit is not None:
        return _result(step, store, p, key, "cached", t0, inputs,
                       {"dataset": name, "fingerprint": hit})
    with store.lock("dataset", name):
        hit = None if force else _ingested(store, name, record, source_dir)
        if hit is not None:  # ingested by another run while this one waited
            return _result(step, store, p, key, "cached", t0, inputs,
                           {"dataset": name, "fingerprint": hit})
        source = dict(p["source"])
        if source["kind"] == "synth" and source.get("format") == "av2":
            from lt3d.io.av2.ingest import ingest_av2

            final = _synth_av2_source(store, key, source, force)
            ingest_av2(final, _av2_split_list(p), store, name=name)
            res = None
        elif source["kind"] == "av2":
            from lt3d.io.av2.ingest import ingest_av2

            logs = source.get("logs")
            ingest_av2(source["dataroot"], _av2_split_list(p), store, name=name,
                       logs=list(logs) if logs else None)
            res = None
        elif source["kind"] == "synth":
            final = _synth_source(step, store, key, source, force)
            version = json.loads((final / "lt3d_synth.json").read_text())["version"]
            res = ingest_nuscenes(final, version, store, name=name)
        elif source["kind"] == "mcap":
            from lt3d.mcap.ingest import ingest_mcap

            splits = source.get("splits")
            ingest_mcap(source["paths"], store, name=name, mapping=source.get("mapping"),
                        splits=_split_lists(Path(splits)) if splits else None)
            res = None
        else:
            splits = source.get("splits")
            res = ingest_nuscenes(source["dataroot"], source["version"], store, name=name,
                                  splits=_split_lists(Path(splits)) if splits else None,
                                  sweeps=bool(source.get("sweeps")),
                                  check_files=bool(source.get("check_files")))
        fingerprint = store.open_dataset(name).fingerprint
        del res
        write_json_atomic(record, {"key": key, "inputs": inputs, "fingerprint": fingerprint,
                                   "dataset": name, "lt3d_version": lt3d.__version__})
    return _result(step, store, p, key, "computed", t0, inputs,
                   {"dataset": name, "fingerprint": fingerprint})


def _ingested(store: Store, name: str, record: Path, source: Path | None) -> str | None:
    """The fingerprint of the dataset when the ingest record matches an intact dataset.

    ``source``: the synthetic source folder, which must be intact too (its sensor files are
    what the detectors and the fusion read), and the one the dataset was ingested from (by its
    folder's name, the ingest key, so that a copied store still hits): a metadata-only world
    has the same tables (the same fingerprint) as the full one, so the fingerprint alone cannot
    tell which of the two the store's dataset points at.
    """
    from lt3d.io.integrity import verify

    if not record.is_file() or name not in store.list_datasets():
        return None
    try:
        want = json.loads(record.read_text())["fingerprint"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    ds = store.open_dataset(name)
    if ds.fingerprint != want:
        return None
    if source is not None and ds.dataroot.name != source.name:
        log.info("dataset %s was ingested from %s, not %s; ingesting it again", name,
                 ds.dataroot, source)
        return None
    problems = verify(store.dataset_path(name))
    if source is not None:
        problems += verify(source) if (source / "lt3d_synth.json").is_file() else [
            f"{source}: missing"]
    if problems:
        log.warning("dataset %s is damaged (%s); ingesting it again", name,
                    "; ".join(problems[:3]))
        return None
    return str(want)


def _synth_source(step: Step, store: Store, key: str, source: Mapping[str, Any],
                  force: bool) -> Path:
    """The committed synthetic source of ``key``, generated (or repaired) as needed.

    The caller holds the dataset's lock. A source whose files differ from its record is
    generated again (the same seed gives the same bytes).
    """
    from lt3d.io.integrity import record_files, verify
    from lt3d.io.store import commit_dir

    final = store.root / "sources" / key
    if (final / "lt3d_synth.json").is_file() and not force:
        problems = verify(final)
        if not problems:
            return final
        log.warning("source %s is damaged (%s); generating it again", key,
                    "; ".join(problems[:3]))
    from lt3d.synth.generate import generate

    partial = _synth_partial(store, key)
    staged = partial / "_scenes"

    def staged_or_written(fn: Callable[[Any], dict[str, Any]], jobs: list[Any]
                          ) -> Iterator[dict[str, Any]]:
        for i, job in enumerate(jobs):
            done = staged / f"{job.name}.json"
            yield json.loads(done.read_text()) if done.is_file() else fn(job)
            for listener in SCENE_PROGRESS:
                listener(step.slot, i + 1, len(jobs))

    generate(partial, **_synth_args(source), scene_map=staged_or_written, resume=True)
    shutil.rmtree(staged, ignore_errors=True)
    record_files(partial)
    commit_dir(partial, final)
    return final


def _synth_av2_source(store: Store, key: str, source: Mapping[str, Any], force: bool) -> Path:
    """The committed AV2-format synthetic source of ``key`` (:mod:`lt3d.synth.av2`).

    Generated in one piece into a staging folder, recorded and committed (the caller holds the
    dataset's lock); a source whose files differ from their record is generated again.
    """
    from lt3d.io.integrity import record_files, verify
    from lt3d.io.store import commit_dir
    from lt3d.synth.av2 import generate_av2

    final = store.root / "sources" / key
    if (final / "lt3d_synth.json").is_file() and not force:
        problems = verify(final)
        if not problems:
            return final
        log.warning("source %s is damaged (%s); generating it again", key,
                    "; ".join(problems[:3]))
    partial = _synth_partial(store, key)
    if partial.exists():
        shutil.rmtree(partial)
    args = _synth_args(source)
    generate_av2(partial, logs=args["scenes"], sweeps_per_log=args["samples_per_scene"],
                 seed=args["seed"], val_logs=args["val_scenes"],
                 instances_per_log=args["instances_per_scene"],
                 metadata_only=args["metadata_only"])
    record_files(partial)
    commit_dir(partial, final)
    return final


def _synth_args(source: Mapping[str, Any]) -> dict[str, Any]:
    """The :func:`lt3d.synth.generate.generate` size arguments of a synthetic source."""
    val, per_scene = source.get("val_scenes"), source.get("instances_per_scene")
    return {"scenes": int(source["scenes"]), "samples_per_scene": int(source["samples_per_scene"]),
            "seed": int(source["seed"]), "val_scenes": None if val is None else int(val),
            "instances_per_scene": None if per_scene is None else int(per_scene),
            "metadata_only": bool(source.get("metadata_only", False))}


def _dataset_has_images(store: Store, upstream: Upstream) -> bool:
    """Whether the dataset of the run's evaluations has camera images (the report's gallery).

    A metadata-only world has the same tables, so the same evaluation keys, as the full one:
    the report key tells the two apart by this (:func:`lt3d.reports.gallery.has_images`).
    """
    from lt3d.reports.sensors import has_images

    evals = [r for r in upstream.values() if r.stage == "evaluate"]
    if not evals:
        return True
    try:
        summary = json.loads((Path(evals[0].ref["path"]) / "metrics_summary.json").read_text())
        ds = store.open_dataset(str(summary["dataset"]["name"]))
    except (OSError, ValueError, KeyError, TypeError, LT3DError):
        return True
    return has_images(ds.dataroot, lambda: ds.read("sensors", columns=[
        "file_path", "camera_intrinsic"]))


def _synth_partial(store: Store, key: str) -> Path:
    """The staging folder of a synthetic source (per-scene results in ``_scenes/``)."""
    return store.root / "sources" / f"{key}.partial"


def _synth_jobs(step: Step, store: Store) -> tuple[str, list[Any]]:
    from lt3d.synth.generate import plan_scenes

    inputs = _ingest_inputs(step.params)
    key = f"{step.params['dataset']}-{_hash(inputs)}"
    return key, plan_scenes(_synth_partial(store, key), **_synth_args(step.params["source"]))[1]


def ingest_scenes(step: Step, upstream: Upstream, store: Store) -> list[str]:
    """The scenes of a synthetic source still to write.

    None for a nuScenes source (a version is one set of JSON tables, ingested as one task) or
    when the source exists.
    """
    source = step.params["source"]
    if source["kind"] != "synth" or source.get("format") == "av2":
        return []  # an AV2-format world is written in one piece (_synth_av2_source)
    key, jobs = _synth_jobs(step, store)
    if (store.root / "sources" / key / "lt3d_synth.json").is_file():
        return []
    staged = _synth_partial(store, key) / "_scenes"
    return [j.name for j in jobs if not (staged / f"{j.name}.json").is_file()]


def ingest_scene(step: Step, upstream: Upstream, scene: str, store: Store) -> str:
    """Write one scene of a synthetic source into its staging folder; return the scene."""
    from lt3d.synth.generate import write_scene

    key, jobs = _synth_jobs(step, store)
    job = next((j for j in jobs if j.name == scene), None)
    if job is None:
        raise InputError(f"expected a scene of the synthetic source, got {scene!r}",
                         field="scene")
    name = str(step.params["dataset"])
    done = _synth_partial(store, key) / "_scenes" / f"{scene}.json"
    with store.lock("dataset", name, shared=True), store.lock("source", f"{key}.{scene}"):
        if done.is_file() or (store.root / "sources" / key / "lt3d_synth.json").is_file():
            return scene  # written by another run meanwhile
        result = write_scene(job)
        write_json_atomic(done, result)
    return scene


# -- detect ----------------------------------------------------------------------------------
def _detector_job(step: Step, upstream: Upstream, store: Store) -> tuple[Any, ...]:
    """(spec, dataset, split, compute_scene or None for imports) of a detect step."""
    from lt3d.detections.cache import DetectorSpec
    from lt3d.detectors.registry import get_detector
    from lt3d.detectors.scene import load_scene
    from lt3d.detectors.sim import detector_params, taxonomy_of_dataset

    p = step.params
    ds = store.open_dataset(upstream["dataset"].ref["dataset"])
    reg = get_detector(str(p["name"]))
    taxonomy = taxonomy_of_dataset(ds)
    params, version = detector_params(reg, dict(p.get("params") or {}), taxonomy)
    seed = int(p.get("seed", 0))
    # learned detectors: the weights' digest and the model config, not paths (as run_detector)
    weights, key_params = reg.identity(params) if reg.identity is not None else (None, params)
    spec = DetectorSpec(
        name=str(p["name"]), version=version,
        config={"params": key_params, "seed": seed, "simulated": reg.simulated},
        weights=weights, taxonomy=taxonomy, kind="3d" if reg.table == "detections_3d" else "2d",
        modality="lidar" if reg.modality == "lidar" else "camera",
    )

    def compute(scene: str) -> pa.Table:
        return reg.run(load_scene(ds, scene), ds.dataroot, seed, params)

    return spec, ds, str(p["split"]), compute, {"simulated": reg.simulated,
                                                 "description": reg.description}


def detect_scenes(step: Step, upstream: Upstream, store: Store) -> list[str]:
    """The scenes a detect step still has to compute (empty when cached or an import)."""
    if step.params.get("import"):
        return []
    spec, ds, split, _, _ = _detector_job(step, upstream, store)
    return DetectionCache(store).missing_scenes(spec, ds, split)


def detect_scene(step: Step, upstream: Upstream, scene: str, store: Store) -> str:
    """Compute one scene of a detect step into the entry's staging area; return the scene."""
    spec, ds, split, compute, _ = _detector_job(step, upstream, store)
    DetectionCache(store).stage_scene(spec, ds, split, scene, compute)
    return scene


def detect(step: Step, upstream: Upstream, store: Store) -> StageResult:
    """Run (or import) one detector on one split into the detection cache; ``ref``: ``table``."""
    t0 = time.perf_counter()
    p = step.params
    cache = DetectionCache(store)
    if p.get("import"):
        from lt3d.detections.stage import import_detections

        imp = dict(p["import"])
        ds = store.open_dataset(upstream["dataset"].ref["dataset"])
        split = str(p["split"])
        paths = dict(imp["paths"])
        if split not in paths:
            raise InputError(f"expected an import path for split {split!r}, got {list(paths)}",
                             field=f"detectors.{p['role']}.import.paths")
        entry = import_detections(
            cache, str(imp["format"]), paths[split], ds, split, str(p["name"]),
            version=str(imp.get("version", "import")),
            taxonomy=str(imp.get("taxonomy", "nuscenes-lt3d")))
    else:
        spec, ds, split, compute, notes = _detector_job(step, upstream, store)
        todo = cache.missing_scenes(spec, ds, split)
        entry = cache.run(spec, ds, split, _counting(step.slot, len(todo), compute), notes=notes,
                          force=bool(p.get("_force")))
    inputs = {"detector": p["name"], "config": str(entry.manifest["config_hash"])[:16],
              "dataset": ds.fingerprint[:16], "split": p["split"]}
    return _result(step, store, p, entry.key, entry.status, t0, inputs,
                   {"table": entry.table, "rows": entry.rows})


# -- calibrate -------------------------------------------------------------------------------
def calibrate(step: Step, upstream: Upstream, store: Store) -> StageResult:
    """Tune a late-fusion method's per-class parameters on the calibrate split."""
    from lt3d.fusion.calibrate import calibrate as tune

    t0 = time.perf_counter()
    p = step.params
    ds = upstream["dataset"].ref["dataset"]
    lidar, camera = upstream["lidar"].key, upstream["camera"].key
    res = tune(str(p["method"]), ds, str(p["split"]), lidar, camera, store,
               grid=p.get("grid") or None, train_split=str(p["train_split"]),
               params=dict(p.get("params") or {}), force=bool(p.get("_force")))
    inputs = {"method": p["method"], "params": _hash(p.get("params") or {}),
              "grid": _hash(p.get("grid") or {}), "lidar": lidar, "camera": camera,
              "split": p["split"], "train_split": p["train_split"]}
    return _result(step, store, p, res.key, res.status, t0, inputs,
                   {"accepted": bool(res.artifact["accepted"])})


# -- fuse ------------------------------------------------------------------------------------
def _fuse_args(step: Step, upstream: Upstream) -> dict[str, Any]:
    p = step.params
    cal = upstream.get("calibration")
    return {"method": str(p["method"]), "dataset": upstream["dataset"].ref["dataset"],
            "split": str(p["split"]), "lidar_key": upstream["lidar"].key,
            "camera_key": upstream["camera"].key if "camera" in upstream else None,
            # a calibration's params already hold the fixed overrides it started from
            "params": None if cal is not None else (dict(p.get("params") or {}) or None),
            "calibration": cal.key if cal is not None else None}


def fuse_scenes(step: Step, upstream: Upstream, store: Store) -> list[str]:
    """The scenes a fuse step still has to compute."""
    from lt3d.fusion.run import fuse_job

    spec, ds, split, _, _ = fuse_job(**_fuse_args(step, upstream), store=store)
    return DetectionCache(store).missing_scenes(spec, ds, split)


#: The last fuse job of this process: a worker fusing a batch of scenes of one step reads the
#: inputs' entries once, not once per scene (which grew with scenes x rows).
_FUSE_JOB: list[tuple[str, Any]] = []


def fuse_scene(step: Step, upstream: Upstream, scene: str, store: Store) -> str:
    """Fuse one scene into the fused entry's staging area; return the scene."""
    from lt3d.fusion.run import fuse_job

    args = _fuse_args(step, upstream)
    key = json.dumps([str(store.root.resolve()), args], sort_keys=True, default=str)
    if not _FUSE_JOB or _FUSE_JOB[0][0] != key:
        _FUSE_JOB.clear()
        _FUSE_JOB.append((key, fuse_job(**args, store=store)))
    spec, ds, split, compute, _ = _FUSE_JOB[0][1]
    DetectionCache(store).stage_scene(spec, ds, split, scene, compute)
    return scene


def fuse(step: Step, upstream: Upstream, store: Store) -> StageResult:
    """Fuse LiDAR with camera detections (after calibration, when the plan has one)."""
    from lt3d.fusion.run import fuse_job

    t0 = time.perf_counter()
    p = step.params
    args = _fuse_args(step, upstream)
    spec, ds, split, compute, notes = fuse_job(**args, store=store)
    cache = DetectionCache(store)
    todo = cache.missing_scenes(spec, ds, split)
    entry = cache.run(spec, ds, split, _counting(step.slot, len(todo), compute), notes=notes,
                      force=bool(p.get("_force")))
    inputs = {"method": p["method"], "params": _hash(p.get("params") or {}),
              "lidar": args["lidar_key"], "camera": args["camera_key"],
              "calibration": args["calibration"]}
    return _result(step, store, p, entry.key, entry.status, t0, inputs, {"rows": entry.rows})


# -- evaluate --------------------------------------------------------------------------------
def evaluate(step: Step, upstream: Upstream, store: Store) -> StageResult:
    """Evaluate a method's 3D detections under a preset into ``<store>/evaluations/<key>/``.

    ``ref``: ``path``, ``method``, ``preset``, ``detections`` (the evaluated key) and the
    headline figures (``summary``: All/Many/Medium/Few, mAP_H, NDS) for the run table. An AV2
    preset (``av2``, ``av2-lt3d``) runs :func:`lt3d.metrics.av2.run.run_evaluate_av2` on the
    dataset's split, with the per-box tables and without the nuScenes-style breakdowns.
    """
    from lt3d.metrics.run import run_evaluate

    t0 = time.perf_counter()
    p = step.params
    det = upstream["detections"]
    ds = store.open_dataset(upstream["dataset"].ref["dataset"])
    preset, av2 = _eval_preset(str(p["preset"]))
    # the breakdowns are the nuScenes-style evaluator's (an AV2 preset has none)
    breakdowns = () if av2 else tuple(p.get("breakdowns") or ())
    inputs = {"detections": det.key, "preset": preset.name, "preset_config": preset.config_hash(),
              "dataset": ds.fingerprint[:16], "split": p["split"],
              "breakdowns": ",".join(breakdowns), "version": STAGE_VERSIONS["evaluate"]}
    key = f"{preset.name}-{_hash(inputs)}"
    final = store.root / "evaluations" / key
    force = bool(p.get("_force"))
    status = "cached"
    if force or not _intact(final, "_manifest.json"):
        with store.lock("evaluation", key):
            if force or not _intact(final, "_manifest.json"):
                status = "computed"
                if final.exists() and not (final / "metrics_summary.json").is_file():
                    remove_dir(final)  # damaged beyond what replacing an evaluation allows
                manifest = {"key": key, "inputs": inputs, "method": p["method"],
                            "lt3d_version": lt3d.__version__, "schema_version": SCHEMA_VERSION}
                if av2:  # lt3d.metrics.av2.run: the cached boxes taken to their sweeps' frames
                    from lt3d.metrics.av2.run import run_evaluate_av2

                    run_evaluate_av2(det.key, preset.name, final, dataset=ds.name,
                                     split=str(p["split"]), store=store, manifest=manifest)
                else:
                    run_evaluate(det.key, ds.name, str(p["split"]), preset.name, final, store,
                                 breakdowns, manifest=manifest)
    summary = json.loads((final / "metrics_summary.json").read_text())
    return _result(step, store, p, key, status, t0, inputs, {
        "path": str(final), "method": p["method"], "preset": preset.name,
        "detections": det.key, "headline": headline(summary),
        "calibration": upstream["calibration"].key if "calibration" in upstream else None,
    })


def _eval_preset(name: str) -> tuple[Any, bool]:
    """The evaluation preset ``name`` (nuScenes-style or AV2) and whether it is an AV2 one."""
    from lt3d.metrics.presets import load_preset, preset_kind

    if preset_kind(name) == "av2":
        from lt3d.metrics.av2.config import load_av2_preset

        return load_av2_preset(name), True
    return load_preset(name), False


def _mean(values: Any) -> float | None:
    """The mean of numbers (a table of numbers counts as its own mean); None for none."""
    vals = [_mean(v.values()) if isinstance(v, Mapping) else v for v in values]
    nums = [float(v) for v in vals if v is not None]
    return sum(nums) / len(nums) if nums else None


def av2_headline(summary: Mapping[str, Any]) -> dict[str, float | None]:
    """The headline figures of an AV2 summary (:func:`headline`'s keys, CDS for NDS).

    ``All``: the average AP (``average.AP``, av2's mean over the categories); Many / Medium /
    Few: the groups' mAP at LCA 0 where the summary has groups (``av2-lt3d``); mAP_H at LCA 1
    and 2: the mean of the level's ``label_aps`` (or its ``mean_ap``); ``CDS``: the average CDS.
    """
    avg = summary["average"]
    out: dict[str, float | None] = {"All": float(avg["AP"])}
    groups: Mapping[str, Any] = summary.get("groups") or {}
    if groups and all(str(k).startswith("LCA") for k in groups):  # {level: {group: mAP}}
        groups = {g: {lv: row[g] for lv, row in groups.items() if g in row}
                  for g in ("All", "Many", "Medium", "Few")}
    for g in ("Many", "Medium", "Few"):
        v = groups.get(g)
        v = v.get("LCA0") if isinstance(v, Mapping) else v
        out[g] = float(v) if v is not None else None
    hier: Mapping[str, Any] = summary.get("hierarchy") or {}
    for level in ("LCA1", "LCA2"):
        block = hier.get(level)
        if not isinstance(block, Mapping):
            out[f"mAP_H {level}"] = None
        elif block.get("mean_ap") is not None:
            out[f"mAP_H {level}"] = float(block["mean_ap"])
        else:
            out[f"mAP_H {level}"] = _mean((block.get("label_aps") or {}).values())
    out["CDS"] = float(avg["CDS"]) if avg.get("CDS") is not None else None
    return out


def headline(summary: Mapping[str, Any]) -> dict[str, float | None]:
    """All/Many/Medium/Few mAP (LCA0), mAP_H at LCA1/LCA2 and NDS of a summary.

    An AV2 preset's summary: :func:`av2_headline` (CDS instead of NDS).
    """
    if is_av2_summary(summary):
        return av2_headline(summary)
    out: dict[str, float | None] = {}
    groups = summary.get("groups") or {}
    for g in ("All", "Many", "Medium", "Few"):
        out[g] = float(groups[g]["LCA0"]) if g in groups else (
            float(summary["mean_ap"]) if g == "All" else None)
    hier = summary.get("hierarchy") or {}
    for level in ("LCA1", "LCA2"):
        out[f"mAP_H {level}"] = float(hier[level]["mean_ap"]) if level in hier else None
    out["NDS"] = float(summary["nd_score"])
    return out


# -- ablate ----------------------------------------------------------------------------------
def ablate(step: Step, upstream: Upstream, store: Store) -> StageResult:
    """The fusion ablation (LiDAR, +MMF, +MMLF, +calibration, +prior), as a JSON artifact.

    Written to ``<store>/ablation/<key>.json``. Its calibrated MMLF rows are tuned on the
    evaluated split itself, as the paper's ablation is.
    """
    from lt3d.fusion.ablate import ablate as run_ablation
    from lt3d.fusion.ablate import matching_grid

    t0 = time.perf_counter()
    p = step.params
    keys = {role: upstream[role].key for role in ("lidar", "camera_2d", "camera_3d")}
    inputs = {**keys, "split": p["split"], "train_split": p["train_split"],
              "grid": _hash(p.get("grid") or {}), "version": STAGE_VERSIONS["ablate"]}
    key = f"ablation-{_hash(inputs)}"
    path = store.root / "ablation" / f"{key}.json"
    grid_path = path.with_name(f"{key}-grid.json")
    force = bool(p.get("_force"))
    status = "cached"
    if force or not (_json_ok(path) and _json_ok(grid_path)):
        with store.lock("ablation", key):
            if force or not (_json_ok(path) and _json_ok(grid_path)):
                status = "computed"
                ds = upstream["dataset"].ref["dataset"]
                rows = run_ablation(ds, str(p["split"]), keys["lidar"], keys["camera_2d"],
                                    keys["camera_3d"], store, train_split=str(p["train_split"]),
                                    grid=p.get("grid") or None)
                cells = matching_grid(ds, str(p["split"]), keys["lidar"], keys["camera_2d"],
                                      keys["camera_3d"], store)
                # the grid first: the rows file is what marks the artifact complete
                write_json_atomic(grid_path, [c.as_dict() for c in cells])
                write_json_atomic(path, [r.as_dict() for r in rows])
    return _result(step, store, p, key, status, t0, inputs,
                   {"path": str(path), "grid": str(grid_path)})


# -- report ----------------------------------------------------------------------------------
def report(step: Step, upstream: Upstream, store: Store) -> StageResult:
    """The shared part of the run's report, in ``<store>/reports/<key>/``.

    Key: every evaluation key of the run (and the ablation's) and the report version; an
    unchanged re-run finds it. Its content depends on those keys only: the document, its
    figures and a page of that shared part, which names no run (see :mod:`lt3d.reports.html`).
    Each run's own page (its status, end time and stages) is rendered from it when the run
    ends (:meth:`lt3d.pipeline.benchmark.BenchmarkRun.finish`), so a cached re-run gets its
    own page. ``ref``: ``dir`` (the folder), ``html`` and ``markdown`` (the shared page).
    """
    t0 = time.perf_counter()
    p = step.params
    evals = sorted((r.ref["method"], r.ref["preset"], r.key) for s, r in upstream.items()
                   if r.stage == "evaluate")
    inputs = {"evaluations": _hash(evals), "version": STAGE_VERSIONS["report"]}
    if "ablation" in upstream:
        inputs["ablation"] = upstream["ablation"].key
    for method, preset, key in evals:
        inputs[f"{method}/{preset}"] = key
    if not _dataset_has_images(store, upstream):
        inputs["images"] = False  # a metadata-only dataset: the gallery shows BEV views only
    key = f"report-{_hash(inputs)}"
    final = store.root / "reports" / key
    force = bool(p.get("_force"))
    status = "cached"
    if force or not _intact(final, "report.html"):
        with store.lock("report", key):
            if force or not _intact(final, "report.html"):
                status = "computed"
                writer = REPORT_WRITER.get("write")
                if writer is None:
                    raise LT3DError("no report writer registered")
                writer(store, str(p["run_id"]), final)
    return _result(step, store, p, key, status, t0, inputs,
                   {"dir": str(final), "html": str(final / "report.html"),
                    "markdown": str(final / "report.md")})


def _default_report_writer(store: Store, run_id: str, out_dir: Path) -> None:
    """The shared part of ``run_id``'s report (:func:`lt3d.reports.html.write_shared_report`)."""
    from lt3d.reports.html import write_shared_report

    write_shared_report(store, run_id, out_dir)


#: The report writer (replaceable in tests); ``write(store, run_id, out_dir)``.
REPORT_WRITER: dict[str, Callable[[Store, str, Path], None]] = {
    "write": _default_report_writer}


# -- integrity -------------------------------------------------------------------------------
def _intact(folder: Path, marker: str) -> bool:
    """Whether a committed artifact folder exists with ``marker`` and matches its file record.

    A damaged one is reported (and then recomputed by the caller).
    """
    from lt3d.io.integrity import verify

    if not (folder / marker).is_file():
        return False
    problems = verify(folder)
    if problems:
        log.warning("%s is damaged (%s); computing it again", folder, "; ".join(problems[:3]))
        return False
    return True


def _json_ok(path: Path) -> bool:
    """Whether a single-file JSON artifact exists and parses."""
    if not path.is_file():
        return False
    try:
        json.loads(path.read_text())
    except (OSError, ValueError):
        log.warning("%s is damaged (not JSON); computing it again", path)
        return False
    return True


# -- dispatch --------------------------------------------------------------------------------
def _result(step: Step, store: Store, params: Mapping[str, Any], key: str, status: str,
            t0: float, inputs: Mapping[str, Any], ref: Mapping[str, Any]) -> StageResult:
    config = str(params.get("_config", "default"))
    reason = explain(store, config, step.slot, key, inputs, status)
    res = StageResult(step.stage, step.slot, key, status, reason, time.perf_counter() - t0,
                      dict(inputs), dict(ref))
    remember(store, config, res)
    log.info("%-28s %-9s %s (%s)", step.slot, status, key, reason)
    return res


StageFn = Callable[[Step, Upstream, Store], StageResult]

STAGES: dict[str, StageFn] = {
    "ingest": ingest, "detect": detect, "calibrate": calibrate, "fuse": fuse,
    "evaluate": evaluate, "ablate": ablate, "report": report,
}
#: Stages that can fan out per scene: (scenes still to compute, compute one scene).
SCENE_STAGES: dict[str, tuple[Callable[[Step, Upstream, Store], list[str]],
                              Callable[[Step, Upstream, str, Store], str]]] = {
    "ingest": (ingest_scenes, ingest_scene), "detect": (detect_scenes, detect_scene),
    "fuse": (fuse_scenes, fuse_scene),
}


def run_step(step: Step, upstream: Upstream, store: Store, *,
             fanned_out: bool = False) -> StageResult:
    """Run one step (its stage function) with the results of the slots it needs.

    ``fanned_out``: the runner has just computed the step's scenes elsewhere (``SCENE_STAGES``),
    so an entry the stage finds fully staged was computed by this run, not resumed.
    """
    fn = STAGES.get(step.stage)
    if fn is None:
        raise LT3DError(f"unknown stage {step.stage!r}; expected one of {sorted(STAGES)}")
    faults.SLOT[0] = step.slot
    result = fn(step, {role: upstream[slot] for role, slot in step.needs.items()}, store)
    if fanned_out and result.status.startswith("resumed"):
        result = replace(result, status="computed")
    return result
