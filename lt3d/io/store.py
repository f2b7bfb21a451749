"""The store: one root folder holding ingested datasets (and, later, stage artifacts).

The root is ``--store DIR``, else ``$LT3D_STORE``, else ``./data``. A dataset lives in
``<root>/datasets/<name>/`` as one Parquet file per table plus ``_manifest.json``. Datasets are
committed atomically: built in a staging folder beside the target and renamed into place, so a
failed or interrupted ingestion never leaves a half-written dataset visible.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.errors import InputError, UnknownName
from lt3d.io import faults
from lt3d.io.integrity import sha256_file
from lt3d.io.parquet import read_table

_HOST = socket.gethostname().replace("/", "_")
_STAGING_RE = re.compile(r"^\..*\.staging-(.+)-([0-9]+)-[0-9a-f]{8}$")
DATASET_TABLES = ("scenes", "samples", "sensors", "sweeps", "annotations")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def in_split(splits: pa.ChunkedArray | pa.Array, split: str) -> pa.BooleanArray:
    """Per row of a ``splits`` list column (scenes or samples): whether ``split`` is in it."""
    flat_hit = pc.equal(pc.list_flatten(splits), split).to_numpy(zero_copy_only=False)
    parents = pc.list_parent_indices(splits).to_numpy()
    mask = np.zeros(len(splits), dtype=bool)
    mask[parents[flat_hit]] = True
    return pa.array(mask)


def default_root() -> Path:
    """The store root from ``$LT3D_STORE``, else ``./data``."""
    return Path(os.environ.get("LT3D_STORE", "data"))


def check_name(name: str) -> str:
    """Validate a dataset name (letters, digits, ``.``, ``_``, ``-``; no path separators)."""
    if not _NAME_RE.match(name):
        raise InputError(f"expected a dataset name of [A-Za-z0-9._-], got {name!r}")
    return name


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes."""
    return sha256_file(path)


@dataclass(frozen=True)
class Dataset:
    """An ingested dataset in the store."""

    name: str
    path: Path
    manifest: dict[str, Any]

    @property
    def dataroot(self) -> Path:
        """The source dataset root the file paths in ``sensors``/``sweeps`` are relative to.

        A relative ``dataroot`` in the manifest is relative to the dataset folder itself (an
        MCAP ingest stores its sensor files there: ``"."``).
        """
        root = Path(self.manifest["dataroot"])
        return root if root.is_absolute() else self.path / root

    @property
    def fingerprint(self) -> str:
        """Content hash of the dataset's tables."""
        return str(self.manifest["fingerprint"])

    def class_column(self, taxonomy: str) -> str:
        """The ``annotations`` column holding the classes of ``taxonomy``.

        ``class_<taxonomy with _>``, unless the manifest's ``class_columns`` names another
        (an AV2 dataset keeps its ``av2-lt3d`` classes in ``class_nuscenes_lt3d``).
        """
        named = (self.manifest.get("class_columns") or {}).get(taxonomy)
        return str(named) if named else f"class_{taxonomy.replace('-', '_')}"

    def table_path(self, table: str) -> Path:
        """Path of one of the dataset's Parquet tables."""
        if table not in DATASET_TABLES:
            raise UnknownName(f"unknown dataset table {table!r}; expected one of {DATASET_TABLES}")
        return self.path / f"{table}.parquet"

    def read(self, table: str, columns: list[str] | None = None) -> pa.Table:
        """Read one of the dataset's tables, validated against its schema."""
        return read_table(self.table_path(table), table, columns=columns)


class Store:
    """A store rooted at ``root`` (see module docstring)."""

    def __init__(self, root: str | Path | None = None) -> None:
        self.root = Path(root) if root is not None else default_root()

    @property
    def datasets_dir(self) -> Path:
        """Folder of the ingested datasets."""
        return self.root / "datasets"

    def dataset_path(self, name: str) -> Path:
        """Where dataset ``name`` lives."""
        return self.datasets_dir / check_name(name)

    def list_datasets(self) -> list[str]:
        """Names of the committed datasets, sorted."""
        if not self.datasets_dir.is_dir():
            return []
        return sorted(
            p.name
            for p in self.datasets_dir.iterdir()
            if not p.name.startswith(".") and (p / "_manifest.json").is_file()
        )

    def open_dataset(self, name: str) -> Dataset:
        """Open a committed dataset.

        Raises:
            UnknownName: no such dataset in the store.
        """
        path = self.dataset_path(name)
        manifest = path / "_manifest.json"
        if not manifest.is_file():
            known = self.list_datasets()
            raise UnknownName(f"no dataset {name!r} in store {self.root}; datasets here: {known}")
        return Dataset(name, path, json.loads(manifest.read_text()))

    @contextmanager
    def stage_dataset(self, name: str) -> Iterator[Path]:
        """Build a dataset in a staging folder; commit it by rename when the block succeeds.

        A previous dataset of the same name is replaced only after the new one is complete
        (:func:`staged_dir`). On any error the staging folder is removed and the old dataset is
        left as it was. The dataset's lock is held meanwhile: one writer per dataset name.
        """
        with self.lock("dataset", check_name(name)), staged_dir(self.dataset_path(name)) as staging:
            yield staging

    def lock(self, kind: str, key: str, *, shared: bool = False) -> Any:
        """The lock of artifact ``kind``/``key`` in this store (:func:`lt3d.io.locks.key_lock`)."""
        from lt3d.io.locks import key_lock

        return key_lock(self.root, kind, key, shared=shared)


_RENAME_EXCHANGE = 2
_renameat2: Any = None


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2(RENAME_EXCHANGE)``); False if unsupported."""
    global _renameat2
    if _renameat2 is None:
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            fn = libc.renameat2
            fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                           ctypes.c_uint]
            _renameat2 = fn
        except (OSError, AttributeError):
            _renameat2 = False
    if _renameat2 is False:
        return False
    import ctypes

    at_fdcwd = -100
    rc = _renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (22, 38, 95):  # EINVAL, ENOSYS, EOPNOTSUPP: the file system cannot swap
        return False
    raise OSError(err, os.strerror(err), str(b))


def commit_dir(staging: Path, final: Path) -> None:
    """Put a complete staged folder at ``final``, replacing what was there, atomically.

    The one way lt3d commits a folder (datasets, cache entries, evaluation outputs, reports,
    sources). A reader sees the old folder or the new one, never a mix: the two are swapped in
    one ``renameat2(RENAME_EXCHANGE)`` where the file system allows it (else the old one is
    moved aside first, leaving a moment with no folder). The old folder is then deleted.
    """
    final.parent.mkdir(parents=True, exist_ok=True)
    faults.point("commit", final)
    if not final.exists():
        try:
            os.rename(staging, final)
            return
        except OSError as exc:
            if not final.exists():
                raise
            del exc  # appeared meanwhile: replace it below
    if final.is_file() or final.is_symlink():
        raise InputError("expected a folder (or nothing) to write into, got a file",
                         file=str(final))
    if _exchange(staging, final):
        shutil.rmtree(staging, ignore_errors=True)
        return
    trash = final.with_name(f".{final.name}.trash-{uuid.uuid4().hex[:8]}")
    os.replace(final, trash)
    os.replace(staging, final)
    shutil.rmtree(trash, ignore_errors=True)


def remove_dir(path: Path) -> None:
    """Delete a committed folder as one step for readers: moved aside (a rename), then removed.

    The aside name, ``.trash-<name>-<hex>``, is debris that ``lt3d gc`` finds if the removal is
    interrupted. Nothing happens when ``path`` does not exist.
    """
    if not path.exists():
        return
    trash = path.with_name(f".trash-{path.name}-{uuid.uuid4().hex[:8]}")
    os.replace(path, trash)
    shutil.rmtree(trash, ignore_errors=True)


def staging_path(final: Path) -> Path:
    """A fresh staging folder name beside ``final`` (hidden: readers skip dot names).

    The name holds the writer's host and pid: ``.<name>.staging-<host>-<pid>-<hex>``.
    """
    return final.with_name(f".{final.name}.staging-{_HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def remove_dead_staging(final: Path) -> list[Path]:
    """Remove staging folders beside ``final`` left by writers of this host that are gone.

    A writer killed before its commit leaves its staging folder; the next writer in the same
    folder removes it. Folders of other hosts, or of live processes, are left alone.
    """
    removed: list[Path] = []
    if not final.parent.is_dir():
        return removed
    for path in final.parent.iterdir():
        m = _STAGING_RE.search(path.name)
        if m is None or m.group(1) != _HOST or int(m.group(2)) == os.getpid():
            continue
        try:
            os.kill(int(m.group(2)), 0)
            continue  # alive
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        shutil.rmtree(path, ignore_errors=True)
        removed.append(path)
    return removed




@contextmanager
def staged_dir(final: Path, *, record: bool = True) -> Iterator[Path]:
    """A new staging folder beside ``final``, committed with :func:`commit_dir` on success.

    With ``record`` the folder's file record (:mod:`lt3d.io.integrity`) is written just before
    the commit. On any error (or interruption) the staging folder is removed and ``final`` is
    untouched.
    """
    final = Path(final)
    if final.is_file() or final.is_symlink():
        raise InputError("expected a folder (or nothing) to write into, got a file",
                         file=str(final))
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_dead_staging(final)
    staging = staging_path(final)
    staging.mkdir()
    try:
        yield staging
        if record:
            from lt3d.io.integrity import record_files

            record_files(staging)
        commit_dir(staging, final)
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)


def write_bytes_atomic(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file beside it (created folders too).

    Readers see the old file or the new one, never a part; the temporary file is removed when
    the write fails.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        tmp.write_bytes(data)
        faults.point("write", path)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_json_atomic(path: Path, doc: Any) -> Path:
    """Write ``doc`` as JSON (sorted keys, indent 2: the same content gives the same bytes)."""
    return write_bytes_atomic(path, (json.dumps(doc, indent=2, sort_keys=True) + "\n").encode())


def write_manifest(path: Path, manifest: dict[str, Any]) -> None:
    """Write ``_manifest.json`` atomically (:func:`write_json_atomic`)."""
    write_json_atomic(path, manifest)
