"""What every command module shares: the consoles, the ``--store`` option, the error exit."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

console = Console()
err_console = Console(stderr=True)

StoreOpt = Annotated[
    Path | None,
    typer.Option("--store", help="Store root (default: $LT3D_STORE, else ./data)."),
]


def fail(exc: Exception) -> typer.Exit:
    """Print ``exc`` as an error on stderr; the exit (code 2) to raise."""
    err_console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
    return typer.Exit(code=2)
