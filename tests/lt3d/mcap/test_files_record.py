"""The file record the MCAP ingestion commits with: digests computed while writing are used
(``record_files(known=...)``) only where the file is still as written, and the record's bytes
are those of ``json.dumps`` (the fast writer of many entries)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from lt3d.io.integrity import RECORD, RECORD_VERSION, _record_text, record_files, verify


def test_known_digests_are_used_only_for_unchanged_files(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    for name in ("a/x.bin", "a/y.bin", "z.bin"):
        (tmp_path / name).write_bytes(name.encode() * 100)
    st = {n: (tmp_path / n).stat() for n in ("a/x.bin", "a/y.bin")}
    known = {n: (s.st_size, s.st_mtime_ns, "k" * 64) for n, s in st.items()}
    (tmp_path / "a/y.bin").write_bytes(b"changed since its digest was taken")
    doc = record_files(tmp_path, known=known)
    files = doc["files"]
    assert files["a/x.bin"]["sha256"] == "k" * 64  # as written: not read again
    for n in ("a/y.bin", "z.bin"):  # changed, or not known: hashed
        assert files[n]["sha256"] == hashlib.sha256((tmp_path / n).read_bytes()).hexdigest()
    assert verify(tmp_path) == []  # the cheap check (sizes, times) passes
    assert verify(tmp_path, deep=True) == [
        f"{tmp_path / 'a/x.bin'}: content changed (SHA-256 "
        f"{hashlib.sha256((tmp_path / 'a/x.bin').read_bytes()).hexdigest()[:12]}.., expected "
        f"{'k' * 12}..)"]


def test_record_text_is_json_dumps() -> None:
    cases = [{}, {"a": {"bytes": 1, "mtime_ns": 2, "sha256": "ab"}},
             {"ü/é\"q\\x": {"bytes": 0, "mtime_ns": 17, "sha256": "f" * 64},
              "b/c.jpg": {"bytes": 10**12, "mtime_ns": 1702919200123456789, "sha256": "0" * 64},
              "\x01": {"bytes": 3, "mtime_ns": 4, "sha256": "x"}}]
    for files in cases:
        want = json.dumps({"version": RECORD_VERSION, "files": files}, sort_keys=True,
                          indent=1) + "\n"
        assert _record_text(files) == want


def test_record_file_round_trips(tmp_path: Path) -> None:
    (tmp_path / "f").write_bytes(b"1")
    doc = record_files(tmp_path)
    assert json.loads((tmp_path / RECORD).read_text()) == doc
