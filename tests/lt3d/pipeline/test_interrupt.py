"""Ctrl-C of ``lt3d benchmark``: one line, exit 130, nothing left running, the next run resumes.

Issue 11 (reliability). The run goes in a subprocess of its own session; the test waits until
the first detection is recorded, then sends SIGINT to the process group (what a Ctrl-C at the
terminal does). ``tests/flows/test_interrupt.py`` runs the same check through Prefect, where the
temporary server must be stopped too. How fast the exit is: ``bench/interrupt.py``.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import psutil
import pytest

from lt3d.pipeline.registry import Registry

from .test_resume import _wait_for
from .world import SMALL_TOML

# The report is tested elsewhere; this run stops at the evaluations.
CONFIG = SMALL_TOML + "\n[report]\nenabled = false\n"
SLOTS = Path("artifacts") / "slots" / "small"
LINE = re.compile(r"interrupted: run (r\d{8}T\d{6}-[0-9a-f]{6}) stopped; finished stages are "
                  r"kept, re-run the same command to resume")


def _env() -> dict[str, str]:
    """The environment of a user's shell: no Prefect server or home from the test session."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    return {**env, "LT3D_LOG_LEVEL": "WARNING"}


def server_processes(store: Path) -> list[psutil.Process]:
    """Live processes started for the store's Prefect home (the temporary server)."""
    home = str(store.resolve() / "prefect")
    found = []
    for proc in psutil.process_iter():
        try:
            if proc.status() == psutil.STATUS_ZOMBIE:
                continue
            if proc.environ().get("PREFECT_HOME", "").startswith(home):
                found.append(proc)
        except psutil.Error:  # gone meanwhile, or not ours
            continue
    return found


def _quiet(text: str) -> None:
    assert "Traceback" not in text, text
    assert "ConnectError" not in text, text
    assert "Error logging to API" not in text, text


def check_interrupt_resumes(tmp_path: Path, *options: str) -> None:
    """Interrupt a run of the small config mid-run, check the exit, then resume it."""
    config = tmp_path / "small.toml"
    config.write_text(CONFIG)
    store = tmp_path / "store"
    cmd = [sys.executable, "-m", "lt3d", "benchmark", str(config), "--store", str(store),
           *options]
    out_path, err_path = tmp_path / "out.txt", tmp_path / "err.txt"
    with out_path.open("wb") as out, err_path.open("wb") as err:
        proc = subprocess.Popen(cmd, env=_env(), stdout=out, stderr=err,
                                start_new_session=True)
    try:
        _wait_for(store / SLOTS / "detect__lidar__mini_train.json", proc)
        servers = server_processes(store)
        assert bool(servers) == ("--no-prefect" not in options)
        os.killpg(proc.pid, signal.SIGINT)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    out, err = out_path.read_text(), err_path.read_text()
    assert rc == 130, out + err
    lines = err.splitlines()
    assert len(lines) == 1, err
    match = LINE.fullmatch(lines[0])
    assert match, err
    _quiet(out + err)
    assert not [p for p in servers if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
    assert not server_processes(store)
    assert Registry(store).run(match.group(1))["status"] == "interrupted"
    finished = {p.stem.replace("__", ":") for p in (store / SLOTS).glob("*.json")}
    assert {"ingest", "detect:lidar:mini_train"} <= finished

    again = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=600,
                           check=False)
    assert again.returncode == 0, again.stdout + again.stderr
    _quiet(again.stdout + again.stderr)
    assert not server_processes(store)
    info = Registry(store).run("latest")
    assert info["status"] == "completed"
    status = {s["slot"]: s["status"] for s in info["stages"] if s["stage"] != "check"}
    for slot in finished:
        assert status[slot] == "cached", (slot, status)
    assert "computed" in status.values(), status  # the interrupt stopped the run mid-way


def test_ctrl_c_in_process_run_exits_130_and_resumes(tmp_path: Path) -> None:
    check_interrupt_resumes(tmp_path, "--no-prefect")


def test_interruptible_runs_the_body_in_a_worker_and_restores_the_handlers() -> None:
    from lt3d.runtime import Interruptible

    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    guard = Interruptible(lambda sig: f"stopped by {sig}")
    assert guard.run(threading.get_ident) != threading.get_ident()
    with pytest.raises(ValueError, match="boom"):
        guard.run(_boom)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def _boom() -> None:
    raise ValueError("boom")
