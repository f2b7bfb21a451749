"""The one line that says numba is compiling lt3d's kernels: on a cold cache only (issue 15).

``lt3d.jit`` listens to numba's ``numba:compile`` event, which numba broadcasts only when it
compiles (a cache hit broadcasts nothing). The end-to-end check runs ``lt3d evaluate`` twice in
fresh processes on a fresh ``LT3D_CACHE_DIR``: the first compiles and says so, the second finds
every kernel in the cache and says nothing.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from lt3d import jit
from lt3d.io.ingest.nuscenes import ingest_nuscenes

GOLDEN = Path(__file__).parents[2] / "golden" / "nuscenes"
NOTICE = "compiling numerical kernels (first run after install; cached in"


def _compile_one(module: str) -> None:
    def add_one(x: float) -> float:  # pragma: no cover - compiled
        return x + 1.0

    add_one.__module__ = module
    assert jit.njit(add_one)(1.0) == 2.0  # not cached: numba compiles it here


@pytest.fixture
def fresh_notice(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(jit._NOTICE, "said", False)


@pytest.mark.usefixtures("fresh_notice")
def test_first_compile_of_an_lt3d_function_logs_one_line(caplog: pytest.LogCaptureFixture,
                                                          ) -> None:
    with caplog.at_level(logging.INFO, logger="lt3d.jit"):
        _compile_one("lt3d.fake_kernels")
        _compile_one("lt3d.other_kernels")  # once per process
    lines = [r.getMessage() for r in caplog.records if r.name == "lt3d.jit"]
    assert len(lines) == 1 and lines[0].startswith(NOTICE), lines
    assert lines[0].endswith(f"cached in {jit._cache_folder()})")


@pytest.mark.usefixtures("fresh_notice")
def test_other_packages_compiles_are_not_announced(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="lt3d.jit"):
        _compile_one("someone_else")
    assert not [r for r in caplog.records if r.name == "lt3d.jit"]
    assert jit._NOTICE.said is False


def _env(cache: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME", "LT3D_LOG_LEVEL")}
    # COLUMNS: the log handler wraps lines at the console's width; a long tmp path would wrap
    return {**env, "LT3D_CACHE_DIR": str(cache), "COLUMNS": "1000"}


def test_evaluate_says_it_compiles_on_a_fresh_cache_only(tmp_path: Path) -> None:
    index = json.loads((GOLDEN / "index.json").read_text())
    case = GOLDEN / "case_small"
    ingest_nuscenes(case / "dataroot", index["version"], tmp_path / "store", name="small")
    cache = tmp_path / "cache"
    errs = []
    for i in range(2):
        res = subprocess.run(
            [sys.executable, "-m", "lt3d", "evaluate", str(case / "submission.json"),
             "--dataset", "small", "--split", index["eval_set"], "--preset", "nuscenes",
             "--out", str(tmp_path / f"out{i}"), "--store", str(tmp_path / "store")],
            env=_env(cache), capture_output=True, text=True, timeout=900, check=False)
        assert res.returncode == 0, res.stdout + res.stderr
        errs.append(res.stderr)
    first = [ln for ln in errs[0].splitlines() if NOTICE in ln]
    assert len(first) == 1, errs[0]
    assert f"cached in {cache / 'numba'})" in first[0]
    assert NOTICE not in errs[1], errs[1]  # warm: every kernel came from the cache
    assert (cache / "numba").is_dir()


def test_the_evaluation_entry_loads_the_kernels_only_when_it_runs() -> None:
    """``lt3d.metrics.run`` (and the GT and output modules) import no numba: ``run_evaluate``
    starts the kernels in a thread while it reads the GT."""
    code = ("import sys, lt3d.metrics.run, lt3d.metrics.gt, lt3d.metrics.outputs; "
            "print(sorted(m for m in ('numba', 'lt3d.metrics.evaluate', 'lt3d.jit') "
            "if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"
