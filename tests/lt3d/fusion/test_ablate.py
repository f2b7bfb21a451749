"""The fusion ablation table (issue 5 item 3) on a small synthetic world."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from lt3d.detectors.run import run_detector
from lt3d.errors import InputError
from lt3d.fusion import cli as fusion_cli
from lt3d.fusion.ablate import (
    GRID_CELLS,
    ROW_NAMES,
    ablate,
    format_grid,
    format_table,
    matching_grid,
)
from lt3d.fusion.calibrate import calibrate
from lt3d.fusion.run import run_fuse
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.metrics.run import run_evaluate
from lt3d.synth import generate

SPLIT = "mini_val"
GRID = {"tau_2d": [0.5, 1.0, 2.0], "prior": [0.05, 0.1, 0.2], "w": [0.3, 0.4]}


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    tmp = tmp_path_factory.mktemp("ablate_world")
    summary = generate(tmp / "world", scenes=10, samples_per_scene=4, seed=5)
    store = tmp / "store"
    ingest_nuscenes(tmp / "world", summary["version"], store, name="synth")
    keys = {
        name: run_detector(f"sim-{name}", "synth", SPLIT, store).key
        for name in ("lidar", "camera-2d", "camera-3d")
    }
    return {"store": str(store), **keys}


def test_ablation_rows(world: dict[str, str]) -> None:
    store = world["store"]
    rows = ablate("synth", SPLIT, world["lidar"], world["camera-2d"], world["camera-3d"], store,
                  grid=GRID)
    assert [r.name for r in rows] == list(ROW_NAMES)
    for r in rows:
        assert all(math.isfinite(x) and 0 <= x <= 1 for x in r.numbers()), r
    by = {r.name: r for r in rows}
    # Each row is what the stage-by-stage pipeline gives.
    s = run_evaluate(world["lidar"], "synth", SPLIT, "lt3d", None, store).summary
    assert by["LiDAR only"].all == pytest.approx(s["groups"]["All"]["LCA0"], abs=1e-12)
    assert by["LiDAR only"].nds == pytest.approx(s["nd_score"], abs=1e-12)
    assert by["LiDAR only"].map_h_lca2 == pytest.approx(s["groups"]["All"]["LCA2"], abs=1e-12)
    mmf = run_fuse("mmf", "synth", SPLIT, world["lidar"], world["camera-3d"], store)
    s = run_evaluate(mmf.key, "synth", SPLIT, "lt3d", None, store).summary
    assert by["+ MMF"].few == pytest.approx(s["groups"]["Few"]["LCA0"], abs=1e-12)
    cal = calibrate("mmlf", "synth", SPLIT, world["lidar"], world["camera-2d"], store, grid=GRID)
    assert cal.status == "cached"  # ablate calibrated with the same inputs
    assert by["+ MMLF"].all == pytest.approx(cal.before["All"], abs=1e-12)
    assert by["+ probabilistic fusion"].all == pytest.approx(cal.after["All"], abs=1e-12)
    assert by["+ probabilistic fusion"].all >= by["+ MMLF"].all
    assert "prior" not in by["+ calibration"].params
    assert by["+ probabilistic fusion"].params == cal.params
    table = format_table(rows)
    assert table.count("\n") == len(rows) + 1 and "+ probabilistic fusion" in table


def test_cli_ablate(world: dict[str, str], tmp_path: Path) -> None:
    root = typer.Typer()
    root.command("calibrate")(fusion_cli.calibrate)
    root.command("ablate")(fusion_cli.ablate)
    out = tmp_path / "ablation.json"
    grid = tmp_path / "grid.toml"
    grid.write_text("tau_2d = [0.5, 1.0]\nprior = [0.1]\nw = [0.4]\n")
    r = CliRunner().invoke(root, ["ablate", "--dataset", "synth", "--split", SPLIT, "--lidar",
                                  world["lidar"], "--camera-2d", world["camera-2d"],
                                  "--camera-3d", world["camera-3d"], "--store", world["store"],
                                  "--grid", str(grid), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "LiDAR only" in r.output and "+ probabilistic fusion" in r.output
    assert r.output.index("+ probabilistic fusion") < r.output.index("3D centre distance")
    rows = json.loads(out.read_text())
    assert [row["name"] for row in rows] == list(ROW_NAMES)
    r = CliRunner().invoke(root, ["ablate", "--dataset", "synth", "--split", SPLIT, "--lidar",
                                  world["lidar"], "--camera-2d", world["camera-2d"],
                                  "--camera-3d", world["camera-2d"], "--store", world["store"]])
    assert r.exit_code == 2


def test_matching_grid(world: dict[str, str]) -> None:
    store = world["store"]
    rows = matching_grid("synth", SPLIT, world["lidar"], world["camera-2d"], world["camera-3d"],
                         store)
    assert [(r.detector, r.matching, r.method) for r in rows] == list(GRID_CELLS)
    for r in rows:
        assert all(math.isfinite(x) and 0 <= x <= 1 for x in r.numbers()), r
    # The 2D-detector cells are what the stage-by-stage pipeline gives.
    for cell, method in ((rows[0], "mmlf"), (rows[1], "mmlf-3d")):
        e = run_fuse(method, "synth", SPLIT, world["lidar"], world["camera-2d"], store)
        g = run_evaluate(e.key, "synth", SPLIT, "lt3d", None, store).summary["groups"]
        assert cell.all == pytest.approx(g["All"]["LCA0"], abs=1e-12)
        assert cell.few == pytest.approx(g["Few"]["LCA0"], abs=1e-12)
    table = format_grid(rows)
    assert table.count("\n") == len(rows) + 1 and "3D centre distance" in table
    with pytest.raises(InputError, match="camera 3D"):
        matching_grid("synth", SPLIT, world["lidar"], world["camera-2d"], world["camera-2d"],
                      store)
