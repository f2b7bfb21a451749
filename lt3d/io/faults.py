"""Fault points: the places where a fault test kills the process or fails a write.

Every write lt3d commits passes :func:`point` just before the step that makes it visible (a
file's rename, a folder's commit, a registry transaction's commit). Unarmed (always, outside
the fault tests) a point costs one dictionary test. Armed, the process counts the points it
passes and, at the chosen one, kills itself with SIGKILL (``kill_at``: a crash at that exact
place) or raises ``ENOSPC`` for the file being written (``enospc_at``: a full disk there).

Arming: :func:`arm` in-process, or ``LT3D_FAULTS="kill_at=N"`` / ``"enospc_at=N"`` in the
environment of a command (read once, at import); ``trace=PATH`` appends each point's label to
PATH (to count a run's points).
"""

from __future__ import annotations

import errno
import os
import signal
from pathlib import Path

_ARMED: dict[str, int | str] = {}
_COUNT = [0]


def arm(*, kill_at: int | None = None, enospc_at: int | None = None,
        trace: str | Path | None = None) -> None:
    """Arm (or, with no arguments, disarm) the fault points; the count restarts at zero."""
    _ARMED.clear()
    _COUNT[0] = 0
    if kill_at is not None:
        _ARMED["kill_at"] = int(kill_at)
    if enospc_at is not None:
        _ARMED["enospc_at"] = int(enospc_at)
    if trace is not None:
        _ARMED["trace"] = str(trace)


def _from_env(text: str) -> None:
    values: dict[str, str] = {}
    for part in text.split(","):
        name, _, value = part.partition("=")
        if name.strip():
            values[name.strip()] = value.strip()
    arm(kill_at=int(values["kill_at"]) if "kill_at" in values else None,
        enospc_at=int(values["enospc_at"]) if "enospc_at" in values else None,
        trace=values.get("trace"))


def point(label: str, path: str | Path | None = None) -> None:
    """A fault point (see the module docstring); ``path`` is the file being committed."""
    if not _ARMED:
        return
    _COUNT[0] += 1
    n = _COUNT[0]
    trace = _ARMED.get("trace")
    if trace:
        with open(str(trace), "a") as f:
            f.write(f"{n}\t{label}\t{path or ''}\n")
    if _ARMED.get("kill_at") == n:
        os.kill(os.getpid(), signal.SIGKILL)
    if _ARMED.get("enospc_at") == n:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path or label))


if os.environ.get("LT3D_FAULTS"):
    _from_env(os.environ["LT3D_FAULTS"])
