"""One writer per key: lock semantics, stale locks after SIGKILL, shared mode, lock-file removal."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from lt3d.errors import LT3DError
from lt3d.io.locks import LockTimeout, is_locked, key_lock, lock_path, remove_free_locks

HOLD = textwrap.dedent("""
    import sys, time
    from lt3d.io.locks import key_lock
    with key_lock(sys.argv[1], "detections", "k-1", shared=sys.argv[2] == "shared"):
        print("held", flush=True)
        time.sleep(float(sys.argv[3]))
    print("released", flush=True)
""")


def _holder(root: Path, mode: str, seconds: float) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(root), mode, str(seconds)],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "held"
    return proc


def _stop(proc: subprocess.Popen[str]) -> None:
    proc.kill()
    proc.wait()
    assert proc.stdout is not None
    proc.stdout.close()


def test_a_held_lock_blocks_another_process_until_released(tmp_path: Path) -> None:
    proc = _holder(tmp_path, "exclusive", 60)
    try:
        owner = is_locked(tmp_path, "detections", "k-1")
        assert owner is not None and owner["pid"] == proc.pid
        with pytest.raises(LockTimeout, match=rf"k-1: still locked by pid {proc.pid}"):
            with key_lock(tmp_path, "detections", "k-1", timeout_s=0.3):
                pass
    finally:
        _stop(proc)


def test_a_lock_waited_for_is_taken_when_its_holder_ends(tmp_path: Path) -> None:
    proc = _holder(tmp_path, "exclusive", 0.5)
    with key_lock(tmp_path, "detections", "k-1", timeout_s=60):
        owner = is_locked(tmp_path, "detections", "k-1")
        assert owner is not None and owner["pid"] == os.getpid()
    assert proc.wait(timeout=60) == 0
    _stop(proc)
    assert is_locked(tmp_path, "detections", "k-1") is None


def test_a_lock_of_a_killed_process_is_broken_and_reported(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    proc = _holder(tmp_path, "exclusive", 600)
    proc.send_signal(signal.SIGKILL)
    _stop(proc)
    with caplog.at_level(logging.WARNING, logger="lt3d.io.locks"):
        with key_lock(tmp_path, "detections", "k-1", timeout_s=5):
            pass
    assert f"broke the stale lock of pid {proc.pid}" in caplog.text
    # a lock released normally leaves no note: the next holder reports nothing
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="lt3d.io.locks"):
        with key_lock(tmp_path, "detections", "k-1", timeout_s=5):
            pass
    assert "stale" not in caplog.text


def test_shared_holders_coexist_and_exclude_a_writer(tmp_path: Path) -> None:
    proc = _holder(tmp_path, "shared", 60)
    try:
        with key_lock(tmp_path, "detections", "k-1", shared=True, timeout_s=2):
            pass
        with pytest.raises(LockTimeout):
            with key_lock(tmp_path, "detections", "k-1", timeout_s=0.3):
                pass
    finally:
        _stop(proc)


def test_locks_are_reentrant_per_thread_and_exclusive_across_threads(tmp_path: Path) -> None:
    got: list[str] = []
    with key_lock(tmp_path, "evaluation", "e-1"):
        with key_lock(tmp_path, "evaluation", "e-1", timeout_s=0.1):
            got.append("nested")

        def other() -> None:
            try:
                with key_lock(tmp_path, "evaluation", "e-1", timeout_s=0.3):
                    got.append("other thread got it")
            except LockTimeout:
                got.append("other thread waited")

        t = threading.Thread(target=other)
        t.start()
        t.join()
    assert got == ["nested", "other thread waited"]


def test_free_lock_files_are_removed_and_held_ones_kept(tmp_path: Path) -> None:
    with key_lock(tmp_path, "report", "r-1"):
        pass
    proc = _holder(tmp_path, "exclusive", 60)
    try:
        assert remove_free_locks(tmp_path) == 1
        assert not lock_path(tmp_path, "report", "r-1").exists()
        assert lock_path(tmp_path, "detections", "k-1").exists()
    finally:
        _stop(proc)


def test_a_store_that_cannot_hold_a_lock_file_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / ".locks").write_text("not a folder")
    with pytest.raises(LT3DError, match=r"cannot create the lock file"):
        with key_lock(tmp_path, "detections", "k-1"):
            pass
