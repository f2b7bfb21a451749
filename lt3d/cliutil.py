"""What every command module shares: the consoles, the ``--store`` option, the error exit."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape

console = Console()
err_console = Console(stderr=True)

StoreOpt = Annotated[
    Path | None,
    typer.Option("--store", help="Store root (default: $LT3D_STORE, else ./data)."),
]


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
