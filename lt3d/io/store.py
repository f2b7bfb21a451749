"""The store: one root folder holding ingested datasets (and, later, stage artifacts).

The root is ``--store DIR``, else ``$LT3D_STORE``, else ``./data``. A dataset lives in
``<root>/datasets/<name>/`` as one Parquet file per table plus ``_manifest.json``. Datasets are
committed atomically: built in a staging folder beside the target and renamed into place, so a
failed or interrupted ingestion never leaves a half-written dataset visible.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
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
from lt3d.io.parquet import read_table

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
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True)
class Dataset:
    """An ingested dataset in the store."""

    name: str
    path: Path
    manifest: dict[str, Any]

    @property
    def dataroot(self) -> Path:
        """The source dataset root the file paths in ``sensors``/``sweeps`` are relative to."""
        return Path(self.manifest["dataroot"])

    @property
    def fingerprint(self) -> str:
        """Content hash of the dataset's tables."""
        return str(self.manifest["fingerprint"])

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

        A previous dataset of the same name is replaced only after the new one is complete.
        On any error the staging folder is removed and the old dataset is left as it was.
        """
        target = self.dataset_path(name)
        self.datasets_dir.mkdir(parents=True, exist_ok=True)
        staging = self.datasets_dir / f".staging-{name}-{uuid.uuid4().hex[:8]}"
        staging.mkdir()
        try:
            yield staging
            trash = None
            if target.exists():
                trash = self.datasets_dir / f".trash-{name}-{uuid.uuid4().hex[:8]}"
                os.replace(target, trash)
            os.replace(staging, target)
            if trash is not None:
                shutil.rmtree(trash, ignore_errors=True)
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
