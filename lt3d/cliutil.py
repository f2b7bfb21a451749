"""What every command module shares: the consoles, the ``--store`` option, the error exit.

And ``--json-strict`` (:data:`JsonStrictOpt`, :func:`json_text`) for the commands that print or
write JSON: Python's json writes NaN and infinities as the literals ``NaN``/``Infinity``, which
strict JSON readers (RFC 8259: browsers, ``jq``, orjson) refuse; with ``--json-strict`` they
are written as ``null``. ``metrics_summary.json`` keeps the devkit's ``NaN`` (it is the devkit's
format, and its readers are Python's json), and so do nuScenes submissions (the devkit reads
``NaN`` velocities; it crashes on ``null``).
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, TextIO

import typer
from rich.console import Console
from rich.markup import escape

#: The width of a console whose stream is not a terminal (piped, redirected, captured) when
#: ``COLUMNS`` does not give one: wide enough that no table wraps.
PIPED_WIDTH = 200


def console_width(stream: TextIO) -> int | None:
    """The width for a console on ``stream``.

    None (the terminal's own) on a terminal; else ``COLUMNS`` when set, else
    :data:`PIPED_WIDTH` (where rich would wrap at 80 columns).
    """
    try:
        if stream.isatty():
            return None
    except (AttributeError, ValueError):  # a closed or odd stream
        pass
    cols = os.environ.get("COLUMNS", "").strip()
    return int(cols) if cols.isdigit() and int(cols) > 0 else PIPED_WIDTH


console = Console(width=console_width(sys.stdout))
err_console = Console(stderr=True, width=console_width(sys.stderr))

StoreOpt = Annotated[
    Path | None,
    typer.Option("--store", help="Store root (default: $LT3D_STORE, else ./data)."),
]

JsonStrictOpt = Annotated[
    bool,
    typer.Option(
        "--json-strict",
        help="Write NaN and infinities as null (strict JSON); default: NaN, as Python's json.",
    ),
]


def strict_json(value: Any) -> Any:
    """``value`` with every NaN or infinite float replaced by None (mappings, lists walked)."""
    if isinstance(value, float):  # numpy's float64 too
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    if hasattr(value, "dtype") and getattr(value, "ndim", None) == 0:  # a numpy scalar
        return strict_json(value.item())
    return value


def json_text(value: Any, *, strict: bool = False, **dump: Any) -> str:
    """``json.dumps(value, **dump)``; with ``strict``, NaN/inf as ``null`` (RFC 8259 JSON).

    Raises:
        ValueError: with ``strict``, a value json cannot write strictly (none after the
            replacement: a safeguard).
    """
    if strict:
        return json.dumps(strict_json(value), allow_nan=False, **dump)
    return json.dumps(value, **dump)


def describe(exc: BaseException) -> str:
    """The one-line message of an error: ``<file>: <strerror>`` for an OS error with a file."""
    if isinstance(exc, OSError) and exc.strerror:
        files = [os.fsdecode(f) for f in (exc.filename, exc.filename2) if f is not None]
        if files:
            return f"{' -> '.join(files)}: {exc.strerror}"
        return exc.strerror
    return str(exc)


def fail(exc: BaseException) -> typer.Exit:
    """Print ``exc`` as an error on stderr; the exit (code 2) to raise.

    An :class:`OSError` is printed as ``<file>: <strerror>`` (its ``filename``), never as a
    traceback.
    """
    err_console.print(f"[bold red]error:[/] {escape(describe(exc))}", highlight=False,
                      soft_wrap=True)
    return typer.Exit(code=2)
