"""What a committed artifact folder holds, and whether it still does.

Every folder lt3d commits (a dataset, a detection cache entry, an evaluation, a report, a
synthetic source) carries ``.files.json``, written in the staging folder just before the commit:
per file (relative path) its size, modification time (ns) and SHA-256. A rename keeps both, so
the record describes the committed files exactly.

:func:`verify` checks a folder against its record: the file set and every size always (cheap:
one ``stat`` per file), and the SHA-256 of each file whose size or modification time changed, or
of every file with ``deep=True`` (``lt3d check --deep``). A cache hit runs the cheap check; a
damaged artifact is reported with its key and recomputed.

The record is a dot file, so it is not part of the artifact's content (the same inputs give the
same artifact bytes; the times differ).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lt3d.io import faults

RECORD = ".files.json"
RECORD_VERSION = 1


def sha256_file(path: Path) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _content_files(folder: Path) -> list[Path]:
    """The files of an artifact folder: all but dot names (at any depth)."""
    out: list[Path] = []
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        base = Path(dirpath)
        out.extend(base / f for f in sorted(filenames) if not f.startswith("."))
    return out


def record_files(folder: Path,
                 known: Mapping[str, tuple[int, int, str]] | None = None) -> dict[str, Any]:
    """Write ``folder/.files.json`` describing every (non-dot) file in it; return the record.

    ``known``: SHA-256 digests the caller computed while writing files (relative path ->
    ``(bytes, mtime_ns, sha256)``, e.g. from the bytes it wrote); a file whose size and
    modification time are still those is not read again. Every other file is hashed.
    """
    files: dict[str, Any] = {}
    known = known or {}
    for path in _content_files(folder):
        st = path.stat()
        rel = path.relative_to(folder).as_posix()
        have = known.get(rel)
        if have is not None and have[0] == st.st_size and have[1] == st.st_mtime_ns:
            digest = have[2]
        else:
            digest = sha256_file(path)
        files[rel] = {"bytes": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": digest}
    doc = {"version": RECORD_VERSION, "files": files}
    tmp = folder / f"{RECORD}.tmp-{os.getpid()}"
    tmp.write_text(_record_text(files))
    faults.point("write", folder / RECORD)
    os.replace(tmp, folder / RECORD)
    return doc


def _record_text(files: dict[str, Any]) -> str:
    """The record's text: ``json.dumps(doc, sort_keys=True, indent=1)`` and a newline.

    The same bytes, built with the C string encoder per entry (``json``'s indenting encoder is
    pure Python: 0.4 s for a dataset of 15,000 sensor files).
    """
    enc = json.encoder.encode_basestring_ascii
    entries = []
    for rel in sorted(files):
        e = files[rel]
        entries.append(f'  {enc(rel)}: {{\n   "bytes": {int(e["bytes"])},\n   "mtime_ns": '
                       f'{int(e["mtime_ns"])},\n   "sha256": {enc(e["sha256"])}\n  }}')
    body = ("{\n" + ",\n".join(entries) + "\n }") if entries else "{}"
    return f'{{\n "files": {body},\n "version": {RECORD_VERSION}\n}}\n'


def read_record(folder: Path) -> dict[str, Any] | None:
    """A folder's record, or None when it has none (or it cannot be read)."""
    try:
        doc = json.loads((folder / RECORD).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or not isinstance(doc.get("files"), dict):
        return None
    return doc


def verify(folder: Path, *, deep: bool = False) -> list[str]:
    """What is wrong with a committed folder (empty: nothing found); see the module docstring.

    A folder without a record (written by an older lt3d) is reported only with ``deep=True``.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return [f"{folder}: missing"]
    record = read_record(folder)
    if record is None:
        return [f"{folder}: no {RECORD} (cannot be verified)"] if deep else []
    problems: list[str] = []
    files: dict[str, Any] = record["files"]
    for rel, want in sorted(files.items()):
        path = folder / rel
        try:
            st = path.stat()
        except OSError:
            problems.append(f"{path}: missing")
            continue
        if st.st_size != want.get("bytes"):
            problems.append(f"{path}: {st.st_size} bytes, expected {want.get('bytes')}")
            continue
        if deep or st.st_mtime_ns != want.get("mtime_ns"):
            try:
                digest = sha256_file(path)
            except OSError as exc:
                problems.append(f"{path}: unreadable ({exc.strerror})")
                continue
            if digest != want.get("sha256"):
                problems.append(f"{path}: content changed (SHA-256 {digest[:12]}.., expected "
                                f"{str(want.get('sha256'))[:12]}..)")
    for path in _content_files(folder):
        rel = path.relative_to(folder).as_posix()
        if rel not in files:
            problems.append(f"{path}: not part of the committed artifact")
    return problems
