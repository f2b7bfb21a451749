"""``lt3d detections ...``: import, export, list, show and remove cached detections.

A typer sub-app; the main CLI mounts it with ``app.add_typer(detections_app, name="detections")``.
Errors exit with status 2 and name the file, the record and the field.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich import box
from rich.table import Table

from lt3d.cliutil import JsonStrictOpt, StoreOpt, console, json_text
from lt3d.cliutil import fail as _fail
from lt3d.errors import LT3DError

app = typer.Typer(
    help="Import, export, list and remove cached detections.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)






def _say(text: str) -> None:
    console.print(text, highlight=False, soft_wrap=True, markup=False)


@app.command("import")
def import_cmd(
    fmt: Annotated[str, typer.Argument(metavar="FORMAT", help="nusc, av2, coco or txt.")],
    path: Annotated[Path, typer.Argument(
        help="The file (for txt: the folder of .txt files; for av2: the .feather).")],
    dataset: Annotated[str, typer.Option(help="Dataset name in the store.")],
    split: Annotated[str, typer.Option(help="Split the detections' samples are in.")],
    name: Annotated[
        str, typer.Option("--name", "--detector", help="Detector name (prefixes the key).")
    ],
    detector_version: Annotated[str, typer.Option(help="Detector version.")] = "import",
    modality: Annotated[
        str | None,
        typer.Option(help="lidar or camera (default lidar for nusc and av2, else camera)."),
    ] = None,
    taxonomy: Annotated[
        str | None,
        typer.Option(help="Taxonomy of the classes (default the dataset's first: nuscenes-lt3d, "
                          "av2-lt3d for an AV2 dataset)."),
    ] = None,
    image_list: Annotated[
        Path | None, typer.Option(help="COCO: JSON mapping image ids to sample_token + channel.")
    ] = None,
    categories: Annotated[
        Path | None,
        typer.Option(help="coco/txt: JSON category list (id -> class); default taxonomy order."),
    ] = None,
    store: StoreOpt = None,
    key_out: Annotated[
        Path | None, typer.Option(help="Also write the cache key to this file.")
    ] = None,
) -> None:
    """Import a detections file into the cache (validated first; nothing cached on error).

    A nusc file is read by the reader of ``lt3d evaluate``, with the same rules (``meta``
    required, a missing score is -1, ...).
    """
    from lt3d.detections.cache import DetectionCache
    from lt3d.detections.formats import load_categories
    from lt3d.detections.stage import import_detections

    try:
        cache = DetectionCache(store)
        ds = cache.store.open_dataset(dataset)
        cats = load_categories(categories) if categories is not None else None
        if taxonomy is None:
            known = ds.manifest.get("taxonomies")
            taxonomy = str(known[0]) if isinstance(known, list) and known else "nuscenes-lt3d"
        entry = import_detections(
            cache,
            fmt,
            path,
            ds,
            split,
            name,
            version=detector_version,
            modality=modality,
            taxonomy=taxonomy,
            image_list=image_list,
            categories=cats,
        )
    except LT3DError as exc:
        raise _fail(exc) from None
    _say(
        f"{entry.key}: {entry.status} ({entry.rows} detections in {len(entry.scenes)} "
        f"scene(s), {entry.table})"
    )
    if key_out is not None:
        key_out.parent.mkdir(parents=True, exist_ok=True)
        key_out.write_text(entry.key + "\n")


@app.command("export")
def export_cmd(
    key: Annotated[str, typer.Argument(help="Entry key (or a unique prefix).")],
    out: Annotated[Path, typer.Option(help="Output file.")],
    fmt: Annotated[
        str | None,
        typer.Option("--format",
                     help="nusc or av2 (3D), coco (2D); default nusc or coco by the entry's kind."),
    ] = None,
    categories: Annotated[
        Path | None, typer.Option(help="coco: JSON category list (id -> class).")
    ] = None,
    dataset: Annotated[
        str | None, typer.Option(help="Dataset name (default: the entry's dataset).")
    ] = None,
    taxonomy: Annotated[
        str | None,
        typer.Option(help="Write the classes of this taxonomy, e.g. nuscenes-detection (the "
                          "official 10; classes without one are dropped); default the entry's."),
    ] = None,
    store: StoreOpt = None,
) -> None:
    """Export an entry to a nuScenes submission JSON, an AV2 .feather or COCO results JSON.

    With ``--taxonomy nuscenes-detection`` a submission has the official classes, which the
    nuScenes devkit and ``lt3d evaluate --preset nuscenes`` take; what was dropped is printed.
    """
    from lt3d.detections.cache import DetectionCache
    from lt3d.detections.formats import check_output_file, load_categories
    from lt3d.detections.stage import export_entry

    try:
        check_output_file(out)  # before the work: the export is one file, written atomically
        cache = DetectionCache(store)
        entry = cache.get(key)
        ds = cache.store.open_dataset(dataset) if dataset is not None else None
        cats = load_categories(categories) if categories is not None else None
        chosen = fmt or ("nusc" if entry.table == "detections_3d" else "coco")
        res = export_entry(cache, entry.key, chosen, out, dataset=ds, categories=cats,
                           taxonomy=taxonomy)
    except LT3DError as exc:
        raise _fail(exc) from None
    classes = (res.taxonomy if res.taxonomy == res.source_taxonomy
               else f"{res.taxonomy} classes from {res.source_taxonomy}")
    _say(f"{entry.key}: {res.rows} detections written to {res.path} ({chosen}, {classes})")
    if res.taxonomy != res.source_taxonomy:
        n = sum(res.dropped.values())
        detail = ": " + ", ".join(f"{c} {k}" for c, k in res.dropped.items()) if n else ""
        _say(f"dropped {n} of {n + res.rows} detections (no {res.taxonomy} class){detail}")
        _say("written per class: " + (", ".join(f"{c} {k}" for c, k in res.written.items())
                                      or "none"))
    if res.meta is not None:
        _say("meta: " + ", ".join(f"{k} {str(v).lower()}" for k, v in sorted(res.meta.items())))


@app.command("ls")
def ls_cmd(
    store: StoreOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
    json_strict: JsonStrictOpt = False,
) -> None:
    """List the cached detections (and interrupted runs)."""
    from lt3d.detections.cache import DetectionCache

    try:
        cache = DetectionCache(store)
        entries = cache.entries()
        partial = cache.partial_keys()
    except LT3DError as exc:
        raise _fail(exc) from None
    rows = [
        {
            "key": e.key,
            "detector": e.manifest["inputs"]["detector"]["name"],
            "version": e.manifest["inputs"]["detector"]["version"],
            "table": e.table,
            "dataset": e.manifest["dataset"]["name"],
            "split": e.manifest["split"],
            "scenes": len(e.scenes),
            "rows": e.rows,
            "created_at": e.manifest["created_at"],
        }
        for e in entries
    ]
    if as_json:
        _say(json_text({"entries": rows, "interrupted": partial}, strict=json_strict, indent=2,
                       sort_keys=True))
        return
    if not rows:
        _say(f"no cached detections in {cache.root}")
    else:
        t = Table(title=f"cached detections in {cache.root}", box=box.SIMPLE_HEAD)
        shown = ("key", "table", "dataset", "split", "scenes", "rows")
        for col in shown:
            t.add_column(col, justify="right" if col in ("scenes", "rows") else "left",
                         no_wrap=col == "key", overflow="fold")
        for r in rows:
            t.add_row(*(str(r[c]).removeprefix("detections_") for c in shown))
        console.print(t)
    for key, n in partial.items():
        _say(f"interrupted run {key}: {n} scene(s) staged; the next run resumes it (or `rm {key}`)")


@app.command("show")
def show_cmd(
    key: Annotated[str, typer.Argument(help="Entry key (or a unique prefix).")],
    store: StoreOpt = None,
    json_strict: JsonStrictOpt = False,
) -> None:
    """Print an entry's manifest (JSON).

    A fused entry's also gets ``provenance``: its rows per outcome (fused / relabelled /
    unmatched / passthrough / suppressed) and per source, from its provenance files.
    """
    from lt3d.detections.cache import DetectionCache

    try:
        cache = DetectionCache(store)
        entry = cache.get(key)
        doc = dict(entry.manifest)
        if "provenance" in entry.side_tables:
            import pyarrow.compute as pc

            prov = cache.open_side(entry.key, "provenance")
            if prov is not None:
                def counts(column: str) -> dict[str, int]:
                    assert prov is not None
                    pairs = pc.value_counts(prov.column(column)).to_pylist()
                    return {str(p["values"]): int(p["counts"]) for p in pairs}

                doc["provenance"] = {"rows": prov.num_rows, "outcomes": counts("outcome"),
                                     "sources": counts("source")}
    except LT3DError as exc:
        raise _fail(exc) from None
    _say(json_text(doc, strict=json_strict, indent=2, sort_keys=True))


@app.command("rm")
def rm_cmd(
    key: Annotated[str, typer.Argument(help="Entry key (a unique prefix, or an interrupted run).")],
    store: StoreOpt = None,
) -> None:
    """Remove an entry (or an interrupted run's staging area)."""
    from lt3d.detections.cache import DetectionCache

    try:
        removed = DetectionCache(store).remove(key)
    except LT3DError as exc:
        raise _fail(exc) from None
    _say(f"removed {removed}")
