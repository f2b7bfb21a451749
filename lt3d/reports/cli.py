"""Commands ``sql``, ``check`` and ``report`` (the main CLI mounts them)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.table import Table

from lt3d.cliutil import StoreOpt, console
from lt3d.cliutil import fail as _fail
from lt3d.errors import LT3DError

if TYPE_CHECKING:
    import pyarrow as pa

app = typer.Typer(help="Reports over the store.", no_args_is_help=True,
                  pretty_exceptions_enable=False)






def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def print_table(table: pa.Table, title: str | None = None, max_rows: int | None = None) -> None:
    """Print an Arrow table with rich (at most ``max_rows`` rows, then a count of the rest)."""
    import pyarrow as pa

    t = Table(title=title)
    for name in table.column_names:
        numeric = pa.types.is_integer(table.schema.field(name).type) or pa.types.is_floating(
            table.schema.field(name).type)
        t.add_column(name, justify="right" if numeric else "left")
    shown = table if max_rows is None else table.slice(0, max_rows)
    for row in shown.to_pylist():
        t.add_row(*(_cell(row[c]) for c in table.column_names))
    console.print(t)
    if shown.num_rows < table.num_rows:
        console.print(f"... {table.num_rows - shown.num_rows} more rows ({table.num_rows} in all)")


def write_result(table: pa.Table, out: Path) -> None:
    """Write a result as CSV or Parquet (by suffix), atomically: a temp file, then a rename.

    Raises:
        LT3DError: an unknown suffix or a failed write.
    """
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    suffix = out.suffix.lower()
    if suffix not in (".csv", ".parquet"):
        raise LT3DError(f"--out {out}: expected a .csv or .parquet file")
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    os.close(fd)
    try:
        if suffix == ".csv":
            pacsv.write_csv(table, tmp)
        else:
            pq.write_table(table, tmp)
        os.replace(tmp, out)
    except (OSError, pa.ArrowException) as exc:
        raise LT3DError(f"--out {out}: cannot write the result ({exc})") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@app.command()
def sql(
    query: Annotated[str | None, typer.Argument(help="SQL text over the store's views.")] = None,
    file: Annotated[
        Path | None, typer.Option("--file", "-f", help="Run this .sql file instead.")
    ] = None,
    param: Annotated[
        list[str] | None,
        typer.Option("--param", "-p", help="Bind $NAME: NAME=VALUE (numbers parsed). Repeatable."),
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="Write the result to a .csv or .parquet file.")
    ] = None,
    store: StoreOpt = None,
    max_rows: Annotated[int, typer.Option(help="Rows to print (the file gets all).")] = 100,
) -> None:
    """Run one read-only SQL query (or a sql/ file) over DuckDB views of the store.

    Only a SELECT (or an EXPLAIN of one) runs; COPY, ATTACH, CREATE, INSTALL, SET and every other
    statement are refused (exit 2). --param run_id=latest (run, run_a, run_b too; latest~N, a
    run id prefix) is resolved with the registry, as lt3d runs show does.
    """
    from lt3d.reports.duck import (
        parse_param,
        query_params,
        read_query,
        resolve_run_params,
        run_sql,
    )

    try:
        if (query is None) == (file is None):
            raise LT3DError("expected a QUERY argument or --file FILE (one of them)")
        params = dict(parse_param(p) for p in param or [])
        text = read_query(file) if file is not None else str(query)
        params = resolve_run_params(store, params, query_params(text))
        result = run_sql(store, text, params)
        if out is not None:
            write_result(result, out)
    except LT3DError as exc:
        raise _fail(exc) from None
    if out is not None:
        console.print(f"{result.num_rows} rows written to {out}")
    else:
        print_table(result, max_rows=max_rows)


def _print_entries(rows: pa.Table) -> None:
    """One plain line per cache entry with offending rows: its key, row count and fix."""
    if "detector_key" not in rows.column_names:
        return
    keys = rows.column("detector_key").to_pylist()
    fixes = rows.column("fix").to_pylist() if "fix" in rows.column_names else [None] * len(keys)
    first_fix: dict[str, Any] = {}
    for k, f in zip(keys, fixes, strict=True):
        first_fix.setdefault(k, f)
    for k, f in first_fix.items():
        console.print(f"  entry {k}: {keys.count(k)} rows" + (f"; fix: {f}" if f else ""),
                      highlight=False, soft_wrap=True, markup=False)


@app.command()
def check(
    store: StoreOpt = None,
    max_rows: Annotated[int, typer.Option(help="Offending rows to print per check.")] = 5,
    deep: Annotated[bool, typer.Option(
        "--deep", help="Hash every file of every artifact (default: sizes, and the hash of "
                       "files whose size or time changed).")] = False,
) -> None:
    """Check the store's artifacts against their file records and run every sql/checks/*.sql.

    Exits 1 if an artifact is damaged, an interrupted writer left debris, or a check returns
    rows.
    """
    from lt3d.io.store import Store
    from lt3d.pipeline.maintenance import scan
    from lt3d.pipeline.store_cli import findings_table
    from lt3d.reports.duck import run_checks

    try:
        findings = scan(Store(store), deep=deep)
        results = run_checks(store)
    except LT3DError as exc:
        raise _fail(exc) from None
    if findings:
        console.print(findings_table(findings, f"[bold red]FAIL[/] integrity: "
                                     f"{len(findings)} damaged or left-over item(s)"))
        console.print("a re-run recomputes a damaged artifact; `lt3d gc` removes damaged ones "
                      "and debris, `lt3d detections rm KEY` one entry")
    else:
        console.print(f"[green]pass[/] integrity{' (deep)' if deep else ''}: every artifact "
                      "matches its file record")
    for r in results:
        mark = "[green]pass[/]" if r.passed else "[bold red]FAIL[/]"
        console.print(f"{mark} {r.name}: {r.num_rows} rows")
        if not r.passed:
            print_table(r.rows, max_rows=max_rows)
            _print_entries(r.rows)
    failed = [r.name for r in results if not r.passed]
    if failed:
        console.print(f"{len(failed)} of {len(results)} checks failed: {', '.join(failed)}")
    if failed or findings:
        raise typer.Exit(code=1)
    console.print(f"all {len(results)} checks passed")


@app.command()
def report(
    run: Annotated[str, typer.Argument(help="Run id, unique prefix, latest or latest~N.")],
    store: StoreOpt = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Report folder (default: <store>/runs/<run_id>)."),
    ] = None,
) -> None:
    """Write a run's HTML report (self-contained) and its Markdown twin; print the HTML path."""
    from lt3d.reports.html import write_report

    try:
        paths = write_report(store, run, out)
    except (LT3DError, ValueError, OSError) as exc:
        raise _fail(exc) from None
    typer.echo(str(paths.html))
