"""Issue 5's expected behaviour on the synthetic world (properties of the simulated profiles)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from lt3d.cli import app
from lt3d.detectors.run import run_detector
from lt3d.fusion.run import run_fuse
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.metrics.run import run_evaluate
from lt3d.synth import generate


@pytest.fixture(scope="module")
def demo_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("fusion_world")
    summary = generate(tmp / "world")  # the default demo size
    ingest_nuscenes(tmp / "world", summary["version"], tmp / "store", name="synth")
    return tmp / "store"


def _groups(key: str, store: Path) -> dict[str, float]:
    s = run_evaluate(key, "synth", "mini_val", "lt3d", None, store).summary
    return {g: v["LCA0"] for g, v in s["groups"].items()}


def test_mmlf_and_mmf_beat_lidar_only(demo_store: Path) -> None:
    lidar = run_detector("sim-lidar", "synth", "mini_val", demo_store)
    cam2d = run_detector("sim-camera-2d", "synth", "mini_val", demo_store)
    cam3d = run_detector("sim-camera-3d", "synth", "mini_val", demo_store)
    base = _groups(lidar.key, demo_store)
    mmlf = _groups(run_fuse("mmlf", "synth", "mini_val", lidar.key, cam2d.key, demo_store).key,
                   demo_store)
    mmf = _groups(run_fuse("mmf", "synth", "mini_val", lidar.key, cam3d.key, demo_store).key,
                  demo_store)
    for g in ("All", "Medium", "Few"):
        assert mmlf[g] > base[g], (g, mmlf[g], base[g])
    assert mmf["Few"] > base["Few"]
    # The stage is cached: the same inputs fuse nothing twice.
    again = run_fuse("mmlf", "synth", "mini_val", lidar.key, cam2d.key, demo_store)
    assert again.status == "cached"
    r = CliRunner().invoke(app, ["fuse", "mmlf-reference", "--dataset", "synth", "--split",
                                 "mini_val", "--lidar", lidar.key, "--camera", cam2d.key,
                                 "--store", str(demo_store)])
    assert r.exit_code == 0 and "fused-mmlf-reference: computed" in r.output
