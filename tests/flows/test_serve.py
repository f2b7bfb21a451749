"""``lt3d serve``: a scheduled deployment on a local Prefect server, triggered once."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lt3d.pipeline.registry import Registry

from ..lt3d.pipeline.world import SMALL_TOML

CRON = "0 3 * * *"
pytestmark = pytest.mark.xdist_group("prefect")


def test_serve_registers_a_scheduled_deployment_and_runs_it(prefect_server: str,
                                                            tmp_path: Path) -> None:
    from prefect import get_client
    from prefect.deployments import run_deployment
    from prefect.exceptions import ObjectNotFound

    config = tmp_path / "small.toml"
    config.write_text(SMALL_TOML)
    store = tmp_path / "store"
    log = tmp_path / "serve.log"
    env = {**os.environ, "PREFECT_API_URL": prefect_server, "LT3D_LOG_LEVEL": "WARNING"}
    with log.open("wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "lt3d", "serve", str(config), "--cron",
                                 CRON, "--store", str(store), "--name", "nightly-test"],
                                env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 180
        with get_client(sync_client=True) as client:
            while True:
                try:
                    dep = client.read_deployment_by_name("benchmark/nightly-test")
                    break
                except ObjectNotFound:
                    if proc.poll() is not None or time.monotonic() > deadline:
                        raise AssertionError(log.read_text()) from None
                    time.sleep(1)
        crons = [getattr(s.schedule, "cron", None) for s in dep.schedules]
        assert crons == [CRON]
        assert dep.parameters["config_text"] == SMALL_TOML
        flow_run = run_deployment("benchmark/nightly-test", timeout=480)
        assert flow_run.state is not None and flow_run.state.is_completed(), log.read_text()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    runs = Registry(store).runs().to_pylist()
    assert [r["status"] for r in runs] == ["completed"]
    assert runs[0]["config_name"] == "small"
