"""Command ``gc``: remove what interrupted writers left, damaged artifacts, unreferenced ones."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from lt3d.cliutil import StoreOpt, console
from lt3d.cliutil import fail as _fail
from lt3d.errors import LT3DError

if TYPE_CHECKING:
    from lt3d.pipeline.maintenance import Finding


def findings_table(findings: Sequence[Finding], title: str) -> Table:
    """One row per finding of :mod:`lt3d.pipeline.maintenance`."""
    t = Table(title=title, title_justify="left")
    for c in ("kind", "folder", "key", "detail"):
        t.add_column(c, overflow="fold")
    for f in findings:
        t.add_row(f.kind, f.folder, f.key, f.detail)
    return t


def gc(
    store: StoreOpt = None,
    unreferenced: Annotated[bool, typer.Option(
        "--unreferenced", help="Also remove artifacts no run of the registry refers to.")] = False,
    dry_run: Annotated[bool, typer.Option(
        "--dry-run", help="List what would be removed; remove nothing.")] = False,
) -> None:
    """Remove interrupted writers' debris and damaged artifacts (and, if asked, unreferenced).

    Nothing a live writer holds is touched (each removal takes the artifact's lock). A damaged
    or removed artifact is recomputed by the next run that needs it.
    """
    from lt3d.io.store import Store
    from lt3d.pipeline.maintenance import collect
    from lt3d.pipeline.maintenance import unreferenced as find_unreferenced

    st = Store(store)
    try:
        done = collect(st, unreferenced_too=unreferenced, dry_run=dry_run)
        left = [] if unreferenced else find_unreferenced(st)
    except LT3DError as exc:
        raise _fail(exc) from None
    verb = "would remove" if dry_run else "removed"
    if done:
        console.print(findings_table(done, f"{verb} {len(done)}"))
    console.print(f"{verb} {len(done)} item(s) from {st.root}")
    if left:
        console.print(f"{len(left)} unreferenced artifact(s) kept (no run refers to them; "
                      "`lt3d gc --unreferenced` removes them)")
