"""One writer per artifact: advisory locks per content key, shared by every process of a store.

A lock is a file ``<store>/.locks/<kind>/<key>.lock`` held with ``flock(2)``: the kernel drops
it when its process ends, however it ends (SIGKILL included), so a lock is never stale while a
file names its last owner. The file holds the owner's ``pid``, ``host`` and start time; a process
that takes a lock whose file names a process that is gone says so (``broke the stale lock of pid
N on HOST``) and goes on. A process that finds the lock held waits (logging who holds it) and
then, as every caller does, re-checks whether the artifact was committed meanwhile.

Locks are re-entrant within a thread (a stage that holds a key's lock may call code that asks
for it again). ``shared=True`` takes the lock in shared mode: many holders at once, none while an
exclusive holder has it (a fan-out's scene tasks share the entry's lock; the commit is
exclusive).

Order: a process holding several locks takes them coarse to fine (an entry, then its scenes),
so two processes never wait for each other.
"""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from lt3d.errors import LT3DError

log = logging.getLogger(__name__)

LOCK_DIR = ".locks"
#: How long a lock is waited for before giving up (seconds); ``$LT3D_LOCK_TIMEOUT_S``.
DEFAULT_TIMEOUT_S = 3600.0
_POLL_S = (0.01, 0.25)  # first and longest sleep between tries

_held = threading.local()


class LockTimeout(LT3DError):
    """A lock was not obtained in time."""


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "._-=" else "_" for c in name)


def lock_path(root: Path, kind: str, key: str) -> Path:
    """The lock file of ``key`` of artifact kind ``kind`` in the store rooted at ``root``."""
    return Path(root) / LOCK_DIR / _safe(kind) / f"{_safe(key)}.lock"


def _owner() -> dict[str, Any]:
    return {"pid": os.getpid(), "host": socket.gethostname(),
            "thread": threading.current_thread().name,
            "since": datetime.now(UTC).isoformat(timespec="seconds")}


def _read_owner(fd: int) -> dict[str, Any] | None:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        data = os.read(fd, 4096)
        doc = json.loads(data.decode()) if data.strip() else None
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def describe(owner: dict[str, Any] | None) -> str:
    """``pid N on HOST since T`` (or ``an unknown process``)."""
    if not owner:
        return "an unknown process"
    return f"pid {owner.get('pid')} on {owner.get('host')} since {owner.get('since')}"


def _held_counts() -> dict[Path, list[Any]]:
    counts: dict[Path, list[Any]] | None = getattr(_held, "locks", None)
    if counts is None:
        counts = {}
        _held.locks = counts
    return counts


def _open(path: Path) -> int:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise LT3DError(f"{path}: cannot create the lock file ({exc.strerror}); is the store "
                        "writable?") from None


@contextmanager
def key_lock(root: Path | str, kind: str, key: str, *, shared: bool = False,
             timeout_s: float | None = None) -> Iterator[Path]:
    """Hold the lock of ``kind``/``key`` for the block (module docstring).

    Args:
        root: the store root.
        kind: the artifact kind (``detections``, ``evaluation``, ...).
        key: the artifact's content key.
        shared: take it shared (see the module docstring).
        timeout_s: give up after this long (default ``$LT3D_LOCK_TIMEOUT_S``, else an hour).

    Yields:
        The lock file's path.

    Raises:
        LockTimeout: the lock was held by another process for longer than ``timeout_s``.
        LT3DError: the lock file cannot be created (a read-only store).
    """
    path = lock_path(Path(root), kind, key)
    counts = _held_counts()
    if path in counts:  # re-entrant within the thread
        counts[path][1] += 1
        try:
            yield path
        finally:
            counts[path][1] -= 1
        return
    limit = timeout_s if timeout_s is not None else float(
        os.environ.get("LT3D_LOCK_TIMEOUT_S", DEFAULT_TIMEOUT_S))
    mode = fcntl.LOCK_SH if shared else fcntl.LOCK_EX
    deadline = time.monotonic() + limit
    sleep = _POLL_S[0]
    told = False
    while True:
        fd = _open(path)
        try:
            fcntl.flock(fd, mode | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                os.close(fd)
                raise LT3DError(f"{path}: cannot lock ({exc.strerror})") from None
            owner = _read_owner(fd)
            os.close(fd)
            if not told:
                log.info("%s %s: waiting for %s, which holds its lock", kind, key,
                         describe(owner))
                told = True
            if time.monotonic() > deadline:
                raise LockTimeout(f"{kind} {key}: still locked by {describe(owner)} after "
                                  f"{limit:.0f} s (lock file {path})") from None
            time.sleep(sleep)
            sleep = min(sleep * 2, _POLL_S[1])
            continue
        # The file may have been removed (``lt3d gc``) between open and lock: retry on the new one.
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:
            os.close(fd)
            continue
        break
    try:
        if not shared:
            previous = _read_owner(fd)
            if previous and previous.get("pid") and previous.get("host") == socket.gethostname() \
                    and int(previous["pid"]) != os.getpid() and not _alive(int(previous["pid"])):
                log.warning("%s %s: broke the stale lock of %s (that process is gone)", kind, key,
                            describe(previous))
            try:
                os.ftruncate(fd, 0)
                os.lseek(fd, 0, os.SEEK_SET)
                os.write(fd, json.dumps({**_owner(), "kind": kind, "key": key}).encode())
            except OSError:  # the owner note is a courtesy; the lock holds without it
                pass
        counts[path] = [fd, 1]
        try:
            yield path
        finally:
            del counts[path]
    finally:
        try:
            if not shared:  # a note left behind means its writer died holding the lock
                try:
                    os.ftruncate(fd, 0)
                except OSError:
                    pass
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)


def is_locked(root: Path | str, kind: str, key: str) -> dict[str, Any] | None:
    """The owner of a held lock (``{}`` when unknown), or None when the lock is free."""
    path = lock_path(Path(root), kind, key)
    if not path.is_file():
        return None
    if path in _held_counts():
        return _owner()
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return _read_owner(fd) or {}
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def remove_free_locks(root: Path | str) -> int:
    """Delete the lock files nobody holds (``lt3d gc``); returns how many were removed."""
    base = Path(root) / LOCK_DIR
    removed = 0
    if not base.is_dir():
        return 0
    for path in sorted(base.glob("*/*.lock")):
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError:
            continue
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                continue
            try:
                path.unlink()
                removed += 1
            except OSError:
                pass
        finally:
            os.close(fd)
    return removed
