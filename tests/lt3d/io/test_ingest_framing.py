"""Truncated and trailing-garbage JSON tables are refused, not ingested as shorter tables.

DuckDB's ``read_json(format='array')`` reads a file cut after a record's comma
(``[{...},{...},``) and an empty file as valid, shorter tables; ingestion checks the end of every
table file (its last bytes only) and refuses them, naming the file and the byte offset.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from lt3d.errors import InputError
from lt3d.io.ingest.nuscenes import check_array_end, ingest_nuscenes

Tables = dict[str, list[dict[str, Any]]]


def _write(root: Path, tables: Tables) -> Path:
    folder = root / "v1.0-mini"
    folder.mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (folder / f"{name}.json").write_text(json.dumps(rows, indent=1))
    return folder / "sample_annotation.json"


def _records(rows: list[dict[str, Any]], indent: int | None = 1) -> list[str]:
    return [json.dumps(r, indent=indent) for r in rows]


def _cut_after_comma(rows: list[dict[str, Any]]) -> str:  # "[{a},{b}," (first two of four)
    return "[\n" + ",\n".join(_records(rows[:2])) + ",\n"


def _cut_before_comma(rows: list[dict[str, Any]]) -> str:  # "[{a},{b}"
    return "[\n" + ",\n".join(_records(rows[:2])) + "\n"


def _garbage(rows: list[dict[str, Any]]) -> str:  # "[{a},...]garbage"
    return json.dumps(rows) + "garbage"


def _garbage_bracket(rows: list[dict[str, Any]]) -> str:  # "[...] ]"
    return json.dumps(rows) + "\n]\n"


def _two_arrays(rows: list[dict[str, Any]]) -> str:  # "[a,b][c,d]"
    return json.dumps(rows[:2]) + json.dumps(rows[2:])


def _empty(rows: list[dict[str, Any]]) -> str:
    return "  \n"


def _not_objects(rows: list[dict[str, Any]]) -> str:
    return json.dumps([*rows, 7])


CASES = {
    "cut after a comma": (_cut_after_comma, "truncated"),
    "cut before a comma": (_cut_before_comma, "malformed JSON"),
    "trailing garbage": (_garbage, "Extra data"),
    "a stray closing bracket": (_garbage_bracket, "Extra data"),
    "two arrays": (_two_arrays, "Extra data"),
    "an empty file": (_empty, "empty file"),
    "a record that is not an object": (_not_objects, "expected a JSON object"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_refused(tmp_path: Path, nusc_tables: Callable[[], Tables], case: str) -> None:
    tables = nusc_tables()
    assert len(tables["sample_annotation"]) >= 4
    path = _write(tmp_path / "src", tables)
    make, needle = CASES[case]
    path.write_text(make(tables["sample_annotation"]))
    store = tmp_path / "store"
    with pytest.raises(InputError) as exc:
        ingest_nuscenes(tmp_path / "src", "v1.0-mini", store)
    assert exc.value.file == str(path), exc.value
    assert needle in str(exc.value)
    assert not (store / "datasets").exists() or not any((store / "datasets").iterdir())


def test_truncation_names_the_byte(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    tables = nusc_tables()
    path = _write(tmp_path / "src", tables)
    text = _cut_after_comma(tables["sample_annotation"])
    path.write_text(text)
    with pytest.raises(InputError, match=rf"byte {len(text.rstrip()) - 1} \(of {len(text)}\)"):
        ingest_nuscenes(tmp_path / "src", "v1.0-mini", tmp_path / "store")


@pytest.mark.parametrize("text", ["[]", "[ ]\n", '[{"a": 1}]', '[{"a": [1, 2]}]  \n\t\r\n',
                                  "[\n" + " " * 10000 + '{"a": 1}]' + " " * 9000])
def test_check_array_end_accepts(tmp_path: Path, text: str) -> None:
    p = tmp_path / "t.json"
    p.write_text(text)
    check_array_end(p, chunk=64)


@pytest.mark.parametrize("text", ["", " \n", '[{"a": 1},', '[{"a": 1}', '[{"a": 1}]x',
                                  '[{"a": [1, 2]}' + " " * 9000])
def test_check_array_end_refuses(tmp_path: Path, text: str) -> None:
    p = tmp_path / "t.json"
    p.write_text(text)
    with pytest.raises(InputError) as exc:
        check_array_end(p, chunk=64)
    assert exc.value.file == str(p)


def test_valid_tables_still_ingest(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    """Pretty-printed and compact files with trailing whitespace are accepted as before."""
    tables = nusc_tables()
    path = _write(tmp_path / "src", tables)
    path.write_text(json.dumps(tables["sample_annotation"]) + "\n\n  ")
    res = ingest_nuscenes(tmp_path / "src", "v1.0-mini", tmp_path / "store")
    assert res.counts["annotations"] == len(tables["sample_annotation"])
