"""A benchmark killed mid-stage resumes without redoing finished stages (issue 6 item 3)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from lt3d.pipeline.registry import Registry

from .world import SMALL_TOML, artifact_digests

# The report is tested elsewhere; this run stops at the evaluations.
CONFIG = SMALL_TOML + "\n[report]\nenabled = false\n"


def _start(store: Path, config: Path, pipe: bool = True) -> subprocess.Popen[bytes]:
    env = {**os.environ, "LT3D_LOG_LEVEL": "WARNING"}
    return subprocess.Popen([sys.executable, "-m", "lt3d", "benchmark", str(config), "--store",
                             str(store), "--no-prefect"], env=env,
                            stdout=subprocess.PIPE if pipe else subprocess.DEVNULL,
                            stderr=subprocess.STDOUT)


def _wait_for(path: Path, proc: subprocess.Popen[bytes], timeout_s: float = 240) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"the run ended (rc {proc.returncode}) before {path} appeared")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"{path} did not appear in {timeout_s} s")
        time.sleep(0.005)


def test_sigkill_mid_stage_resumes_to_the_same_bytes(tmp_path: Path) -> None:
    config = tmp_path / "small.toml"
    config.write_text(CONFIG)
    slots = Path("artifacts") / "slots" / "small"

    # Uninterrupted run.
    ref = tmp_path / "ref"
    proc = _start(ref, config)
    out = proc.communicate(timeout=600)[0].decode()
    assert proc.returncode == 0, out

    # Killed as soon as the last detection is recorded: calibration is running.
    store = tmp_path / "killed"
    proc = _start(store, config, pipe=False)
    _wait_for(store / slots / "detect__camera_3d__mini_val.json", proc)
    time.sleep(0.3)  # into the calibration (it takes seconds here)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert not list((store / "calibration").glob("mmlf-*.json")), "killed too late"
    assert not (store / "evaluations").exists()
    killed_run = Registry(store).runs().to_pylist()
    assert [r["status"] for r in killed_run] == ["running"]  # it never finished

    # The next invocation resumes.
    proc = _start(store, config)
    out = proc.communicate(timeout=600)[0].decode()
    assert proc.returncode == 0, out
    assert "methods on small mini_val" in out and "mmlf" in out
    info = Registry(store).run("latest")
    status = {s["slot"]: (s["status"], s["reason"]) for s in info["stages"]
              if not s["slot"].startswith("check:")}
    for slot in ("ingest", "detect:lidar:mini_train", "detect:camera_2d:mini_train",
                 "detect:lidar:mini_val", "detect:camera_2d:mini_val",
                 "detect:camera_3d:mini_val"):
        assert status[slot] == ("cached", "unchanged"), slot
    assert status["calibrate:mmlf"][0] == "computed"
    assert status["calibrate:mmlf"][1] == "new (no earlier run)"
    assert status["fuse:mmlf"][0] == "computed"
    # Same final bytes as the uninterrupted run (times and machine paths aside).
    assert artifact_digests(store) == artifact_digests(ref)
    assert len(artifact_digests(ref)) > 20
