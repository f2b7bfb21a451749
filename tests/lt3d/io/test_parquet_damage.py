"""A damaged or truncated Parquet file is an error naming the file, not pyarrow's bare text."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pytest

from lt3d.errors import SchemaError
from lt3d.io.parquet import iter_table, read_columns, read_table, write_table


def _table(n: int = 2000) -> pa.Table:
    return pa.table({
        "class_name": [f"c{i % 7}" for i in range(n)],
        "dist_th_m": [float(i) for i in range(n)],
        "lca": [i % 3 for i in range(n)],
        **{k: [[float(i)] * 101 for i in range(n)]
           for k in ("recall", "precision", "confidence", "trans_err", "vel_err", "scale_err",
                     "orient_err", "attr_err")},
    })


@pytest.fixture
def good(tmp_path: Path) -> Path:
    return write_table(_table(), tmp_path / "t.parquet", "metrics_details")


def _readers(path: Path) -> list[object]:
    return [
        lambda: read_table(path, "metrics_details"),
        lambda: read_columns(path, "metrics_details", ["dist_th_m"]),
        lambda: list(iter_table(path, "metrics_details", columns=["recall"])),
    ]


@pytest.mark.parametrize("damage", ["truncated", "footer only", "zeroed pages", "empty"])
def test_damaged_file_named(good: Path, damage: str) -> None:
    data = good.read_bytes()
    if damage == "truncated":
        good.write_bytes(data[: len(data) // 2])
    elif damage == "footer only":
        good.write_bytes(data[-64:])
    elif damage == "zeroed pages":
        buf = bytearray(data)
        buf[8: len(data) // 2] = bytes(len(data) // 2 - 8)
        good.write_bytes(bytes(buf))
    else:
        good.write_bytes(b"")
    for read in _readers(good):
        with pytest.raises(SchemaError) as exc:
            read()  # type: ignore[operator]
        msg = str(exc.value)
        assert msg.startswith(f"{good}: cannot read the Parquet file"), msg
        assert "truncated or damaged" in msg and "lt3d check --deep" in msg


def test_good_file_reads(good: Path) -> None:
    assert read_table(good, "metrics_details").num_rows == 2000


def test_missing_file_is_still_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no such table file"):
        read_table(tmp_path / "nope.parquet", "metrics_details")
