"""The compiled JSON table reader reads what DuckDB's read_json reads, or refuses the file.

Ingestion reads each table with :func:`lt3d.io.ingest.jsontables.read_table` and falls back to
DuckDB (the exact reader) when it refuses. So for every file the two must agree: the same Arrow
values (NaN included, -0.0 kept, numbers correctly rounded), or a refusal.
"""

from __future__ import annotations

import json
import math
import random
import struct
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa
import pytest

from lt3d.io.ingest import jsontables
from lt3d.io.ingest.jsontables import FastPathRefused, read_table

COLUMNS = {
    "token": "VARCHAR",
    "t": "DOUBLE",
    "n": "BIGINT",
    "key": "BOOLEAN",
    "v": "DOUBLE[]",
    "tags": "VARCHAR[]",
}


def _duckdb(path: Path, columns: dict[str, str], keep: str | None = None) -> list[dict[str, Any]]:
    cols = ", ".join(f"{k!r}: '{v}'" for k, v in columns.items())
    where = f" where {keep} is distinct from false" if keep else ""
    con = duckdb.connect()
    rows: list[dict[str, Any]] = con.sql(
        f"select * from read_json('{path}', format='array', records='true', columns={{{cols}}}, "
        f"maximum_object_size=268435456){where}"
    ).to_arrow_table().to_pylist()
    return rows


def _same(a: Any, b: Any) -> bool:
    """Equal, NaN equal to NaN and -0.0 distinct from 0.0 (the doubles' bits)."""
    if isinstance(a, float) and isinstance(b, float):
        return struct.pack("<d", a) == struct.pack("<d", b) or (math.isnan(a) and math.isnan(b))
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return bool(type(a) is type(b) and a == b)


def _check(path: Path, columns: dict[str, str] = COLUMNS, keep: str | None = None) -> bool:
    """Assert the readers agree; return whether the fast path read the file."""
    try:
        fast = read_table(path, columns, keep_unless_false=keep).to_pylist()
    except FastPathRefused:
        return False
    exact = _duckdb(path, columns, keep)
    assert len(fast) == len(exact)
    for i, (x, y) in enumerate(zip(fast, exact, strict=True)):
        assert _same(x, y), (i, x, y)
    return True


def _write(tmp_path: Path, text: str | bytes, name: str = "t.json") -> Path:
    p = tmp_path / name
    p.write_bytes(text.encode() if isinstance(text, str) else text)
    return p


# Values the fast path reads, as DuckDB does.
READ = [
    '[{"token": "a", "t": 1.5, "n": 3, "key": true, "v": [1, 2.5, -3e-2], "tags": ["x"]}]',
    "[]",
    "  [ ]  \n",
    '[{}]',
    '[{"t": -0}, {"t": -0.0}, {"t": 0}, {"t": 1E2}, {"t": 1e-400}, {"t": 1e400}, {"t": -1e400}]',
    '[{"t": 123456789012345678901234567890}, {"t": 18446744073709551616}]',
    '[{"t": 9007199254740993}, {"t": 0.1000000000000000055511151231257827}]',
    '[{"t": 1.00000000000000011102230246251565404236316680908203125}]',
    '[{"t": 2.2250738585072011e-308}, {"t": 4.9e-324}, {"t": 1.7976931348623157e308}]',
    '[{"t": NaN}, {"t": Infinity}, {"t": -Infinity}, {"v": [NaN, 1]}]',
    '[{"n": -0}, {"n": 0}, {"n": 123456789012345678}, {"n": -123456789012345678}]',
    '[{"key": false}, {"key": null}, {}]',
    '[{"token": null, "t": null, "n": null, "key": null, "v": null, "tags": null}]',
    '[{"v": []}, {"tags": []}, {"v": [1]}, {"tags": ["", "b"]}]',
    '[{"token": "é ü 😀 中"}, {"tags": ["ñ"]}]',
    '[{"other": {"a": [1, {"b": null}], "c": "x"}, "token": "a", "more": [true, false, null]}]',
    '[{"token": "a", "token2": "b", "x": 1, "x": 2}]',  # an unwanted key twice
    '[\n{\n"token": "a",\n"t": 1\n},\n{\n"token": "b"\n}\n]\n',
    '[{"token":"a","t":1},{"token":"b","t":2}]',
    '\t[\r\n{ "token" : "a" , "t" : 1 } ,\t{"token":"b"} ]\r\n',
]

# What DuckDB reads one way or another (or refuses) and the fast path leaves to it.
REFUSED = [
    '[{"token": "a\\"b"}]',  # an escape
    '[{"tok\\u0065n": "a"}]',  # an escaped key
    '[{"token": "a", "token": "b"}]',  # a wanted field twice
    '[{"t": "1.5"}]',  # a string for a double (DuckDB casts it)
    '[{"t": true}]',
    '[{"n": 3.0}]',  # DuckDB rounds
    '[{"n": 1e2}]',
    '[{"n": 1234567890123456789}]',  # more than 18 digits
    '[{"key": 1}]',
    '[{"key": "true"}]',
    '[{"token": 1}]',
    '[{"v": [1, null]}]',
    '[{"v": [1, "2"]}]',
    '[{"v": 1}]',
    '[{"tags": [null]}]',
    '[{"tags": [1]}]',
    '[{"x": 1},]',
    '[{"x": 1,}]',
    '[1]',
    '{"token": "a"}',
    '\ufeff[{"token": "a"}]',
    '[\f{"token": "a"}]',
    '[{"token": "a"}] x',
    '[{"token": "a"}',
    '[{"token": "a"},',
    "",
    '[{"token": "a"}][]',
    '[{"t": 01}]',
    '[{"t": .5}]',
    '[{"t": +1}]',
    '[{"t": 1.}]',
    '[{"token": "a\x01"}]',
    '[{"other": "\u00e9"}]',  # non-ASCII outside the columns: left to DuckDB's UTF-8 check
]


@pytest.mark.parametrize("text", READ)
def test_reads_as_duckdb(tmp_path: Path, text: str) -> None:
    assert _check(_write(tmp_path, text)), "the fast path should read this file"


@pytest.mark.parametrize("text", REFUSED)
def test_refuses_what_it_cannot_vouch_for(tmp_path: Path, text: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(FastPathRefused):
        read_table(path, COLUMNS)


def test_refuses_invalid_utf8(tmp_path: Path) -> None:
    path = _write(tmp_path, b'[{"token": "a\xff"}]')
    with pytest.raises(FastPathRefused):
        read_table(path, COLUMNS)
    path = _write(tmp_path, b'[{"tags": ["\xc3"]}]')
    with pytest.raises(FastPathRefused):
        read_table(path, COLUMNS)


def test_keep_unless_false(tmp_path: Path) -> None:
    rows = [{"token": f"t{i}", "key": [True, False, None][i % 3], "v": [i] * (i % 4),
             "t": i + 0.5, "tags": ["a"] * (i % 2)} for i in range(300)]
    for r in rows[::7]:
        del r["key"]
    path = _write(tmp_path, json.dumps(rows))
    assert _check(path, keep="key")
    assert read_table(path, COLUMNS, keep_unless_false="key").num_rows == len(
        [r for r in rows if r.get("key") is not False])
    with pytest.raises(ValueError, match="not a BOOLEAN"):
        read_table(path, COLUMNS, keep_unless_false="t")


def _number(rng: random.Random) -> Any:
    kind = rng.randrange(8)
    if kind == 0:
        return rng.randint(-(2**70), 2**70)
    if kind == 1:
        return rng.randint(-1000, 1000)
    if kind == 2:
        return struct.unpack("<d", struct.pack("<Q", rng.getrandbits(64)))[0]  # any double
    if kind == 3:
        return float(f"{rng.randint(1, 10**17)}e{rng.randint(-340, 300)}")
    if kind == 4:
        return rng.choice([0.0, -0.0, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e308])
    return rng.uniform(-1000, 1000)


def _record(rng: random.Random, i: int) -> dict[str, Any]:
    rec: dict[str, Any] = {}
    fields = [*COLUMNS, "extra", "nested"]
    rng.shuffle(fields)
    for f in fields:
        if rng.random() < 0.1:
            continue  # missing
        if rng.random() < 0.05:
            rec[f] = None
        elif f == "token":
            rec[f] = "".join(rng.choice("0123456789abcdef") for _ in range(rng.choice([32, 0, 5])))
        elif f == "t":
            rec[f] = _number(rng)
        elif f == "n":
            rec[f] = rng.randint(-(10**18) + 1, 10**18 - 1)
        elif f == "key":
            rec[f] = rng.random() < 0.5
        elif f == "v":
            rec[f] = [_number(rng) for _ in range(rng.randrange(6))]
        elif f == "tags":
            rec[f] = ["".join(rng.choice("abcé") for _ in range(rng.randrange(40)))
                      for _ in range(rng.randrange(4))]
        elif f == "extra":
            rec[f] = rng.choice([1, "x", [1, 2], {"a": {"b": [None, True]}}, 1.5e300])
        else:
            rec[f] = {"deep": [[i, {"k": "v"}]], "s": "y"}
    return rec


@pytest.mark.parametrize("seed", range(6))
def test_random_tables_read_as_duckdb(tmp_path: Path, seed: int,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Random records, in random layouts; big enough to grow every buffer (and, with a tiny
    pause interval, to pause and resume between records many times)."""
    rng = random.Random(seed)
    rows = [_record(rng, i) for i in range(rng.choice([50, 3000]))]
    indent = rng.choice([None, 0, 1, 4])
    separators = rng.choice([None, (",", ":"), (" , ", " : ")])
    text = json.dumps(rows, indent=indent, separators=separators, ensure_ascii=rng.random() < 0.3)
    if "\\" in text:  # escapes (ensure_ascii, or the letters above): left to DuckDB
        text = text.replace("\\u00e9", "é")
    path = _write(tmp_path, text)
    if seed % 2:
        monkeypatch.setattr(jsontables, "_PAUSE", 257)
    read = _check(path, keep="key" if seed % 3 == 0 else None)
    assert read, "the fast path should read these records"


def test_exact_numbers_beyond_the_fast_conversion(tmp_path: Path) -> None:
    # More than 19 significant digits and near-halfway cases go through Python's float().
    texts = ["1.0000000000000000000001", "123456789012345678901234.5", "9007199254740993.0000001",
             "2.4703282292062328e-324", "7.2057594037927933e16", "0.30000000000000004441"]
    body = ",".join(f'{{"t": {t}, "v": [{t}, 1]}}' for t in texts * 2000)  # > one exact list
    path = _write(tmp_path, f"[{body}]")
    assert _check(path)
    tab = read_table(path, COLUMNS)
    assert tab.column("t").to_pylist()[: len(texts)] == [float(t) for t in texts]


def test_types_and_layout(tmp_path: Path) -> None:
    path = _write(tmp_path, json.dumps([{"token": "a", "v": [1.0], "tags": ["x"], "key": True,
                                         "n": 1, "t": 2.0}]))
    tab = read_table(path, COLUMNS)
    assert tab.column_names == list(COLUMNS)
    assert [f.type for f in tab.schema] == [pa.string(), pa.float64(), pa.int64(), pa.bool_(),
                                            pa.list_(pa.float64()), pa.list_(pa.string())]
    tab.validate(full=True)
    empty = read_table(_write(tmp_path, "[]", "e.json"), COLUMNS)
    assert empty.num_rows == 0 and empty.column_names == list(COLUMNS)


def test_big_strings_and_lists_grow(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    rows = [{"token": "x" * int(rng.integers(0, 5000)), "v": rng.normal(size=int(
        rng.integers(0, 300))).tolist(), "tags": ["y" * int(rng.integers(0, 300))] * 3}
        for _ in range(400)]
    assert _check(_write(tmp_path, json.dumps(rows)))
