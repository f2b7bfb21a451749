"""Ingestion's fast path: token indexes, column scans, and the same dataset bytes either way.

The compiled reader and the token-index joins replace DuckDB's ``read_json`` and SQL joins; an
ingestion whose tables all go through DuckDB (the fallback) must write the same files, byte for
byte, including for the defects ingestion tolerates.
"""

from __future__ import annotations

import copy
import hashlib
import json
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from lt3d.io.ingest import load as ingest_load
from lt3d.io.ingest.jsontables import FastPathRefused
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.ingest.scans import paths_suspect, vectors_suspect
from lt3d.io.ingest.tokens import TokenIndex
from lt3d.io.store import DATASET_TABLES

FIXTURES = Path(__file__).parents[2] / "fixtures"
Tables = dict[str, list[dict[str, Any]]]


# -- token indexes ------------------------------------------------------------------------------
@pytest.mark.parametrize("large", [False, True])
def test_token_index_matches_index_in(large: bool) -> None:
    rng = random.Random(1)
    keys = [f"{rng.getrandbits(128):032x}"[: rng.choice([32, 32, 7, 1, 0, 40])]
            for _ in range(20000)]
    keys = list(dict.fromkeys(keys))  # distinct
    probes: list[str | None] = [rng.choice(keys) if rng.random() < 0.7 else f"{rng.random()}"
                                for _ in range(30000)]
    probes[::97] = [None] * len(probes[::97])
    probes[::101] = [""] * len(probes[::101])
    typ = pa.large_string() if large else pa.string()
    index = TokenIndex(pa.array(keys, typ))
    assert index.first_duplicate == -1 and len(index) == len(keys)
    parr = pa.array(probes, typ)
    want = pc.index_in(parr, value_set=pa.array(keys, typ)).to_numpy(zero_copy_only=False)
    want = np.where(np.isnan(want.astype(float)), -1, want).astype(np.int64)
    assert np.array_equal(index.lookup(parr), want)
    blank = np.array([p == "" for p in probes])
    assert np.array_equal(index.lookup(parr, blank_is_null=True), np.where(blank, -1, want))
    # A sliced, chunked probe column.
    chunked = pa.chunked_array([parr.slice(5, 100), parr.slice(200, 50)])
    assert np.array_equal(index.lookup(chunked), np.concatenate([want[5:105], want[200:250]]))


def test_token_index_duplicates_and_nulls() -> None:
    assert TokenIndex(pa.array(["x", "y", "x", "z", "y"])).first_duplicate == 2
    assert TokenIndex(pa.array(["", "a", ""])).first_duplicate == 2
    assert TokenIndex(pa.array(["a", None, None])).first_duplicate == -1
    assert TokenIndex(pa.array([], pa.string())).lookup(pa.array(["a"])).tolist() == [-1]
    index = TokenIndex(pa.array(["a", "b", ""]).slice(1))
    assert index.lookup(pa.array(["a", "b", "", None])).tolist() == [-1, 0, 1, -1]


# -- column scans -------------------------------------------------------------------------------
def test_vector_scan() -> None:
    def col(rows: list[list[float] | None]) -> pa.Array:
        return pa.array(rows, pa.list_(pa.float64()))

    assert not vectors_suspect(col([[1.0, 2.0, 3.0], None]), 3, "finite", 1e-3)
    assert vectors_suspect(col([[1.0, 2.0]]), 3, "finite", 1e-3)
    assert vectors_suspect(col([[1.0, float("nan"), 3.0]]), 3, "finite", 1e-3)
    assert vectors_suspect(col([[1.0, float("inf"), 3.0]]), 3, "positive", 1e-3)
    assert vectors_suspect(col([[1.0, 0.0, 3.0]]), 3, "positive", 1e-3)
    assert not vectors_suspect(col([[0.5, 0.5, 0.5, 0.5]]), 4, "unit", 1e-3)
    assert vectors_suspect(col([[0.9, 0.1, 0.0, 0.0]]), 4, "unit", 1e-3)
    assert vectors_suspect(pa.array([[1.0, None, 1.0]], pa.list_(pa.float64())), 3, "finite", 1)
    sliced = col([[1.0], [1.0, 2.0, 3.0]]).slice(1)
    assert not vectors_suspect(sliced, 3, "finite", 1e-3)


def test_path_scan() -> None:
    ok = ["samples/CAM_FRONT/a.jpg", "sweeps/LIDAR_TOP/b.pcd.bin", "a.b/c"]
    assert not paths_suspect(pa.array(ok))
    for bad in ["", "/etc/passwd", "a\\b", "C:x", "samples/../x", "..", "a/..b"]:
        assert paths_suspect(pa.array([*ok, bad])), bad
    assert not paths_suspect(pa.array([None, *ok]).slice(1))


# -- the same dataset through the fast path and through DuckDB ---------------------------------
def _digests(store: Path, name: str) -> dict[str, str]:
    ds = store / "datasets" / name
    out = {t: hashlib.sha256((ds / f"{t}.parquet").read_bytes()).hexdigest()
           for t in DATASET_TABLES}
    manifest = json.loads((ds / "_manifest.json").read_text())
    manifest.pop("dataroot")
    out["manifest"] = json.dumps(manifest, sort_keys=True)
    return out


def _both_ways(tmp_path: Path, src: Path, version: str, monkeypatch: pytest.MonkeyPatch,
               **kw: Any) -> None:
    fast = ingest_nuscenes(src, version, tmp_path / "fast", **kw)

    def refuse(path: Path, *a: Any, **k: Any) -> None:
        raise FastPathRefused(f"{path}: test")

    with monkeypatch.context() as m:
        m.setattr(ingest_load, "read_table", refuse)
        slow = ingest_nuscenes(src, version, tmp_path / "slow", **kw)
    assert fast.counts == slow.counts and fast.warnings == slow.warnings
    assert _digests(tmp_path / "fast", fast.name) == _digests(tmp_path / "slow", slow.name)


def _write(root: Path, tables: Tables, version: str = "v1.0-mini") -> Path:
    folder = root / version
    folder.mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (folder / f"{name}.json").write_text(json.dumps(rows, indent=0))
    return root


def _defects(t: Tables) -> Tables:
    """The tolerated defects: dangling pointers, '' links, an unknown category, fractional
    timestamps, a sample without its LIDAR_TOP key frame, null or missing optional fields."""
    t = copy.deepcopy(t)
    t["sample_annotation"][1]["next"] = "f" * 32
    t["sample_annotation"][2]["visibility_token"] = ""
    t["sample_annotation"][3]["attribute_tokens"] = None
    t["sample"][0]["next"] = "e" * 32
    t["sample"][1]["timestamp"] += 0.5
    t["sample_data"][1]["timestamp"] -= 0.25
    t["sample_data"][0]["prev"] = "d" * 32
    t["sample_data"][2]["width"] = None
    t["instance"][0]["last_annotation_token"] = "c" * 32
    t["category"][1]["name"] = "human.pedestrian.astronaut"
    del t["scene"][0]["description"]
    lidar = next(s["token"] for s in t["sensor"] if s["channel"] == "LIDAR_TOP")
    lidar_cs = {c["token"] for c in t["calibrated_sensor"] if c["sensor_token"] == lidar}
    first = t["sample"][0]["token"]
    for sd in t["sample_data"]:
        if sd["sample_token"] == first and sd["calibrated_sensor_token"] in lidar_cs:
            sd["is_key_frame"] = False
    return t


@pytest.mark.parametrize("sweeps", [False, True])
@pytest.mark.parametrize("defects", [False, True])
def test_fast_path_writes_the_duckdb_bytes(
    tmp_path: Path, nusc_tables: Callable[[], Tables], monkeypatch: pytest.MonkeyPatch,
    sweeps: bool, defects: bool,
) -> None:
    tables = nusc_tables()
    src = _write(tmp_path / "src", _defects(tables) if defects else tables)
    _both_ways(tmp_path, src, "v1.0-mini", monkeypatch, sweeps=sweeps)


def test_fast_path_real_sample_and_lyft(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _both_ways(tmp_path / "nusc", FIXTURES / "nuscenes_sample", "v1.0-mini", monkeypatch)
    _both_ways(tmp_path / "lyft", FIXTURES / "lyft_v1.01", "v1.01-train", monkeypatch)


@pytest.mark.parametrize(
    ("table", "row", "field", "value", "message"),
    [
        ("sample_annotation", 0, "num_lidar_pts", 2**40, "expected a 32-bit integer"),
        ("sample_data", 0, "width", -(2**33), "expected a 32-bit integer"),
        ("sample_data", 0, "timestamp", 1e30, "expected a timestamp in the 64-bit range"),
    ],
)
def test_out_of_range_values_are_refused_by_name(
    tmp_path: Path, nusc_tables: Callable[[], Tables], table: str, row: int, field: str,
    value: Any, message: str,
) -> None:
    """Values DuckDB's casts refused with an unnamed conversion error: now an InputError."""
    from lt3d.errors import InputError

    tables = nusc_tables()
    tables[table][row][field] = value
    src = _write(tmp_path / "src", tables)
    with pytest.raises(InputError, match=message) as exc:
        ingest_nuscenes(src, "v1.0-mini", tmp_path / "store")
    assert exc.value.file is not None and exc.value.file.endswith(f"{table}.json")
    assert exc.value.record == tables[table][row]["token"] and exc.value.field == field
    assert not (tmp_path / "store" / "datasets" / "nuscenes-v1.0-mini").exists()


def test_64_bit_offsets_give_the_same_bytes(
    tmp_path: Path, nusc_tables: Callable[[], Tables], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Columns of more than 2 GiB are read as large_string / large_list: the same dataset."""
    from lt3d.io.ingest import jsontables

    src = _write(tmp_path / "src", _defects(nusc_tables()))
    normal = ingest_nuscenes(src, "v1.0-mini", tmp_path / "a", sweeps=True)
    monkeypatch.setattr(jsontables, "_INT32_OFFSETS", 16)
    tab = jsontables.read_table(src / "v1.0-mini" / "sample_annotation.json",
                                ingest_load.TABLE_COLUMNS["sample_annotation"])
    assert pa.types.is_large_string(tab.column("token").type)
    assert pa.types.is_large_list(tab.column("translation").type)
    large = ingest_nuscenes(src, "v1.0-mini", tmp_path / "b", sweeps=True)
    assert _digests(tmp_path / "a", normal.name) == _digests(tmp_path / "b", large.name)
