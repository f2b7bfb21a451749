"""DuckDB views over the store, the report queries in sql/reports and ``lt3d sql`` (issue 7)."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from lt3d.cli import app as main_app
from lt3d.io.parquet import write_table
from lt3d.io.schemas import EVAL_THRESHOLDS, schema_of, threshold_suffix
from lt3d.metrics.curves import calc_ap, metric_data
from lt3d.metrics.matching import processing_order
from lt3d.pipeline.registry import Registry
from lt3d.reports.duck import (
    VIEWS,
    QueryError,
    connect,
    parse_param,
    query_params,
    run_sql,
    sql_literal,
)
from lt3d.taxonomy import load_taxonomy

REPORTS = Path(__file__).resolve().parents[2] / "sql" / "reports"
TOL = 1e-9
runner = CliRunner()


def _sql(name: str) -> Path:
    return REPORTS / f"{name}.sql"


def _rows(table: pa.Table) -> list[dict[str, Any]]:
    return list(table.to_pylist())


def _columns(store: Path | str) -> dict[str, list[str]]:
    con = connect(store)
    try:
        return {v: list(con.sql(f"select * from {v} limit 0").columns) for v in VIEWS}
    finally:
        con.close()


def _python_ap(is_tp: np.ndarray, score: np.ndarray, npos: int, min_recall: float,
               min_precision: float) -> float:
    """The Python metric on predictions given in row order (processing order applied here)."""
    if npos == 0 or not is_tp.any():
        return 0.0
    order = processing_order(score)
    tp, conf = is_tp[order].astype(float), score[order]
    n_tp = int(tp.sum())
    errs = {k: np.zeros(n_tp) for k in ("trans_err", "vel_err", "scale_err", "orient_err",
                                        "attr_err")}
    md = metric_data(tp, conf, npos, errs, conf[tp == 1.0])
    return calc_ap(md, min_recall, min_precision)


# -- views --------------------------------------------------------------------------------------
def test_views_cover_the_store(report_store: dict[str, Any]) -> None:
    store = Path(report_store["store"])
    keys = report_store["keys"]
    con = connect(store)
    try:
        def one(q: str, **params: Any) -> Any:
            return con.sql(q, params=params or None).fetchall()[0][0]

        samples = pq.read_table(store / "datasets" / "synth" / "samples.parquet")
        assert one("select count(*) from samples where dataset = 'synth'") == samples.num_rows
        annotations = pq.read_metadata(store / "datasets" / "synth" / "annotations.parquet")
        assert one("select count(*) from annotations") == annotations.num_rows
        manifests = {
            k: json.loads((store / "detections" / k / "_manifest.json").read_text())
            for k in keys.values()
        }
        for role, key in keys.items():
            table = "detections_2d" if role == "camera_2d" else "detections"
            n = one(f"select count(*) from {table} where detector_key = $k", k=key)
            assert n == manifests[key]["rows"] > 0
            name = manifests[key]["inputs"]["detector"]["name"]
            assert one(f"select distinct detector from {table} where detector_key = $k",
                       k=key) == name
        n_3d = sum(m["rows"] for m in manifests.values() if m["table"] == "detections_3d")
        assert one("select count(*) from detections") == n_3d
        assert con.sql("select distinct detector_key, method from fused").fetchall() == [
            (keys["mmlf"], "mmlf")]
        for name, ev_key in report_store["evaluations"].items():
            folder = store / "evaluations" / ev_key
            for view, file in (("eval_detections", "eval_detections"), ("eval_gt", "eval_gt")):
                n = pq.read_metadata(folder / f"{file}.parquet").num_rows
                got = one(f"select count(*) from {view} where evaluation_key = $k", k=ev_key)
                assert got == n, (name, view)
        with Registry(store).read() as reg:
            for view, table in (("runs", "runs"), ("metrics", "run_metrics"),
                                ("run_methods", "run_methods"), ("run_stages", "run_stages")):
                expected = reg.execute(f"select count(*) from {table}").fetchall()[0][0]
                assert one(f"select count(*) from {view}") == expected > 0
    finally:
        con.close()


def test_view_columns(report_store: dict[str, Any]) -> None:
    cols = _columns(report_store["store"])
    assert cols["detections"] == ["detector_key", "detector", "dataset", "split",
                                  *schema_of("detections_3d").names]
    assert cols["detections_2d"] == ["detector_key", "detector", "dataset", "split",
                                     *schema_of("detections_2d").names]
    assert cols["fused"] == [*cols["detections"][:4], "method", *schema_of("detections_3d").names]
    for view in ("samples", "sensors", "annotations"):
        assert cols[view] == ["dataset", *schema_of(view).names]
    assert cols["eval_detections"] == ["evaluation_key", *schema_of("eval_detections").names]
    assert cols["eval_gt"] == ["evaluation_key", *schema_of("eval_gt").names]
    assert cols["calibration_params"] == ["calibration_key", "method", "accepted", "param",
                                          "class_name", "value"]
    assert cols["metrics"] == ["run_id", "method", "preset", "metric", "class_name",
                               "group_name", "lca", "dist_th_m", "value"]


def test_fusion_provenance_view(report_store: dict[str, Any]) -> None:
    from lt3d.detections.cache import DetectionCache
    from lt3d.fusion.provenance import OUTCOMES, PROVENANCE

    store, key = report_store["store"], report_store["keys"]["mmlf"]
    cols = _columns(store)
    assert cols["fusion_provenance"] == ["detector_key", "method", "dataset", "split",
                                         "scene_token", *PROVENANCE.names]
    assert cols["detection_entries"][-2:] == ["score_domain", "import_format"]
    stored = DetectionCache(store).open_side(key, "provenance")
    assert stored is not None and stored.num_rows > 0
    con = connect(store)
    try:
        def one(sql: str, **params: Any) -> Any:
            return con.sql(sql, params=params or None).fetchall()
        got = dict(one("select outcome, count(*) from fusion_provenance where detector_key = $k"
                       " group by all", k=key))
        assert set(got) <= set(OUTCOMES) and sum(got.values()) == stored.num_rows
        assert got == {str(v["values"]): v["counts"] for v in
                       pa.compute.value_counts(stored.column("outcome")).to_pylist()}
        assert one("select distinct method from fusion_provenance") == [("mmlf",)]
        # every fused row has its provenance row (same key), none of them suppressed
        n_fused = one("select count(*) from fused where detector_key = $k", k=key)[0][0]
        joined = one("select count(*), count(*) filter (where p.outcome = 'suppressed')"
                     " from fused f join fusion_provenance p using (detector_key, sample_token,"
                     " detection_index) where f.detector_key = $k", k=key)[0]
        assert joined == (n_fused, 0) and n_fused > 0
        # the detections view does not read the provenance files
        rows = DetectionCache(store).get(key).rows
        assert one("select count(*) from detections where detector_key = $k", k=key) == [
            (rows,)]
        assert one("select count(distinct scene_token) from fusion_provenance") == [
            (len(DetectionCache(store).get(key).scenes),)]
        assert one("select score_domain from detection_entries where detector_key = $k",
                   k=key) == [("[0, 1]",)]
    finally:
        con.close()


def test_views_of_an_empty_store_have_the_same_columns(
    report_store: dict[str, Any], tmp_path: Path
) -> None:
    full = _columns(report_store["store"])
    empty = _columns(tmp_path / "nothing-here")
    assert empty == full
    con = connect(tmp_path / "nothing-here")
    try:
        for view in VIEWS:
            if view != "taxonomy":
                assert con.sql(f"select count(*) from {view}").fetchall()[0][0] == 0, view
        assert con.sql("select count(*) from taxonomy").fetchall()[0][0] > 0
    finally:
        con.close()
    assert not (tmp_path / "nothing-here").exists()  # connecting creates nothing


def test_paths_with_quotes_are_quoted(report_store: dict[str, Any], tmp_path: Path) -> None:
    src = Path(report_store["store"])
    odd = tmp_path / "o'brien's store"
    shutil.copytree(src / "datasets", odd / "datasets")
    shutil.copytree(src / "detections", odd / "detections")
    assert sql_literal("a'b") == "'a''b'"
    n = run_sql(odd, "select count(*) as n from detections").column("n")[0].as_py()
    assert n == run_sql(src, "select count(*) as n from detections").column("n")[0].as_py() > 0


def test_partial_and_hidden_folders_are_ignored(
    report_store: dict[str, Any], tmp_path: Path
) -> None:
    src = Path(report_store["store"])
    store = tmp_path / "store"
    shutil.copytree(src / "detections", store / "detections")
    key = report_store["keys"]["lidar"]
    before = run_sql(store, "select count(*) as n from detections").column("n")[0].as_py()
    shutil.copytree(store / "detections" / key, store / "detections" / f"{key}.partial")
    shutil.copytree(store / "detections" / key, store / "detections" / f".{key}.tmp")
    after = run_sql(store, "select count(*) as n from detections").column("n")[0].as_py()
    assert after == before


def test_taxonomy_view() -> None:
    tax = load_taxonomy("nuscenes-lt3d")
    got = _rows(run_sql(None, "select class_name, superclass, group_name from taxonomy"
                              " where taxonomy = $t order by class_order", {"t": tax.name}))
    assert [r["class_name"] for r in got] == list(tax.classes)
    for r in got:
        assert r["superclass"] == tax.parent(r["class_name"])
        assert r["group_name"] == tax.groups[r["class_name"]]
    assert {r["group_name"] for r in got} == {"Many", "Medium", "Few"}


def test_calibration_params_view(report_store: dict[str, Any]) -> None:
    doc = json.loads(Path(report_store["calibration_path"]).read_text())
    got = _rows(run_sql(report_store["store"], "select * from calibration_params"
                        " where calibration_key = $k", {"k": report_store["calibration_key"]}))
    expected = set()
    for param, value in doc["params"].items():
        if isinstance(value, dict):
            expected |= {(param, c, float(v)) for c, v in value.items()}
        else:
            expected.add((param, None, float(value)))
    assert {(r["param"], r["class_name"], r["value"]) for r in got} == expected
    assert len(got) == len(expected)
    assert any(r["class_name"] is None for r in got)  # the scalar w
    assert {r["method"] for r in got} == {doc["method"]}


# -- run_sql --------------------------------------------------------------------------------
def test_parameters_are_bound_not_formatted(report_store: dict[str, Any]) -> None:
    evil = "x'; drop view samples; --"
    out = run_sql(report_store["store"], "select $v as v, count(*) as n from samples"
                  " where sample_token = $v", {"v": evil})
    assert _rows(out) == [{"v": evil, "n": 0}]


@pytest.mark.parametrize(("query", "params", "message"), [
    ("select $x as v", {"x": 1, "y": 2}, "y"),
    ("select $x as v", {}, "x"),
    ("selec 1", None, "syntax"),
    ("select * from no_such_view", None, "no_such_view"),
    ("missing/report.sql", None, "missing/report.sql"),
])
def test_query_errors(report_store: dict[str, Any], query: str, params: dict[str, Any] | None,
                      message: str) -> None:
    with pytest.raises(QueryError, match=message):
        run_sql(report_store["store"], query, params)


def test_query_params_skip_comments_and_literals() -> None:
    sql = "select $a, '$b -- x', \"$c\" -- $d 'e\n, $f /* $g */ $h from t where x = $a"
    assert query_params(sql) == {"a", "f", "h"}
    assert query_params(_sql("ap_from_detections").read_text()) == {"evaluation_key", "dist_th_m"}


def test_parse_param() -> None:
    assert parse_param("dist_th_m=2") == ("dist_th_m", 2)
    assert parse_param("x=0.5") == ("x", 0.5)
    assert parse_param("x=1e-3") == ("x", 1e-3)
    assert parse_param("run_id=r2026-abc") == ("run_id", "r2026-abc")
    assert parse_param("m=lidar-only") == ("m", "lidar-only")
    assert parse_param("n=nan") == ("n", "nan")
    with pytest.raises(QueryError):
        parse_param("novalue")


# -- reports ------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["lidar", "mmlf", "lidar_nuscenes"])
def test_ap_from_detections_equals_python_metric(report_store: dict[str, Any], name: str) -> None:
    ev_key = report_store["evaluations"][name]
    summary = report_store["summaries"][ev_key]
    assert summary["cfg"]["min_recall"] == (0.1 if name == "lidar_nuscenes" else 0.0)
    worst = 0.0
    for d in EVAL_THRESHOLDS:
        got = {r["class_name"]: r for r in _rows(run_sql(
            report_store["store"], _sql("ap_from_detections"),
            {"evaluation_key": ev_key, "dist_th_m": d}))}
        assert set(got) <= set(summary["label_aps"])
        for cls, per_th in summary["label_aps"].items():
            expected = per_th[str(d)]
            sql_ap = got[cls]["ap"] if cls in got else 0.0  # absent: no GT, no predictions
            worst = max(worst, abs(sql_ap - expected))
        assert any(r["ap"] > 0 for r in got.values())
    assert worst <= TOL


def test_ap_from_detections_ties_and_exact_recall_hits(tmp_path: Path) -> None:
    """Equal scores (the devkit's tie order) and recalls k/npos that hit grid points exactly."""
    rng = np.random.default_rng(7)
    n, store = 600, tmp_path / "store"
    classes = np.array(["car", "bus", "adult", "debris"], dtype=object)
    cls = classes[rng.integers(0, 4, n)]
    score = np.round(rng.random(n), 1)  # many ties
    tp = {threshold_suffix(d): rng.random(n) < p for d, p in zip(EVAL_THRESHOLDS,
                                                                  (0.2, 0.4, 0.5, 0.7),
                                                                  strict=True)}
    npos = {"car": 100, "bus": 50, "adult": 20, "debris": 0}
    for d in EVAL_THRESHOLDS:  # at most npos TPs per class
        sfx = threshold_suffix(d)
        for c, k in npos.items():
            rows = np.nonzero((cls == c) & tp[sfx])[0]
            tp[sfx][rows[k:]] = False
    det: dict[str, Any] = {"row": np.arange(n), "sample_token": ["s"] * n,
                           "detection_index": np.arange(n, dtype=np.int32),
                           "class_name": cls.tolist(), "score": score,
                           "ego_dist_m": rng.random(n) * 40}
    for d in EVAL_THRESHOLDS:
        sfx = threshold_suffix(d)
        det[f"tp_{sfx}"] = tp[sfx]
        det[f"gt_token_{sfx}"] = pa.array([None] * n, pa.string())
        det[f"lca1_{sfx}"] = pa.array([None] * n, pa.string())
        det[f"lca2_{sfx}"] = pa.array([None] * n, pa.string())
    for k in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err"):
        det[k] = pa.array([None] * n, pa.float64())
    gt_cls = [c for c, k in npos.items() for _ in range(k)]
    m = len(gt_cls)
    gt: dict[str, Any] = {"annotation_token": [f"a{i}" for i in range(m)],
                          "sample_token": ["s"] * m, "class_name": gt_cls,
                          "ego_dist_m": np.zeros(m),
                          "visibility_level": ["v80-100"] * m, "num_pts": np.ones(m, np.int64)}
    for d in EVAL_THRESHOLDS:
        gt[f"matched_{threshold_suffix(d)}"] = np.zeros(m, bool)
        gt[f"pred_row_{threshold_suffix(d)}"] = pa.array([None] * m, pa.int64())
    for preset, (min_recall, min_precision) in (("nuscenes", (0.1, 0.1)), ("lt3d", (0.0, 0.0))):
        folder = store / "evaluations" / f"synthetic-{preset}"
        folder.mkdir(parents=True)
        write_table(pa.table(det), folder / "eval_detections.parquet", "eval_detections")
        write_table(pa.table(gt), folder / "eval_gt.parquet", "eval_gt")
        (folder / "metrics_summary.json").write_text(json.dumps({
            "cfg": {"min_recall": min_recall, "min_precision": min_precision, "dist_th_tp": 2.0},
            "preset": {"name": preset}}))
        for d in EVAL_THRESHOLDS:
            got = {r["class_name"]: r for r in _rows(run_sql(
                store, _sql("ap_from_detections"),
                {"evaluation_key": f"synthetic-{preset}", "dist_th_m": d}))}
            assert set(got) == set(npos)
            for c, k in npos.items():
                mask = cls == c
                expected = _python_ap(tp[threshold_suffix(d)][mask], score[mask], k,
                                      min_recall, min_precision)
                assert got[c]["num_gt"] == k
                assert got[c]["num_pred"] == int(mask.sum())
                assert got[c]["num_tp"] == int(tp[threshold_suffix(d)][mask].sum())
                assert abs(got[c]["ap"] - expected) <= TOL, (preset, d, c)
            assert got["debris"]["ap"] == 0.0  # predictions but no GT
    with pytest.raises(QueryError, match="dist_th_m"):
        run_sql(store, _sql("ap_from_detections"),
                {"evaluation_key": "synthetic-lt3d", "dist_th_m": 3})


def test_ap_per_class(report_store: dict[str, Any]) -> None:
    run_id, store = report_store["run_id"], Path(report_store["store"])
    tax = load_taxonomy("nuscenes-lt3d")
    for method, ev_key in report_store["methods"].items():
        summary = report_store["summaries"][ev_key]
        got = _rows(run_sql(store, _sql("ap_per_class"),
                            {"run_id": run_id, "method": method, "preset": "lt3d"}))
        assert len(got) == 3 * len(tax.classes)
        gt = pq.read_table(store / "evaluations" / ev_key / "eval_gt.parquet")
        counts: dict[str, int] = {}
        for c in gt.column("class_name").to_pylist():
            counts[c] = counts.get(c, 0) + 1
        for r in got:
            level = summary["hierarchy"][f"LCA{r['lca']}"]
            c = r["class_name"]
            assert r["ap_mean"] == pytest.approx(level["mean_dist_aps"][c], abs=TOL)
            for d in EVAL_THRESHOLDS:
                assert r[f"ap_{threshold_suffix(d)}"] == pytest.approx(
                    level["label_aps"][c][str(d)], abs=TOL)
            assert r["num_gt"] == counts.get(c, 0)
            assert r["group_name"] == tax.groups[c] and r["superclass"] == tax.parent(c)
        assert [r["class_name"] for r in got if r["lca"] == 0] == list(tax.classes)


def test_group_means(report_store: dict[str, Any]) -> None:
    tax = load_taxonomy("nuscenes-lt3d")
    got = _rows(run_sql(report_store["store"], _sql("group_means"),
                        {"run_id": report_store["run_id"], "preset": "lt3d"}))
    assert {r["method"] for r in got} == set(report_store["methods"])
    assert len(got) == 2 * 4 * 3
    for r in got:
        summary = report_store["summaries"][report_store["methods"][r["method"]]]
        g, lca = r["group_name"], r["lca"]
        assert r["map"] == pytest.approx(summary["groups"][g][f"LCA{lca}"], abs=TOL)
        members = tax.classes if g == "All" else tax.classes_in_group(g)
        assert r["num_classes"] == len(members)
        per_class = summary["hierarchy"][f"LCA{lca}"]["mean_dist_aps"]
        assert r["map"] == pytest.approx(float(np.mean([per_class[c] for c in members])),
                                         abs=TOL)


def _python_ap_by_distance(store: Path, ev_key: str, lo: float, hi: float, cls: str,
                           summary: dict[str, Any]) -> tuple[int, float]:
    det = pq.read_table(store / "evaluations" / ev_key / "eval_detections.parquet").to_pydict()
    gt = pq.read_table(store / "evaluations" / ev_key / "eval_gt.parquet").to_pydict()
    gt_dist = dict(zip(gt["annotation_token"], gt["ego_dist_m"], strict=True))
    npos = sum(1 for c, e in zip(gt["class_name"], gt["ego_dist_m"], strict=True)
               if c == cls and lo <= e < hi)
    rows = [i for i, (c, e) in enumerate(zip(det["class_name"], det["ego_dist_m"], strict=True))
            if c == cls and lo <= e < hi]
    score = np.array([det["score"][i] for i in rows], dtype=float)
    aps = []
    for d in EVAL_THRESHOLDS:
        sfx = threshold_suffix(d)
        is_tp = np.array([bool(det[f"tp_{sfx}"][i]) and lo <= gt_dist[det[f"gt_token_{sfx}"][i]]
                          < hi for i in rows], dtype=bool)
        aps.append(_python_ap(is_tp, score, npos, summary["cfg"]["min_recall"],
                              summary["cfg"]["min_precision"]))
    return npos, float(np.mean(aps))


def test_ap_by_distance(report_store: dict[str, Any]) -> None:
    store, run_id = Path(report_store["store"]), report_store["run_id"]
    ev_key = report_store["methods"]["mmlf"]
    summary = report_store["summaries"][ev_key]
    got = _rows(run_sql(store, _sql("ap_by_distance"),
                        {"run_id": run_id, "method": "mmlf", "preset": "lt3d"}))
    ranges = summary["cfg"]["class_range"]
    for r in got:  # 10 m bins within the class's range (the last ends at it), and 0-inf
        rng = ranges[r["class_name"]]
        assert (r["bin_hi_m"] == math.inf and r["bin_lo_m"] == 0.0) or (
            r["bin_lo_m"] % 10 == 0 and r["bin_lo_m"] < rng
            and r["bin_hi_m"] == min(r["bin_lo_m"] + 10, rng)), r
    bins = {(r["bin_lo_m"], r["bin_hi_m"]) for r in got}
    assert {(30.0, 40.0), (40.0, 50.0)} <= bins  # beyond the old 30 m limit
    python = {(r["bin_lo_m"], r["bin_hi_m"], r["class_name"]): r["num_gt"] for r in
              pq.read_table(store / "evaluations" / ev_key / "breakdown_distance.parquet"
                            ).to_pylist() if r["num_gt"] > 0}
    assert python.items() <= {(r["bin_lo_m"], r["bin_hi_m"], r["class_name"]): r["num_gt"]
                              for r in got}.items()  # the same bins as the Python breakdown
    worst = 0.0
    for r in got:
        if r["bin_hi_m"] == math.inf:  # every box: the evaluation's own per-class mean AP
            worst = max(worst, abs(r["ap"] - summary["mean_dist_aps"][r["class_name"]]))
        npos, expected = _python_ap_by_distance(store, ev_key, r["bin_lo_m"], r["bin_hi_m"],
                                                r["class_name"], summary)
        assert r["num_gt"] == npos
        worst = max(worst, abs(r["ap"] - expected))
    assert worst <= TOL
    everything = {r["class_name"] for r in got if r["bin_hi_m"] == math.inf}
    assert {c for c, v in summary["mean_dist_aps"].items() if v > 0} <= everything


def test_recall_by_visibility_equals_python_breakdown(report_store: dict[str, Any]) -> None:
    store, run_id = Path(report_store["store"]), report_store["run_id"]
    for method, ev_key in report_store["methods"].items():
        got = {(r["visibility_level"], r["class_name"]): r for r in _rows(run_sql(
            store, _sql("recall_by_visibility"),
            {"run_id": run_id, "method": method, "preset": "lt3d"}))}
        python = pq.read_table(store / "evaluations" / ev_key / "breakdown_visibility.parquet")
        expected = {(r["visibility_level"], r["class_name"]): r for r in python.to_pylist()}
        assert set(got) == set(expected)
        for k, e in expected.items():
            assert got[k]["num_gt"] == e["num_gt"] and got[k]["num_matched"] == e["num_matched"]
            if math.isnan(e["recall"]):
                assert got[k]["recall"] is None
            else:
                assert abs(got[k]["recall"] - e["recall"]) <= TOL
        assert sum(e["num_gt"] for k, e in expected.items() if k[1] == "(all)") > 0


def test_confusion_superclass(report_store: dict[str, Any]) -> None:
    store, run_id = Path(report_store["store"]), report_store["run_id"]
    ev_key = report_store["methods"]["lidar-only"]
    got = _rows(run_sql(store, _sql("confusion_superclass"),
                        {"run_id": run_id, "method": "lidar-only", "preset": "lt3d"}))
    python = pq.read_table(store / "evaluations" / ev_key / "breakdown_confusion.parquet")
    key = ("superclass", "gt_class", "pred_class", "count")
    assert sorted(tuple(r[k] for k in key) for r in got) == sorted(
        tuple(r[k] for k in key) for r in python.to_pylist())
    assert all(r["is_correct"] == (r["gt_class"] == r["pred_class"]) for r in got)
    assert sum(r["count"] for r in got if r["is_correct"]) > 0


def test_fusion_gain(report_store: dict[str, Any]) -> None:
    got = _rows(run_sql(report_store["store"], _sql("fusion_gain"),
                        {"run_id": report_store["run_id"], "preset": "lt3d"}))
    s_lidar = report_store["summaries"][report_store["methods"]["lidar-only"]]
    s_mmlf = report_store["summaries"][report_store["methods"]["mmlf"]]
    assert {r["method"] for r in got} == {"mmlf"}
    assert len(got) == 3 * 18
    for r in got:
        level = f"LCA{r['lca']}"
        a = s_lidar["hierarchy"][level]["mean_dist_aps"][r["class_name"]]
        b = s_mmlf["hierarchy"][level]["mean_dist_aps"][r["class_name"]]
        assert abs(r["gain"] - (b - a)) <= TOL and abs(r["ap_lidar"] - a) <= TOL
    assert any(r["gain"] != 0 for r in got)


def test_calibration_params_report(report_store: dict[str, Any]) -> None:
    got = _rows(run_sql(report_store["store"], _sql("calibration_params"),
                        {"run_id": report_store["run_id"]}))
    doc = json.loads(Path(report_store["calibration_path"]).read_text())
    assert {r["method"] for r in got} == {"mmlf"}  # lidar-only has no calibration
    assert {r["calibration_key"] for r in got} == {report_store["calibration_key"]}
    for r in got:
        v = doc["params"][r["param"]]
        assert r["value"] == (float(v[r["class_name"]]) if r["class_name"] else float(v))
    assert not _rows(run_sql(report_store["store"], _sql("calibration_params"),
                             {"run_id": report_store["run_b"]}))


def test_run_compare(report_store: dict[str, Any]) -> None:
    got = _rows(run_sql(report_store["store"], _sql("run_compare"),
                        {"run_a": report_store["run_id"], "run_b": report_store["run_b"]}))
    s_a = report_store["summaries"][report_store["evaluations"]["lidar"]]
    s_b = report_store["summaries"][report_store["evaluations"]["lidar_b"]]
    both = [r for r in got if r["method"] == "lidar-only" and r["preset"] == "lt3d"]
    assert len(both) == 3 * 18
    for r in both:
        level = f"LCA{r['lca']}"
        a = s_a["hierarchy"][level]["mean_dist_aps"][r["class_name"]]
        b = s_b["hierarchy"][level]["mean_dist_aps"][r["class_name"]]
        assert abs(r["delta"] - (b - a)) <= TOL
    assert any(r["delta"] != 0 for r in both)
    only_a = [r for r in got if r["method"] == "mmlf"]
    assert only_a and all(r["ap_b"] is None and r["delta"] is None for r in only_a)
    same = _rows(run_sql(report_store["store"], _sql("run_compare"),
                         {"run_a": report_store["run_id"], "run_b": report_store["run_id"]}))
    assert same and all(r["delta"] == 0 for r in same)


def test_every_report_has_a_header_and_reads_views_only() -> None:
    files = sorted(REPORTS.glob("*.sql"))
    assert {p.stem for p in files} >= {
        "ap_per_class", "group_means", "ap_by_distance", "recall_by_visibility",
        "confusion_superclass", "fusion_gain", "calibration_params", "run_compare",
        "ap_from_detections"}
    for p in files:
        text = p.read_text()
        assert text.startswith(f"-- {p.stem}:"), p
        assert "Parameters:" in text, p
        assert "read_parquet" not in text and "'/" not in text, p
        code = "\n".join(line.split("--")[0] for line in text.splitlines())
        code = re.sub(r"'[^']*'", "''", code)  # data values (class, group names) aside
        assert code == code.lower(), p


# -- CLI ----------------------------------------------------------------------------------------
def test_cli_sql_prints_a_table(report_store: dict[str, Any]) -> None:
    res = runner.invoke(main_app, ["sql", "select detector_key, count(*) as n from detections"
                                   " group by all order by 1", "--store",
                                   str(report_store["store"])])
    assert res.exit_code == 0, res.output
    assert report_store["keys"]["lidar"] in res.output and "detector_key" in res.output


def test_cli_sql_file_params_and_out(report_store: dict[str, Any], tmp_path: Path) -> None:
    store = str(report_store["store"])
    ev_key = report_store["evaluations"]["lidar"]
    expected = run_sql(store, _sql("ap_from_detections"),
                       {"evaluation_key": ev_key, "dist_th_m": 2})
    args = ["sql", "--file", str(_sql("ap_from_detections")), "--param",
            f"evaluation_key={ev_key}", "--param", "dist_th_m=2", "--store", store]
    res = runner.invoke(main_app, args)
    assert res.exit_code == 0, res.output
    assert "class_name" in res.output and "adult" in res.output
    for suffix in ("csv", "parquet"):
        out = tmp_path / "res" / f"ap.{suffix}"
        res = runner.invoke(main_app, [*args, "--out", str(out)])
        assert res.exit_code == 0, res.output
        back = pacsv.read_csv(out) if suffix == "csv" else pq.read_table(out)
        assert back.column("class_name").to_pylist() == expected.column("class_name").to_pylist()
        assert np.allclose(back.column("ap").to_numpy(), expected.column("ap").to_numpy(),
                           atol=1e-15)
    assert sorted(p.name for p in (tmp_path / "res").iterdir()) == ["ap.csv", "ap.parquet"]


@pytest.mark.parametrize(("args", "message"), [
    (["sql", "selec 1"], "syntax"),
    (["sql", "select $x as v", "--param", "y=1"], "x"),
    (["sql", "select 1 as v", "--param", "y=1"], "y"),
    (["sql", "--file", "sql/reports/no_such_report.sql"], "no_such_report.sql"),
    (["sql"], "QUERY"),
    (["sql", "select 1 as v", "--out", "result.txt"], ".csv or .parquet"),
])
def test_cli_sql_errors_exit_2(report_store: dict[str, Any], args: list[str],
                               message: str) -> None:
    res = runner.invoke(main_app, [*args, "--store", str(report_store["store"])])
    assert res.exit_code == 2, res.output
    assert "error:" in res.stderr and message in res.stderr
