"""Stage functions called directly: the ingest stage on a nuScenes-format source."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from lt3d.errors import InputError
from lt3d.io.store import Store
from lt3d.pipeline.stages import Step, ingest, ingest_scenes

from ...conftest import write_tables


def _step(root: Path) -> Step:
    return Step("ingest", "ingest", {}, {
        "_config": "unit", "dataset": "tiny",
        "source": {"kind": "nuscenes", "dataroot": str(root), "version": "v1.0-mini",
                   "sweeps": False, "check_files": False}})


def test_nuscenes_source_is_keyed_by_its_tables(
        tmp_path: Path, nusc_tables: Callable[[], dict[str, list[dict[str, Any]]]]) -> None:
    root = write_tables(tmp_path / "src", nusc_tables())
    store = Store(tmp_path / "store")
    first = ingest(_step(root), {}, store)
    assert first.status == "computed" and first.reason == "new (no earlier run)"
    assert first.ref["dataset"] == "tiny"
    assert store.open_dataset("tiny").fingerprint == first.ref["fingerprint"]
    again = ingest(_step(root), {}, store)
    assert (again.status, again.reason, again.key) == ("cached", "unchanged", first.key)
    assert ingest_scenes(_step(root), {}, store) == []  # tables are ingested as one task
    # an edited table changes the key and re-ingests
    tables = nusc_tables()
    tables["sample_annotation"][0]["num_lidar_pts"] += 1
    write_tables(root, tables)
    changed = ingest(_step(root), {}, store)
    assert changed.status == "computed" and changed.key != first.key
    assert changed.reason.startswith("changed tables: ")
    assert changed.ref["fingerprint"] != first.ref["fingerprint"]


def test_missing_source_names_the_folder(tmp_path: Path) -> None:
    with pytest.raises(InputError) as info:
        ingest(_step(tmp_path / "absent"), {}, Store(tmp_path / "store"))
    assert str(tmp_path / "absent" / "v1.0-mini") in str(info.value)
    assert not (tmp_path / "store" / "artifacts" / "ingest").exists()


def test_a_replaced_dataset_is_re_ingested(
        tmp_path: Path, nusc_tables: Callable[[], dict[str, list[dict[str, Any]]]]) -> None:
    root = write_tables(tmp_path / "src", nusc_tables())
    store = Store(tmp_path / "store")
    first = ingest(_step(root), {}, store)
    # someone re-ingests other data under the same name: the record no longer matches
    manifest = store.dataset_path("tiny") / "_manifest.json"
    doc = json.loads(manifest.read_text())
    doc["fingerprint"] = "0" * 64
    manifest.write_text(json.dumps(doc))
    again = ingest(_step(root), {}, store)
    assert again.status == "computed" and again.key == first.key
    assert again.reason == "inputs unchanged; artifact missing or unfinished"
