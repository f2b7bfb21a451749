"""``lt3d ingest mcap`` and ``lt3d mcap inspect``.

Only typer, rich and the standard library are imported here; each command imports the library
code it runs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from lt3d.cliutil import StoreOpt, console, json_text
from lt3d.cliutil import fail as _fail
from lt3d.errors import LT3DError

app = typer.Typer(help="MCAP recordings: inspect (ingest with `lt3d ingest mcap`).",
                  no_args_is_help=True)


def ingest_mcap_cmd(
    paths: Annotated[list[Path], typer.Argument(
        help="MCAP files (one scene each) or folders of them (their *.mcap).")],
    name: Annotated[str, typer.Option(help="Dataset name in the store.")],
    mapping: Annotated[Path | None, typer.Option(
        help="Mapping TOML (topics, channels, frames, key frames); sections left out are "
             "detected per file. `lt3d mcap inspect FILE` prints the defaults.")] = None,
    splits: Annotated[Path | None, typer.Option(
        help='Split lists JSON {"splits": {name: \\[scene names]}} (default official nuScenes '
             "lists, by scene name).")] = None,
    check: Annotated[bool, typer.Option(
        "--check", help="Read and check everything, commit nothing.")] = False,
    store: StoreOpt = None,
) -> None:
    """Ingest MCAP recordings (Foxglove protobuf / JSON, ROS 2, ROS 1): one scene per file."""
    from lt3d.data import SplitLists
    from lt3d.mcap.ingest import ingest_mcap

    try:
        split_lists = None
        if splits is not None:
            try:
                split_lists = SplitLists.from_doc(json.loads(splits.read_text()))
            except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
                raise LT3DError(f"{splits}: expected a split-lists JSON file ({exc})") from None
        res = ingest_mcap(paths, store, name=name, mapping=mapping, splits=split_lists,
                          check=check)
    except LT3DError as exc:
        raise _fail(exc) from None
    counts = ", ".join(f"{k} {v}" for k, v in res.counts.items())
    if res.path is None:
        console.print(f"checked {len(res.scenes)} file(s) for {res.name} (nothing committed): "
                      f"{counts}")
    else:
        console.print(f"ingested {res.name} into {res.path}: {counts} "
                      f"(raw taxonomy {res.raw_taxonomy})")
    n_meta = res.warnings.get("metadata_only_scenes", 0)
    if n_meta:
        console.print(f"warning: {n_meta} of {len(res.scenes)} file(s) are metadata-only exports "
                      "(no point cloud or image): their sensor records have no files (poses, "
                      "calibrations and boxes only, as a nuScenes metadata-only download)",
                      highlight=False)


@app.command("inspect")
def inspect_cmd(
    file: Annotated[Path, typer.Argument(help="An MCAP file.")],
    mapping: Annotated[Path | None, typer.Option(
        help="A mapping TOML to apply (default: the detected mapping).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Channels, schemas, encodings, counts, time span, the TF tree and the ingest mapping."""
    from lt3d.mcap.inspect import inspect_file

    try:
        doc = inspect_file(file, mapping)
    except LT3DError as exc:
        raise _fail(exc) from None
    if as_json:
        console.print_json(json_text(doc))
        return
    t = doc["time"]
    span = f"{t['duration_s']:.3f} s" if t["duration_s"] is not None else "no messages"
    console.print(f"[bold]{escape(doc['file'])}[/]: profile {doc['profile']!r}, "
                  f"{doc['library']}, {doc['messages']} messages over {span}, scene "
                  f"{escape(doc['scene_name'])!r}"
                  + ("" if doc["indexed"] else " (no message index: scanned)"))
    ct = Table(title="channels")
    for c in ("topic", "schema", "encoding", "messages", "kind", "role", "frame"):
        ct.add_column(c, justify="right" if c == "messages" else "left", overflow="fold")
    for c in doc["channels"]:
        ct.add_row(escape(c["topic"]), escape(c["schema"] or "-"),
                   f"{c['message_encoding']} / {c['schema_encoding'] or '-'}", str(c["messages"]),
                   c["kind"] or "-", escape(c["role"] or "-"), escape(c["frame_id"] or "-"))
    console.print(ct)
    if doc["tf"]["links"]:
        tt = Table(title=f"transform tree (roots: {', '.join(doc['tf']['roots'])})")
        for c in ("parent", "child", "type", "transforms"):
            tt.add_column(c, justify="right" if c == "transforms" else "left")
        for li in doc["tf"]["links"]:
            tt.add_row(escape(li["parent"]), escape(li["child"]),
                       "static" if li["static"] else "dynamic", str(li["count"]))
        console.print(tt)
    else:
        console.print("transform tree: none")
    if doc["metadata"]:
        for name, meta in doc["metadata"].items():
            console.print(f"metadata {escape(name)}: {escape(json.dumps(meta, sort_keys=True))}")
    if doc["out_of_order_messages"]:
        console.print(f"{doc['out_of_order_messages']} message(s) out of log-time order")
    if doc["key_frames"]:
        console.print(f"key frames: {doc['key_frames']['count']} (rule "
                      f"{doc['key_frames']['rule']})")
    if doc.get("metadata_only"):
        console.print("metadata-only export (lt3d-export record, boxes, no point cloud or image): "
                      "ingested as a metadata-only dataset")
    if doc["mapping_toml"]:
        console.print("mapping (lt3d ingest mcap --mapping FILE.toml):")
        console.print(escape(doc["mapping_toml"]), highlight=False, soft_wrap=True)
    for p in doc["problems"]:
        console.print(f"[bold red]would be refused:[/] {escape(p)}", soft_wrap=True)
