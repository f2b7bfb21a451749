"""Bad AV2 input to ``lt3d evaluate --preset av2``: exit 2, a message naming the file, the row and
the field, no traceback, nothing written.

Each case runs the real command line in a subprocess (``python -m lt3d evaluate ...``) on a
small box file made here from a valid one; the ROI cases use the fixture logs'
maps and poses (tests/fixtures/av2/val).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest

FIXTURES = Path(__file__).resolve().parents[2] / "fixtures" / "av2" / "val"
LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
TS = 315966253660357000  # the log's first annotated sweep
GEOM = ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz")


def _boxes(kind: str, n: int = 3) -> pa.Table:
    cols: dict[str, pa.Array] = {}
    vals = {"tx_m": 10.0, "ty_m": 0.0, "tz_m": 0.0, "length_m": 4.0, "width_m": 2.0,
            "height_m": 1.5, "qw": 1.0, "qx": 0.0, "qy": 0.0, "qz": 0.0}
    for c in GEOM:
        v = np.full(n, vals[c])
        if c == "ty_m":
            v = np.arange(n) * 4.0
        cols[c] = pa.array(v, pa.float64())
    if kind == "dts":
        cols["score"] = pa.array(np.linspace(0.9, 0.5, n), pa.float64())
    else:
        cols["num_interior_pts"] = pa.array([5] * n, pa.int64())
    cols["log_id"] = pa.array([LOG] * n, pa.string())
    cols["timestamp_ns"] = pa.array([TS] * n, pa.int64())
    cols["category"] = pa.array(["REGULAR_VEHICLE"] * n, pa.string())
    return pa.table(cols)


def _set(table: pa.Table, name: str, array: pa.Array) -> pa.Table:
    return table.set_column(table.schema.get_field_index(name), name, array)


def _run(tmp: Path, dts: pa.Table, gts: pa.Table, *extra: str) -> subprocess.CompletedProcess[str]:
    feather.write_feather(dts, tmp / "dts.feather")
    feather.write_feather(gts, tmp / "gts.feather")
    env = {**os.environ, "LT3D_LOG_LEVEL": "WARNING", "COLUMNS": "200"}
    return subprocess.run(
        [sys.executable, "-m", "lt3d", "evaluate", str(tmp / "dts.feather"), "--preset", "av2",
         "--gt", str(tmp / "gts.feather"), "--out", str(tmp / "out"), *extra],
        capture_output=True, text=True, env=env, check=False, timeout=120)


def _no_roi() -> tuple[str, ...]:
    return ("--no-roi",)


def _roi() -> tuple[str, ...]:
    return ("--av2-root", str(FIXTURES))


CASES: dict[str, tuple[Callable[[], tuple[pa.Table, pa.Table]], Callable[[], tuple[str, ...]],
                       tuple[str, ...]]] = {
    "missing column": (lambda: (_boxes("dts").drop_columns(["score"]), _boxes("gts")), _no_roi,
                       ("dts.feather", "'score'", "missing")),
    "wrong dtype": (lambda: (_set(_boxes("dts"), "score", pa.array(["a", "b", "c"])),
                             _boxes("gts")), _no_roi,
                    ("dts.feather", "'score'", "floating-point")),
    "NaN": (lambda: (_set(_boxes("dts"), "tx_m", pa.array([1.0, float("nan"), 2.0])),
                     _boxes("gts")), _no_roi,
            ("dts.feather", "row 1", "'tx_m'", "finite")),
    "unknown category": (lambda: (_set(_boxes("dts"), "category",
                                       pa.array(["REGULAR_VEHICLE", "CAR", "BUS"])),
                                  _boxes("gts")), _no_roi,
                         ("dts.feather", "row 1", "'category'", "'CAR'")),
    "zero quaternion": (lambda: (_set(_boxes("dts"), "qw", pa.array([1.0, 1.0, 0.0])),
                                 _boxes("gts")), _no_roi,
                        ("dts.feather", "row 2", "'qw'", "norm")),
    "gt missing points": (lambda: (_boxes("dts"), _boxes("gts").drop_columns(
                              ["num_interior_pts"])), _no_roi,
                          ("gts.feather", "'num_interior_pts'", "missing")),
    "gt float points": (lambda: (_boxes("dts"), _set(_boxes("gts"), "num_interior_pts",
                                                     pa.array([1.5, 2.0, 3.0]))), _no_roi,
                        ("gts.feather", "'num_interior_pts'", "integer")),
    "unknown log, ROI on": (lambda: (_set(_boxes("dts"), "log_id",
                                          pa.array([LOG, "ffff", LOG])), _boxes("gts")), _roi,
                            ("dts.feather", "row 1", "'log_id'", "'ffff'", "KeyError")),
    "ROI on without --av2-root": (lambda: (_boxes("dts"), _boxes("gts")), tuple,
                                  ("--av2-root", "--no-roi")),
}


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_exits_2(tmp_path: Path, name: str) -> None:
    """Exit 2, the message names file / row / field, no traceback, no output folder."""
    make, flags, words = CASES[name]
    dts, gts = make()
    proc = _run(tmp_path, dts, gts, *flags())
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    msg = " ".join(proc.stderr.split())
    for w in words:
        assert w in msg, (w, msg)
    assert not (tmp_path / "out").exists()


def test_log_without_map_when_roi_is_on(tmp_path: Path) -> None:
    """A log folder without map/: the error names the log and the folder."""
    root = tmp_path / "val"
    (root / LOG).mkdir(parents=True)
    shutil.copy(FIXTURES / LOG / "city_SE3_egovehicle.feather", root / LOG)
    proc = _run(tmp_path, _boxes("dts"), _boxes("gts"), "--av2-root", str(root))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    msg = " ".join(proc.stderr.split())
    assert str(root / LOG / "map") in msg and LOG in msg and "map folder" in msg, msg
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()


def test_valid_input_evaluates(tmp_path: Path) -> None:
    """The same files, valid: exit 0, the rounded table printed, the summary written."""
    import json

    proc = _run(tmp_path, _boxes("dts"), _boxes("gts"), *_roi())
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "AVERAGE_METRICS" in proc.stdout
    s = json.loads((tmp_path / "out" / "metrics_summary.json").read_text())
    assert s["categories"]["REGULAR_VEHICLE"]["AP"] == 1.0  # 3 exact detections of 3 GT
    assert s["rounded"]["average"]["AP"] == round(1.0 / 26, 3)
