"""The run registry: flattening, listing, comparing (and the `lt3d runs` exit codes)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from lt3d.cli import app
from lt3d.errors import UnknownName
from lt3d.pipeline.registry import Registry, StageRecord, compare_runs, flatten_summary


def _summary(car: float, ped: float, nds: float) -> dict[str, Any]:
    per = {"car": {"0.5": car - 0.1, "1.0": car, "2.0": car, "4.0": car + 0.1},
           "pedestrian": {"0.5": ped, "1.0": ped, "2.0": ped, "4.0": ped}}
    mean = {c: sum(v.values()) / 4 for c, v in per.items()}
    return {"label_aps": per, "mean_dist_aps": mean, "mean_ap": sum(mean.values()) / 2,
            "label_tp_errors": {"car": {"trans_err": 0.2, "attr_err": float("nan")}},
            "tp_errors": {"trans_err": 0.2}, "tp_scores": {"trans_err": 0.8},
            "nd_score": nds}


def _record(store: Path, run_id: str, car: float, ped: float = 0.5) -> None:
    reg = Registry(store)
    reg.start_run(run_id, "unit", "0123456789abcdef", "{}")
    reg.add_stage(run_id, StageRecord("detect", "detect:lidar:val", "k", "computed", "new",
                                      1.5, {"detector": "x"}))
    reg.add_evaluation(run_id, "mmlf", "nuscenes", "det-key", "eval-key", _summary(car, ped, 0.6))
    reg.finish_run(run_id, "completed", dataset="d", detector_keys={"lidar": "k"})


def test_flatten_summary_rows() -> None:
    rows = flatten_summary(_summary(0.5, 0.4, 0.6))
    by = {(r[0], r[1], r[3], r[4]): r[5] for r in rows}
    assert by[("ap", "car", 0, 0.5)] == pytest.approx(0.4)
    assert by[("ap_mean", "pedestrian", 0, None)] == pytest.approx(0.4)
    assert by[("map", None, 0, None)] == pytest.approx((0.5 + 0.4) / 2)
    assert by[("nds", None, None, None)] == 0.6
    assert math.isnan(by[("attr_err", "car", 0, None)])  # NaN kept, not dropped
    assert len([r for r in rows if r[0] == "ap"]) == 8


def test_runs_resolve_and_show(tmp_path: Path) -> None:
    _record(tmp_path, "r20260101T000000-aaaaaa", 0.5)
    _record(tmp_path, "r20260102T000000-bbbbbb", 0.5)
    reg = Registry(tmp_path)
    assert reg.resolve("latest") == "r20260102T000000-bbbbbb"
    assert reg.resolve("latest~1") == "r20260101T000000-aaaaaa"
    assert reg.resolve("r20260101") == "r20260101T000000-aaaaaa"
    with pytest.raises(UnknownName):
        reg.resolve("r2026")  # two runs match
    with pytest.raises(UnknownName):
        reg.resolve("nope")
    info = reg.run("latest")
    assert info["status"] == "completed" and info["stages"][0]["reason"] == "new"
    assert [m["method"] for m in info["methods"]] == ["mmlf"]
    out = CliRunner().invoke(app, ["runs", "ls", "--store", str(tmp_path)])
    assert out.exit_code == 0 and "r20260102T000000-bbbbbb" in out.output


def test_compare_flags_regressions_and_exits_1(tmp_path: Path) -> None:
    _record(tmp_path, "r20260101T000000-aaaaaa", car=0.60)
    _record(tmp_path, "r20260102T000000-bbbbbb", car=0.55, ped=0.505)  # car -0.05, ped +0.005
    rows = compare_runs(Registry(tmp_path), "latest~1", "latest", threshold=0.01).to_pylist()
    reg = {(r["metric"], r["class_name"]) for r in rows if r["regression"]}
    assert ("ap_mean", "car") in reg and ("map", None) in reg
    assert ("ap_mean", "pedestrian") not in reg
    car = next(r for r in rows if r["metric"] == "ap_mean" and r["class_name"] == "car")
    assert car["delta"] == pytest.approx(-0.05)
    out = CliRunner().invoke(app, ["runs", "compare", "latest~1", "latest", "--store",
                                   str(tmp_path)])
    assert out.exit_code == 1, out.output
    assert "REGRESSION" in out.output
    # a looser threshold: no regression, exit 0
    out = CliRunner().invoke(app, ["runs", "compare", "latest~1", "latest", "--store",
                                   str(tmp_path), "--threshold", "0.1"])
    assert out.exit_code == 0, out.output
    out = CliRunner().invoke(app, ["runs", "compare", "latest", "nope", "--store", str(tmp_path)])
    assert out.exit_code == 2


WRITER = """
import sys
from lt3d.pipeline.registry import Registry, StageRecord
reg = Registry(sys.argv[1])
run = sys.argv[2]
reg.start_run(run, "unit", "0123456789abcdef", "{}")
for i in range(25):
    reg.add_stage(run, StageRecord("detect", f"detect:{i}", "k", "computed", "new", 0.1, {}))
reg.finish_run(run, "completed")
"""

HOLDER = """
import sys, time, duckdb
con = duckdb.connect(sys.argv[1])  # a user's DuckDB shell holding the file read-write
con.execute("select count(*) from runs").fetchall()
print("holding", flush=True)
time.sleep(float(sys.argv[2]))
con.close()
"""


def test_concurrent_writers_queue_and_none_is_lost(tmp_path: Path) -> None:
    import subprocess
    import sys

    Registry(tmp_path).start_run("r0", "unit", "0123456789abcdef", "{}")  # create the file
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path / "registry.duckdb"),
                               "1.5"], stdout=subprocess.PIPE, text=True)
    assert holder.stdout is not None and holder.stdout.readline().strip() == "holding"
    writers = [subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path), f"r{i}"],
                                stderr=subprocess.PIPE, text=True) for i in range(1, 5)]
    for w in writers:
        _, err = w.communicate(timeout=300)
        assert w.returncode == 0, err
    assert holder.wait(timeout=60) == 0
    holder.stdout.close()
    runs = {r["run_id"]: r for r in Registry(tmp_path).runs().to_pylist()}
    assert set(runs) == {"r0", "r1", "r2", "r3", "r4"}
    for i in range(1, 5):
        info = Registry(tmp_path).run(f"r{i}")
        assert info["status"] == "completed"
        assert [s["seq"] for s in info["stages"]] == list(range(1, 26))
