"""Store upkeep: verify every committed artifact (``lt3d check``) and collect garbage (``lt3d gc``).

What a store holds, by folder: ``datasets/<name>/``, ``sources/<key>/``, ``detections/<key>/``,
``evaluations/<key>/``, ``reports/<key>/`` (folders with a file record, see
:mod:`lt3d.io.integrity`), ``runs/<run_id>/`` (a run's report page),
``calibration/<key>.json``, ``ablation/<key>.json`` (single JSON files written atomically),
``artifacts/`` (small pipeline records: ``artifacts/checks/<key>.json`` says which data checks
passed on which artifacts), ``registry.duckdb`` and ``.locks/``.

Debris is what a writer leaves when it dies before committing: staging folders
(``.*.staging-*``, ``<key>.partial``), moved-aside folders (``.trash-*``) and temporary files
(``.*.tmp-*``). Debris whose writer still holds its lock is never touched.

An artifact is *referenced* when a run of the registry recorded its key (any stage), or, for a
detection entry, when another referenced entry names it (a fused entry's LiDAR and camera
inputs). A passed-checks record is *stale* when the run that wrote it is not in the registry or
a dataset or key it names is no longer in the store; ``lt3d gc`` removes stale records (a record
only saves a run of the checks on exactly the artifacts it names).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lt3d.io.integrity import verify
from lt3d.io.locks import is_locked, remove_free_locks
from lt3d.io.store import Store, remove_dir

#: Folders of committed artifact folders -> the lock kind of their keys.
FOLDER_KINDS = {"datasets": "dataset", "sources": "dataset", "detections": "detections",
                "evaluations": "evaluation", "reports": "report", "runs": "report"}
#: Folders of single-file JSON artifacts -> the lock kind.
FILE_KINDS = {"calibration": "calibration", "ablation": "ablation"}
#: Records of the data checks that passed on a set of artifacts (lt3d.pipeline.benchmark).
CHECKS_FOLDER = "artifacts/checks"
_DEBRIS_RE = re.compile(r"^\.(.+?)\.(staging|tmp|trash)-|^\.trash-(.+)-[0-9a-f]{8}$")


@dataclass(frozen=True)
class Finding:
    """One thing found in the store.

    Attributes:
        kind: ``damaged``, ``debris``, ``stale`` (a passed-checks record) or ``unreferenced``.
        folder: the store folder (``detections``, ``evaluations``, ...).
        key: the artifact's key (file or folder name).
        path: the path.
        detail: what is wrong.
    """

    kind: str
    folder: str
    key: str
    path: Path
    detail: str


def _children(folder: Path) -> list[Path]:
    return sorted(folder.iterdir()) if folder.is_dir() else []


def _source_dataset(key: str) -> str:
    """The dataset name of a source key (``<dataset>-<16 hex>``)."""
    return key.rsplit("-", 1)[0]


def _debris_key(name: str) -> str | None:
    if name.endswith(".partial"):
        return name.removesuffix(".partial").lstrip(".").split(".partial")[0]
    m = _DEBRIS_RE.match(name)
    if m is None:
        return None
    return m.group(1) or m.group(3)


def scan(store: Store, *, deep: bool = False) -> list[Finding]:
    """Damaged artifacts and debris (``deep``: SHA-256 of every file, not only changed ones)."""
    out: list[Finding] = []
    root = store.root
    for folder, lock_kind in FOLDER_KINDS.items():
        for path in _children(root / folder):
            name = path.name
            debris = _debris_key(name) if (name.startswith(".") or name.endswith(".partial")) \
                else None
            if debris is not None:
                owner_key = debris if folder != "sources" else _source_dataset(debris)
                if is_locked(root, lock_kind, owner_key) is None and \
                        is_locked(root, lock_kind, debris) is None:
                    out.append(Finding("debris", folder, debris, path,
                                       "left by an interrupted writer"))
                continue
            if name.startswith(".") or not path.is_dir():
                continue
            problems = verify(path, deep=deep)
            if problems:
                out.append(Finding("damaged", folder, name, path, "; ".join(problems[:5])))
    for folder in FILE_KINDS:
        for path in _children(root / folder):
            if path.name.startswith("."):
                if _debris_key(path.name) is not None:
                    out.append(Finding("debris", folder, path.name, path, "temporary file"))
                continue
            if path.suffix != ".json":
                continue
            try:
                json.loads(path.read_text())
            except (OSError, ValueError) as exc:
                out.append(Finding("damaged", folder, path.stem, path, f"not JSON ({exc})"))
    return out


def referenced_keys(store: Store) -> set[str]:
    """Every key a run of the registry recorded, the inputs those entries name, the run ids.

    A run's own report page is ``runs/<run_id>/``.
    """
    from lt3d.pipeline.registry import Registry

    keys: set[str] = set()
    with Registry(store).read() as con:
        keys.update(str(r) for (r,) in con.execute("select run_id from runs").fetchall())
        for (key,) in con.execute("select distinct key from run_stages where key is not null"
                                  ).fetchall():
            keys.add(str(key))
        for row in con.execute("select detections_key, evaluation_key, calibration_key from"
                               " run_methods").fetchall():
            keys.update(str(k) for k in row if k)
    # A fused entry's inputs (and a calibration's) are referenced through it.
    det = store.root / "detections"
    frontier = [k for k in keys if (det / k).is_dir()]
    while frontier:
        key = frontier.pop()
        try:
            manifest: dict[str, Any] = json.loads((det / key / "_manifest.json").read_text())
        except (OSError, ValueError):
            continue
        text = json.dumps(manifest.get("inputs", {}))
        for other in re.findall(r"[A-Za-z0-9][A-Za-z0-9._-]*-[0-9a-f]{16}", text):
            if other not in keys and (det / other).is_dir():
                keys.add(other)
                frontier.append(other)
    return keys


def _artifact_key(folder: str, path: Path) -> str:
    return path.stem if folder in FILE_KINDS else path.name


def unreferenced(store: Store) -> list[Finding]:
    """Committed artifacts no run of the registry refers to (see the module docstring)."""
    keys = referenced_keys(store)
    ingest = store.root / "artifacts" / "ingest"
    # sources and datasets are referenced through the ingest records of referenced keys
    datasets, sources = set(), set()
    for path in _children(ingest):
        if path.stem in keys:
            sources.add(path.stem)
            try:
                datasets.add(str(json.loads(path.read_text())["dataset"]))
            except (OSError, ValueError, KeyError, TypeError):
                pass
    out = []
    for folder in (*FOLDER_KINDS, *FILE_KINDS):
        for path in _children(store.root / folder):
            if path.name.startswith(".") or path.name.endswith(".partial"):
                continue
            key = _artifact_key(folder, path)
            if folder == "ablation":
                key = key.removesuffix("-grid")
            known = (datasets if folder == "datasets" else sources if folder == "sources"
                     else keys)
            if key not in known:
                out.append(Finding("unreferenced", folder, key, path,
                                   "no run of the registry refers to it"))
    return out


def _in_store(root: Path, key: str) -> bool:
    """Whether an artifact of any kind (or a source's ingest record) has this key."""
    return (any((root / folder / key).is_dir() for folder in FOLDER_KINDS)
            or any((root / folder / f"{key}.json").is_file()
                   for folder in (*FILE_KINDS, "artifacts/ingest")))


def stale_checks(store: Store, keys: set[str]) -> list[Finding]:
    """Passed-checks records that cannot be used again (kind ``stale``; see the module docstring).

    Removing one costs at most one run of the checks, so ``lt3d gc`` removes them by default.
    """
    out = []
    root = store.root
    for path in _children(root / CHECKS_FOLDER):
        if path.suffix != ".json" or path.name.startswith("."):
            continue
        try:
            rec = json.loads(path.read_text())
            run_id = str(rec["run_id"])
            names = [str(d) for d in rec["datasets"]]
            artifacts = [str(k) for k in rec["keys"]]
        except (OSError, ValueError, KeyError, TypeError):
            out.append(Finding("stale", CHECKS_FOLDER, path.stem, path,
                               "not a passed-checks record"))
            continue
        gone = [d for d in names if not (root / "datasets" / d).is_dir()]
        gone += [k for k in artifacts if not _in_store(root, k)]
        if run_id not in keys:
            out.append(Finding("stale", CHECKS_FOLDER, path.stem, path,
                               f"its run {run_id} is not in the registry"))
        elif gone:
            out.append(Finding("stale", CHECKS_FOLDER, path.stem, path,
                               f"names artifacts no longer in the store: {', '.join(gone)}"))
    return out


def collect(store: Store, *, unreferenced_too: bool = False, dry_run: bool = False
            ) -> list[Finding]:
    """Remove debris and damaged artifacts (and, if asked, unreferenced ones); return them.

    Each removal holds the artifact's lock, so nothing a live writer is using is touched.
    """
    found = [f for f in scan(store) if f.kind in ("debris", "damaged")]
    found += stale_checks(store, referenced_keys(store))
    if unreferenced_too:
        seen = {f.path for f in found}
        found += [f for f in unreferenced(store) if f.path not in seen]
    if dry_run:
        return found
    kinds = {**FOLDER_KINDS, **FILE_KINDS, CHECKS_FOLDER: "checks"}
    removed = []
    for f in found:
        key = f.key if f.folder != "ablation" else f.key.removesuffix("-grid")
        lock_kind = kinds[f.folder]
        if f.folder == "sources":
            continue  # sources are removed through their dataset's lock below
        if f.kind == "debris" and is_locked(store.root, lock_kind, key) is not None:
            continue
        with store.lock(lock_kind, key):
            _remove(f.path)
        removed.append(f)
    for f in found:
        if f.folder == "sources":
            with store.lock("dataset", _source_dataset(f.key)):
                _remove(f.path)
            removed.append(f)
    remove_free_locks(store.root)
    return removed


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        remove_dir(path)
    else:
        path.unlink(missing_ok=True)
        if path.suffix == ".json" and path.parent.name == "ablation":
            path.with_name(f"{path.stem}-grid.json").unlink(missing_ok=True)
