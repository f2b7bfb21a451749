"""``lt3d ingest av2``: the command (typer, rich and the standard library only at import)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lt3d.cliutil import StoreOpt, console
from lt3d.cliutil import fail as _fail
from lt3d.errors import LT3DError


def ingest_av2_cmd(
    root: Annotated[Path, typer.Argument(help="AV2 sensor dataset root (holding train/ val/ "
                                              "test/).")],
    split: Annotated[list[str], typer.Option(
        help="train, val or test (repeat for one dataset of several splits, e.g. train's logs "
             "for the av2-lt3d groups beside val's).")],
    logs: Annotated[list[str] | None, typer.Option(
        "--logs", help="Log ids to ingest (repeat the option, or comma-separated; default every "
                       "log of the split).")
    ] = None,
    name: Annotated[str | None, typer.Option(
        help="Dataset name in the store (default av2-<split>[-<split>...]).")] = None,
    store: StoreOpt = None,
) -> None:
    """Ingest an Argoverse 2 sensor-dataset split: one scene per log, one sample per sweep."""
    from lt3d.io.av2.ingest import ingest_av2

    try:
        ids = [x.strip() for v in logs or [] for x in v.split(",") if x.strip()]
        res = ingest_av2(root, split, store, logs=ids or None, name=name)
    except LT3DError as exc:
        raise _fail(exc) from None
    counts = ", ".join(f"{k} {v}" for k, v in res.counts.items())
    console.print(f"ingested {res.name} into {res.path}: {len(res.logs)} log(s), {counts} "
                  "(taxonomy av2-lt3d)", highlight=False)
    n_meta = int(res.warnings.get("metadata_only_logs", 0))
    if n_meta:
        console.print(f"warning: {n_meta} of {len(res.logs)} log(s) are metadata-only (no "
                      "LiDAR or camera files): samples, boxes and LiDAR rows without "
                      "their files, no camera rows, as a nuScenes metadata-only download",
                      highlight=False)
    other = {k: v for k, v in res.warnings.items() if k != "metadata_only_logs"}
    if other:
        console.print("warnings: " + ", ".join(f"{k} {v}" for k, v in other.items()),
                      highlight=False)
