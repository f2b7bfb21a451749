"""Commands ``sql``, ``check`` and ``report`` (the main CLI mounts them)."""

from __future__ import annotations

import typer

app = typer.Typer(help="Reports over the store.", no_args_is_help=True,
                  pretty_exceptions_enable=False)
