from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lt3d.cli import app
from lt3d.detectors.run import run_detector
from lt3d.fusion.noise import noise_study, perturb_extrinsics
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.store import Store
from lt3d.synth import generate


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, str]:
    tmp = tmp_path_factory.mktemp("noise")
    s = generate(tmp / "w", scenes=10, samples_per_scene=3, seed=5)
    ingest_nuscenes(tmp / "w", s["version"], tmp / "st", name="w")
    lidar = run_detector("sim-lidar", "w", "mini_val", tmp / "st").key
    cam = run_detector("sim-camera-2d", "w", "mini_val", tmp / "st").key
    return tmp / "st", lidar, cam


def test_perturbation_is_per_calibration_and_reproducible(world: tuple[Path, str, str]) -> None:
    store, _, _ = world
    sensors = Store(store).open_dataset("w").read("sensors")
    assert perturb_extrinsics(sensors, 0.0, 0.0, 0) is sensors
    a = perturb_extrinsics(sensors, 0.02, 2.0, 7)
    assert a.equals(perturb_extrinsics(sensors, 0.02, 2.0, 7))
    assert not a.equals(perturb_extrinsics(sensors, 0.02, 2.0, 8))
    dt = a.column("sensor_tx_m").to_numpy() - sensors.column("sensor_tx_m").to_numpy()
    cal = np.array(sensors.column("calibrated_sensor_token").to_pylist(), dtype=object)
    for k in set(cal):  # one error per calibration record
        assert np.ptp(dt[cal == k]) == 0.0
    assert 0.0 < np.abs(dt).max() < 0.2
    q = np.column_stack([a.column(f"sensor_{c}").to_numpy() for c in ("qw", "qx", "qy", "qz")])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)


def test_noise_study(world: tuple[Path, str, str]) -> None:
    store, lidar, cam = world
    rows = noise_study("w", "mini_val", lidar, cam, store, translation_sigmas_m=(0.0, 0.5),
                       rotation_sigmas_deg=(0.0, 10.0))
    assert [(r.translation_sigma_m, r.rotation_sigma_deg) for r in rows] == [
        (0.0, 0.0), (0.5, 0.0), (0.0, 10.0)]
    clean, shifted, rotated = (r.groups["All"] for r in rows)
    assert shifted < clean and rotated < clean  # wrong extrinsics break the image matching
    r = CliRunner().invoke(app, ["noise-study", "--dataset", "w", "--split", "mini_val",
                                 "--lidar", lidar, "--camera", cam, "--store", str(store)])
    assert r.exit_code == 0, r.output
    assert "4 deg" in r.output and "0.04 m" in r.output
