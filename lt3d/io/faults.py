"""Fault points: the places where a fault test kills the process or fails a write.

Every write lt3d commits passes :func:`point` just before the step that makes it visible (a
file's rename, a folder's commit, a registry transaction's commit). Unarmed (always, outside
the fault tests) a point costs one dictionary test. Armed, the process counts the points it
passes and, at the chosen one, kills itself with SIGKILL (``kill_at``: a crash at that exact
place) or raises ``ENOSPC`` for the file being written (``enospc_at``: a full disk there).

Arming: :func:`arm` in-process, or ``LT3D_FAULTS="kill_at=N"`` / ``"enospc_at=N"`` in the
environment of a command (read once, at import); ``trace=PATH`` appends each point's label to
PATH (to count a run's points).

A point has an identity that does not depend on the process: the stage slot being run
(:data:`SLOT`, set by the stage runner), the label, the path relative to the store root with
staging and temporary names normalised, and how many times this process passed that same
(slot, label, path) before. ``kill_match`` kills at the point of that identity, so a test can
aim at one place of a cold run and hit it again in a resumed run that still has it to do.
"""

from __future__ import annotations

import errno
import os
import re
import signal
from pathlib import Path
from typing import Any

_ARMED: dict[str, Any] = {}
_COUNT = [0]
_SEEN: dict[tuple[str, str, str], int] = {}
#: The stage slot being run (set by the stage runner; part of a point's identity).
SLOT = [""]
_VOLATILE = re.compile(r"\.(staging|tmp|trash)-[^/]+")

Identity = tuple[str, str, str, int]


def arm(*, kill_at: int | None = None, enospc_at: int | None = None,
        trace: str | Path | None = None, kill_match: Identity | None = None,
        root: str | Path | None = None) -> None:
    """Arm (or, with no arguments, disarm) the fault points; the count restarts at zero.

    Args:
        kill_at: SIGKILL at the N-th point passed.
        enospc_at: raise ENOSPC at the N-th point passed.
        trace: append ``n, slot, label, path, occurrence`` of every point to this file.
        kill_match: SIGKILL at the point of this identity (module docstring).
        root: the store root paths are made relative to.
    """
    _ARMED.clear()
    _SEEN.clear()
    _COUNT[0] = 0
    if kill_at is not None:
        _ARMED["kill_at"] = int(kill_at)
    if enospc_at is not None:
        _ARMED["enospc_at"] = int(enospc_at)
    if trace is not None:
        _ARMED["trace"] = str(trace)
    if kill_match is not None:
        _ARMED["kill_match"] = tuple(kill_match)
    if _ARMED:
        _ARMED["root"] = str(Path(root).resolve()) + os.sep if root is not None else ""


def identity(label: str, path: str | Path | None) -> Identity:
    """The identity of the point about to be passed (and count it as passed)."""
    text = str(Path(path).resolve()) if path is not None else ""
    root = str(_ARMED.get("root", ""))
    if root and text.startswith(root):
        text = text[len(root):]
    text = _VOLATILE.sub(lambda m: f".{m.group(1)}", text)
    key = (SLOT[0], label, text)
    _SEEN[key] = _SEEN.get(key, 0) + 1
    return (*key, _SEEN[key])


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
    ident = identity(label, path)
    trace = _ARMED.get("trace")
    if trace:
        with open(str(trace), "a") as f:
            f.write("\t".join([str(n), *map(str, ident)]) + "\n")
    if _ARMED.get("kill_at") == n or _ARMED.get("kill_match") == ident:
        os.kill(os.getpid(), signal.SIGKILL)
    if _ARMED.get("enospc_at") == n:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path or label))


if os.environ.get("LT3D_FAULTS"):
    _from_env(os.environ["LT3D_FAULTS"])
