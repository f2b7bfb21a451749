"""Atomic commits of staged folders and the file record that a cache hit checks."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from lt3d.errors import InputError
from lt3d.io import faults
from lt3d.io.integrity import RECORD, record_files, verify
from lt3d.io.store import staged_dir, write_bytes_atomic


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _committed(final: Path, files: dict[str, bytes]) -> None:
    with staged_dir(final) as tmp:
        for rel, data in files.items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_bytes(data)


def test_a_commit_replaces_the_whole_folder(tmp_path: Path) -> None:
    final = tmp_path / "out"
    _committed(final, {"a.parquet": b"old", "breakdown_confusion.parquet": b"old"})
    _committed(final, {"a.parquet": b"new"})
    tree = _tree(final)
    assert tree.pop(RECORD)
    assert tree == {"a.parquet": b"new"}  # nothing of the old folder is left beside it
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no staging or trash folder


def test_a_failed_block_leaves_the_old_folder_and_no_staging(tmp_path: Path) -> None:
    final = tmp_path / "out"
    _committed(final, {"a": b"old"})
    before = _tree(final)
    with pytest.raises(RuntimeError, match="boom"):
        with staged_dir(final) as tmp:
            (tmp / "a").write_bytes(b"half")
            raise RuntimeError("boom")
    assert _tree(final) == before
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_a_file_where_a_folder_is_expected_is_refused(tmp_path: Path) -> None:
    (tmp_path / "out").write_text("a user's file")
    with pytest.raises(InputError, match=r"out: expected a folder"):
        with staged_dir(tmp_path / "out"):
            pass
    assert (tmp_path / "out").read_text() == "a user's file"


@pytest.fixture()
def armed() -> Iterator[None]:
    yield
    faults.arm()


def test_a_simulated_full_disk_at_the_commit_leaves_the_old_folder(tmp_path: Path,
                                                                   armed: None) -> None:
    final = tmp_path / "out"
    _committed(final, {"a": b"old"})
    before = _tree(final)
    faults.arm(enospc_at=2)  # 1: the record's write, 2: the folder's commit
    with pytest.raises(OSError) as exc:
        _committed(final, {"a": b"new"})
    assert exc.value.errno == errno.ENOSPC and exc.value.filename == str(final)
    assert _tree(final) == before
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


@pytest.fixture()
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 1 MiB tmpfs (needs root and mount; skipped where they are not available)."""
    mnt = tmp_path / f"disk-{uuid.uuid4().hex[:6]}"
    mnt.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                         capture_output=True, text=True, check=False)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({res.stderr.strip()})")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_real_full_disk_mid_write_leaves_the_committed_state(small_disk: Path) -> None:
    final = small_disk / "out"
    _committed(final, {"a": b"old" * 1000})
    write_bytes_atomic(small_disk / "manifest.json", b"{}")
    before = _tree(small_disk)
    with pytest.raises(OSError) as exc:
        _committed(final, {"a": b"new", "big": os.urandom(2 << 20)})
    assert exc.value.errno == errno.ENOSPC
    with pytest.raises(OSError) as exc2:
        write_bytes_atomic(small_disk / "manifest.json", os.urandom(2 << 20))
    assert exc2.value.errno == errno.ENOSPC
    assert _tree(small_disk) == before  # the old state, and no staging or temporary file


def test_the_record_finds_changed_missing_and_extra_files(tmp_path: Path) -> None:
    folder = tmp_path / "entry"
    (folder / "scene=a").mkdir(parents=True)
    (folder / "scene=a" / "part.parquet").write_bytes(b"x" * 100)
    (folder / "_manifest.json").write_text("{}")
    record_files(folder)
    assert verify(folder) == [] and verify(folder, deep=True) == []

    part = folder / "scene=a" / "part.parquet"
    part.write_bytes(b"x" * 60)  # truncated
    assert verify(folder) == [f"{part}: 60 bytes, expected 100"]

    part.write_bytes(b"y" * 100)  # same size, new content (and a new mtime)
    assert [p.split(" (")[0] for p in verify(folder)] == [f"{part}: content changed"]

    st = part.stat()
    mtime = json.loads((folder / RECORD).read_text())["files"]["scene=a/part.parquet"]["mtime_ns"]
    os.utime(part, ns=(st.st_atime_ns, mtime))  # the same size and time: only --deep sees it
    assert verify(folder) == []
    assert [p.split(" (")[0] for p in verify(folder, deep=True)] == [f"{part}: content changed"]

    part.unlink()
    (folder / "stray.parquet").write_bytes(b"")
    assert verify(folder) == [f"{part}: missing",
                              f"{folder / 'stray.parquet'}: not part of the committed artifact"]
