from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from lt3d.errors import SchemaError, UnknownName
from lt3d.io.parquet import read_table, table_writer, write_table
from lt3d.io.schemas import BOX_FIELDS, SCHEMA_VERSION, TABLES, schema_of


def _det2d(n: int = 2) -> pa.Table:
    """A valid detections_2d table of n rows, built from the declared schema."""
    cols = {}
    for f in schema_of("detections_2d"):
        if pa.types.is_string(f.type):
            cols[f.name] = pa.array([f"{f.name}{i}" for i in range(n)], f.type)
        elif pa.types.is_integer(f.type):
            cols[f.name] = pa.array(range(n), f.type)
        elif pa.types.is_floating(f.type):
            cols[f.name] = pa.array([None if f.nullable else 0.5 + i for i in range(n)], f.type)
        else:
            raise AssertionError(f"no test value for {f}")
    return pa.table(cols)


def test_every_schema_is_versioned_and_named() -> None:
    for name, schema in TABLES.items():
        assert schema.metadata[b"lt3d.table"].decode() == name
        assert schema.metadata[b"lt3d.schema_version"].decode() == str(SCHEMA_VERSION)
    for name in ("annotations", "detections_3d"):
        names = schema_of(name).names
        assert [n for n in names if n in BOX_FIELDS] == list(BOX_FIELDS)
    with pytest.raises(UnknownName):
        schema_of("nope")


def test_round_trip_keeps_schema_metadata(tmp_path: Path) -> None:
    p = write_table(_det2d(), tmp_path / "d.parquet", "detections_2d")
    back = read_table(p, "detections_2d")
    assert back.schema.equals(schema_of("detections_2d"), check_metadata=True)
    assert back.to_pylist() == _det2d().cast(schema_of("detections_2d")).to_pylist()
    assert [f.name for f in tmp_path.iterdir()] == ["d.parquet"]  # no temp file left


def test_write_is_deterministic(tmp_path: Path) -> None:
    a = write_table(_det2d(5), tmp_path / "a.parquet", "detections_2d").read_bytes()
    b = write_table(_det2d(5), tmp_path / "b.parquet", "detections_2d").read_bytes()
    assert a == b


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda t: t.drop_columns(["score"]), r"missing \['score'\]"),
        (lambda t: t.append_column("extra", pa.array([1, 2])), r"extra \['extra'\]"),
        (lambda t: t.set_column(t.column_names.index("sample_token"), "sample_token",
                                pa.array([None, "s"], pa.string())),
         "'sample_token' expected no nulls"),
        (lambda t: t.set_column(t.column_names.index("score"), "score", pa.array(["a", "b"])),
         "'score' expected double"),
    ],
    ids=["missing-column", "extra-column", "null-in-required", "bad-type"],
)
def test_write_rejects_drift(tmp_path: Path, mutate, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(SchemaError, match=message):
        write_table(mutate(_det2d()), tmp_path / "x.parquet", "detections_2d")
    assert list(tmp_path.iterdir()) == []


def test_read_rejects_other_table_or_version(tmp_path: Path) -> None:
    p = write_table(_det2d(), tmp_path / "d.parquet", "detections_2d")
    with pytest.raises(SchemaError, match="expected table 'detections_3d'"):
        read_table(p, "detections_3d")
    t = pq.read_table(p)
    old = t.replace_schema_metadata({**t.schema.metadata, b"lt3d.schema_version": b"0"})
    pq.write_table(old, tmp_path / "old.parquet")
    with pytest.raises(SchemaError, match="schema version"):
        read_table(tmp_path / "old.parquet", "detections_2d")


def test_streamed_writer_is_atomic(tmp_path: Path) -> None:
    target = tmp_path / "s.parquet"
    with pytest.raises(RuntimeError), table_writer(target, "detections_2d") as w:
        w.write(_det2d())
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []
    with table_writer(target, "detections_2d") as w:
        w.write(_det2d())
        w.write(_det2d(3).to_batches())
    assert read_table(target, "detections_2d").num_rows == 5
