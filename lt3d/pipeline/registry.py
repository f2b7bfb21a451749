"""The run registry: every benchmark run, its stages and metrics, in ``<store>/registry.duckdb``.

Tables (DDL in ``registry.sql``): ``runs``, ``run_stages``, ``run_methods``, ``run_metrics``.
DuckDB lets one process hold a read-write connection to a file and blocks every other process
meanwhile, so each write opens, writes and closes at once; reads open read-only.

``run_metrics`` is long: one row per value, keyed by ``metric`` and whichever of
``class_name``, ``group_name``, ``lca`` and ``dist_th_m`` apply (see :func:`flatten_summary`).
"""

from __future__ import annotations

import json
import math
import secrets
import subprocess
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa

import lt3d
from lt3d.errors import LT3DError, UnknownName
from lt3d.io import faults
from lt3d.io.store import Store
from lt3d.pipeline.summary import is_av2_summary

REGISTRY_FILE = "registry.duckdb"
#: How long a registry open is retried while another process holds the file (seconds).
_RETRY_S = 120.0
TP_ERRORS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
METRIC_COLUMNS = ("run_id", "method", "preset", "metric", "class_name", "group_name", "lca",
                  "dist_th_m", "value")


def _ddl() -> str:
    return resources.files("lt3d.pipeline").joinpath("registry.sql").read_text()


def code_version() -> str:
    """The lt3d version, with the git commit of the source tree when it is a checkout."""
    root = Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"],
                             capture_output=True, text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return lt3d.__version__
    commit = out.stdout.strip()
    return f"{lt3d.__version__}+g{commit}" if out.returncode == 0 and commit else lt3d.__version__


def new_run_id(now: datetime | None = None) -> str:
    """A run id, sortable by start time: ``r20261213T104512-3fa9c1``."""
    t = (now or datetime.now(UTC)).strftime("%Y%m%dT%H%M%S")
    return f"r{t}-{secrets.token_hex(3)}"


def _num(v: Any) -> float:
    return float("nan") if v is None else float(v)


def flatten_summary(summary: Mapping[str, Any]) -> list[tuple[Any, ...]]:
    """An evaluation summary as ``(metric, class_name, group_name, lca, dist_th_m, value)`` rows.

    Metrics: ``ap`` (class, lca, threshold), ``ap_mean`` (class, lca: mean over thresholds),
    ``map`` (lca: the mean over classes), ``group_map`` (group, lca; groups All/Many/Medium/Few
    where the preset has them), ``nds``, the TP errors per class (``trans_err`` ... at lca 0)
    and their class means (class null), and ``tp_score`` per error (class = the error's name).
    Presets without a hierarchy give their plain APs at lca 0. An AV2 preset's summary:
    :func:`flatten_av2_summary`.
    """
    if is_av2_summary(summary):
        return flatten_av2_summary(summary)
    rows: list[tuple[Any, ...]] = []
    levels = summary.get("hierarchy") or {"LCA0": {k: summary[k] for k in (
        "label_aps", "mean_dist_aps", "mean_ap")}}
    for level, block in sorted(levels.items()):
        lca = int(level.removeprefix("LCA"))
        for cls, per_th in sorted(block["label_aps"].items()):
            for th, v in sorted(per_th.items(), key=lambda kv: float(kv[0])):
                rows.append(("ap", cls, None, lca, float(th), _num(v)))
        for cls, v in sorted(block["mean_dist_aps"].items()):
            rows.append(("ap_mean", cls, None, lca, None, _num(v)))
        rows.append(("map", None, None, lca, None, _num(block["mean_ap"])))
    for group, vals in sorted((summary.get("groups") or {}).items()):
        for level, v in sorted(vals.items()):
            if level.startswith("LCA"):
                rows.append(("group_map", None, group, int(level[3:]), None, _num(v)))
    for cls, errs in sorted(summary.get("label_tp_errors", {}).items()):
        for name in TP_ERRORS:
            if name in errs:
                rows.append((name, cls, None, 0, None, _num(errs[name])))
    for name, v in sorted(summary.get("tp_errors", {}).items()):
        rows.append((name, None, None, 0, None, _num(v)))
    for name, v in sorted(summary.get("tp_scores", {}).items()):
        rows.append(("tp_score", name, None, 0, None, _num(v)))
    rows.append(("nds", None, None, None, None, _num(summary["nd_score"])))
    return rows


#: The per-category figures of an AV2 summary and their metric names here.
AV2_METRICS = (("AP", "ap_mean"), ("ATE", "ate"), ("ASE", "ase"), ("AOE", "aoe"), ("CDS", "cds"))


def flatten_av2_summary(summary: Mapping[str, Any]) -> list[tuple[Any, ...]]:
    """An AV2 preset's summary as :func:`flatten_summary` rows (unrounded values).

    Per category at lca 0: ``ap`` per threshold (``ap_by_threshold``), ``ap_mean`` (av2's AP,
    the mean over its thresholds), ``ate``,
    ``ase``, ``aoe``, ``cds``; their averages with class null (``map`` for the AP). With a
    hierarchy (``av2-lt3d``): LCA 1 and 2 as ``ap_mean`` / ``map`` at lca 1, 2, and LCA 0 as
    ``ap_h`` / ``map_h`` at lca 0 (the hierarchy's LCA 0 AP is not av2's AP); ``group_map`` per
    group and level where the summary has groups.
    """
    rows: list[tuple[Any, ...]] = []
    by_threshold: Mapping[str, Any] = summary.get("ap_by_threshold") or {}
    for cls, figures in sorted(summary["categories"].items()):
        for th, v in sorted((by_threshold.get(cls) or {}).items(), key=lambda kv: float(kv[0])):
            rows.append(("ap", cls, None, 0, float(th), _num(v)))
        for key, metric in AV2_METRICS:
            if key in figures:
                rows.append((metric, cls, None, 0, None, _num(figures[key])))
    avg = summary["average"]
    for key, metric in AV2_METRICS:
        if key in avg:
            rows.append(("map" if key == "AP" else metric, None, None, 0, None, _num(avg[key])))
    for level, block in sorted((summary.get("hierarchy") or {}).items()):
        lca = int(str(level).removeprefix("LCA"))
        aps = {c: v for c, v in (block.get("label_aps") or {}).items()}
        ap, mean = ("ap_h", "map_h") if lca == 0 else ("ap_mean", "map")
        vals = []
        for cls, v in sorted(aps.items()):
            if isinstance(v, Mapping):  # per threshold
                for th, x in sorted(v.items(), key=lambda kv: float(kv[0])):
                    rows.append(("ap_h" if lca == 0 else "ap", cls, None, lca, float(th),
                                 _num(x)))
                v = sum(_num(x) for x in v.values()) / len(v) if v else None
            rows.append((ap, cls, None, lca, None, _num(v)))
            vals.append(_num(v))
        m = block.get("mean_ap")
        if m is None and vals:
            m = sum(vals) / len(vals)
        if m is not None:
            rows.append((mean, None, None, lca, None, _num(m)))
    groups: Mapping[str, Any] = summary.get("groups") or {}
    for k, v in sorted(groups.items()):
        if not isinstance(v, Mapping):
            continue
        for kk, x in sorted(v.items()):
            # {group: {LCAk: m}} or {LCAk: {group: m}}
            group, level = (kk, k) if str(k).startswith("LCA") else (k, kk)
            if str(level).startswith("LCA") and isinstance(x, int | float):
                rows.append(("group_map", None, group, int(str(level)[3:]), None, _num(x)))
    return rows


@dataclass(frozen=True)
class StageRecord:
    """One stage of a run as the registry stores it."""

    stage: str
    slot: str
    key: str | None
    status: str
    reason: str
    seconds: float
    inputs: Mapping[str, Any]


class Registry:
    """The run registry of a store.

    Args:
        store: the store (or its root).
    """

    def __init__(self, store: Store | str | Path | None = None) -> None:
        self.store = store if isinstance(store, Store) else Store(store)
        self.path = self.store.root / REGISTRY_FILE

    # -- connections ---------------------------------------------------------------------------
    def _connect(self, read_only: bool) -> duckdb.DuckDBPyConnection:
        """Open the file, retrying while another process (a user's DuckDB shell) holds it."""
        deadline = time.monotonic() + _RETRY_S
        sleep = 0.02
        while True:
            try:
                return duckdb.connect(str(self.path), read_only=read_only)
            except duckdb.IOException as exc:
                if "lock" not in str(exc).lower() or time.monotonic() > deadline:
                    raise LT3DError(f"{self.path}: cannot open the run registry ({exc})"
                                    ) from None
                time.sleep(sleep)
                sleep = min(2 * sleep, 0.5)

    @contextmanager
    def _lock(self, shared: bool) -> Iterator[None]:
        """The registry's lock: writers one at a time, readers together (never with a writer).

        A store that cannot hold a lock file (read-only) is read without it.
        """
        from lt3d.io.locks import key_lock

        with ExitStack() as stack:
            try:
                stack.enter_context(key_lock(self.store.root, "registry", REGISTRY_FILE,
                                             shared=shared))
            except LT3DError:
                if not shared:
                    raise
            yield

    @contextmanager
    def write(self) -> Iterator[duckdb.DuckDBPyConnection]:
        """A short read-write transaction (creates the tables on first use); commits on exit.

        Writers take the registry's lock, so concurrent runs queue for a moment instead of
        failing on DuckDB's file lock; the file is closed at once after each write.
        """
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise LT3DError(f"{self.path.parent}: cannot create the store ({exc.strerror})"
                            ) from None
        with self._lock(shared=False):
            con = self._connect(read_only=False)
            try:
                con.execute(_ddl())
                con.execute("begin transaction")
                yield con
                faults.point("registry", self.path)
                con.execute("commit")
            except BaseException:
                con.execute("rollback")
                raise
            finally:
                con.close()

    @contextmanager
    def read(self) -> Iterator[duckdb.DuckDBPyConnection]:
        """A read-only connection (an empty in-memory registry when none exists yet)."""
        with self._lock(shared=True):
            if self.path.is_file():
                con = self._connect(read_only=True)
            else:
                con = duckdb.connect()
                con.execute(_ddl())
            try:
                yield con
            finally:
                con.close()

    # -- writing -------------------------------------------------------------------------------
    def start_run(self, run_id: str, config_name: str, config_hash: str,
                  config_json: str, *, started_at: datetime | None = None) -> None:
        """Record a run as ``running``."""
        with self.write() as con:
            con.execute(
                "insert into runs (run_id, config_name, config_hash, config_json, code_version,"
                " started_at, status) values ($id, $name, $hash, $json, $code, $t, 'running')",
                {"id": run_id, "name": config_name, "hash": config_hash, "json": config_json,
                 "code": code_version(), "t": started_at or datetime.now(UTC)},
            )

    def add_stage(self, run_id: str, rec: StageRecord) -> None:
        """Append one stage record to a run."""
        with self.write() as con:
            con.execute(
                "insert into run_stages (run_id, seq, stage, slot, key, status, reason, seconds,"
                " inputs_json, ended_at) select $id, coalesce(max(seq), 0) + 1, $stage, $slot,"
                " $key, $status, $reason, $seconds, $inputs, $t from run_stages where run_id = $id",
                {"id": run_id, "stage": rec.stage, "slot": rec.slot, "key": rec.key,
                 "status": rec.status, "reason": rec.reason, "seconds": rec.seconds,
                 "inputs": json.dumps(rec.inputs, sort_keys=True), "t": datetime.now(UTC)},
            )

    def add_evaluation(self, run_id: str, method: str, preset: str, detections_key: str,
                       evaluation_key: str, summary: Mapping[str, Any],
                       calibration_key: str | None = None) -> None:
        """Record one evaluated method: its keys and every metric of its summary."""
        rows = flatten_summary(summary)
        cols: list[tuple[Any, ...]] = list(zip(*rows, strict=True)) if rows else [()] * 6
        n = len(rows)
        table = pa.table({
            "run_id": [run_id] * n, "method": [method] * n, "preset": [preset] * n,
            "metric": pa.array(cols[0], pa.string()),
            "class_name": pa.array(cols[1], pa.string()),
            "group_name": pa.array(cols[2], pa.string()),
            "lca": pa.array(cols[3], pa.int32()),
            "dist_th_m": pa.array(cols[4], pa.float64()),
            "value": pa.array(cols[5], pa.float64()),
        })
        with self.write() as con:
            con.execute("delete from run_methods where run_id = $id and method = $m and"
                        " preset = $p", {"id": run_id, "m": method, "p": preset})
            con.execute("delete from run_metrics where run_id = $id and method = $m and"
                        " preset = $p", {"id": run_id, "m": method, "p": preset})
            con.execute("insert into run_methods values ($id, $m, $p, $d, $e, $c)",
                        {"id": run_id, "m": method, "p": preset, "d": detections_key,
                         "e": evaluation_key, "c": calibration_key})
            con.register("new_metrics", table)
            con.execute("insert into run_metrics select * from new_metrics")
            con.unregister("new_metrics")

    def set_facts(self, run_id: str, *, dataset: str | None = None,
                  fingerprint: str | None = None, calibrate_split: str | None = None,
                  evaluate_split: str | None = None,
                  detector_keys: Mapping[str, str] | None = None) -> None:
        """Record facts of a running run as they become known (the report reads them)."""
        with self.write() as con:
            con.execute(
                "update runs set dataset = coalesce($ds, dataset),"
                " fingerprint = coalesce($fp, fingerprint),"
                " calibrate_split = coalesce($cs, calibrate_split),"
                " evaluate_split = coalesce($es, evaluate_split),"
                " detector_keys = coalesce($dk, detector_keys) where run_id = $id",
                {"id": run_id, "ds": dataset, "fp": fingerprint, "cs": calibrate_split,
                 "es": evaluate_split,
                 "dk": json.dumps(dict(detector_keys), sort_keys=True) if detector_keys else None},
            )

    def finish_run(self, run_id: str, status: str, *, dataset: str | None = None,
                   fingerprint: str | None = None, calibrate_split: str | None = None,
                   evaluate_split: str | None = None,
                   detector_keys: Mapping[str, str] | None = None,
                   error: str | None = None, report_path: str | None = None) -> None:
        """Close a run: ``completed`` or ``failed`` with the facts known by then."""
        with self.write() as con:
            con.execute(
                "update runs set status = $status, ended_at = $t, error = $error,"
                " dataset = coalesce($ds, dataset), fingerprint = coalesce($fp, fingerprint),"
                " calibrate_split = coalesce($cs, calibrate_split),"
                " evaluate_split = coalesce($es, evaluate_split),"
                " detector_keys = coalesce($dk, detector_keys),"
                " report_path = coalesce($rp, report_path) where run_id = $id",
                {"id": run_id, "status": status, "t": datetime.now(UTC), "error": error,
                 "ds": dataset, "fp": fingerprint, "cs": calibrate_split, "es": evaluate_split,
                 "dk": json.dumps(dict(detector_keys), sort_keys=True) if detector_keys else None,
                 "rp": report_path},
            )

    # -- reading -------------------------------------------------------------------------------
    def runs(self, limit: int | None = None) -> pa.Table:
        """Runs, newest first."""
        with self.read() as con:
            q = ("select run_id, config_name, config_hash, status, started_at, ended_at,"
                 " epoch(ended_at) - epoch(started_at) as seconds, code_version, dataset"
                 " from runs order by started_at desc, run_id desc")
            if limit is not None:
                return con.sql(q + " limit $n", params={"n": limit}).to_arrow_table()
            return con.sql(q).to_arrow_table()

    def resolve(self, run: str) -> str:
        """A run id from an id, a unique id prefix, ``latest`` or ``latest~N``.

        Raises:
            UnknownName: no (or more than one) run matches.
        """
        with self.read() as con:
            if run == "latest" or run.startswith("latest~"):
                back = int(run[7:] or 0) if run != "latest" else 0
                got = con.execute("select run_id from runs order by started_at desc, run_id desc"
                                  " limit 1 offset $n", {"n": back}).fetchall()
            else:
                got = con.execute("select run_id from runs where starts_with(run_id, $p)",
                                  {"p": run}).fetchall()
        if len(got) != 1:
            what = "no run" if not got else f"{len(got)} runs"
            raise UnknownName(f"{what} matching {run!r} in {self.path}")
        return str(got[0][0])

    def run(self, run: str) -> dict[str, Any]:
        """A run's row, stages and methods (``run`` resolved by :meth:`resolve`)."""
        run_id = self.resolve(run)
        with self.read() as con:
            rows = con.sql("select * from runs where run_id = $id",
                           params={"id": run_id}).to_arrow_table().to_pylist()
            out: dict[str, Any] = dict(rows[0])
            out["stages"] = con.sql("select * from run_stages where run_id = $id order by seq",
                                    params={"id": run_id}).to_arrow_table().to_pylist()
            out["methods"] = con.sql("select * from run_methods where run_id = $id order by"
                                     " method, preset", params={"id": run_id}
                                     ).to_arrow_table().to_pylist()
        return out

    def metrics(self, run: str) -> pa.Table:
        """A run's ``run_metrics`` rows."""
        run_id = self.resolve(run)
        with self.read() as con:
            return con.sql("select * from run_metrics where run_id = $id order by method,"
                           " preset, metric, class_name, lca, dist_th_m",
                           params={"id": run_id}).to_arrow_table()


def compare_runs(registry: Registry, a: str, b: str, threshold: float = 0.01,
                 metrics: Sequence[str] = ("ap_mean", "map", "group_map", "nds")) -> pa.Table:
    """Per-value deltas ``b - a`` of two runs, with the regressions flagged.

    ``regression`` is true where ``b`` is worse than ``a`` by more than ``threshold``: lower for
    the AP-like metrics, higher for TP errors (compared only when named in ``metrics``). A value
    present in one run only has a null delta and is not a regression.
    """
    ra, rb = registry.resolve(a), registry.resolve(b)
    lower_better = [m for m in metrics if m in TP_ERRORS]
    with registry.read() as con:
        return con.sql(
            """
            with a as (select * from run_metrics where run_id = $a and list_contains($m, metric)),
            b as (select * from run_metrics where run_id = $b and list_contains($m, metric)),
            joined as (
                select coalesce(a.method, b.method) as method,
                       coalesce(a.preset, b.preset) as preset,
                       coalesce(a.metric, b.metric) as metric,
                       coalesce(a.class_name, b.class_name) as class_name,
                       coalesce(a.group_name, b.group_name) as group_name,
                       coalesce(a.lca, b.lca) as lca,
                       coalesce(a.dist_th_m, b.dist_th_m) as dist_th_m,
                       a.value as value_a, b.value as value_b
                from a full outer join b
                  on a.method = b.method and a.preset = b.preset and a.metric = b.metric
                 and a.class_name is not distinct from b.class_name
                 and a.group_name is not distinct from b.group_name
                 and a.lca is not distinct from b.lca
                 and a.dist_th_m is not distinct from b.dist_th_m
            )
            select *, value_b - value_a as delta,
                   coalesce(case when list_contains($lower, metric)
                                 then value_b - value_a > $th
                                 else value_a - value_b > $th end, false) as regression
            from joined
            order by method, preset, metric, class_name, group_name, lca, dist_th_m
            """,
            params={"a": ra, "b": rb, "m": list(metrics), "lower": lower_better or [""],
                    "th": threshold},
        ).to_arrow_table()


def nan_to_none(v: float | None) -> float | None:
    """``None`` for NaN (for printing)."""
    return None if v is None or math.isnan(v) else v
