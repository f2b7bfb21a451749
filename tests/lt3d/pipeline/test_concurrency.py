"""Many writers on one store (issue 11): concurrent benchmarks, one computation per key, repair.

Every test compares with one uninterrupted in-process run of the small config (``reference``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from lt3d.errors import LT3DError
from lt3d.io.store import Store
from lt3d.pipeline.benchmark import run_benchmark
from lt3d.pipeline.maintenance import scan
from lt3d.pipeline.registry import Registry

from .world import SMALL_TOML, artifact_digests, small_config

# Several processes at once: keep them on one xdist worker with the other heavy runs.
pytestmark = pytest.mark.xdist_group("concurrency")


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("concurrency_ref") / "store"
    run_benchmark(small_config(), Store(root))
    return root


def _files(root: Path, folder: str) -> dict[str, int]:
    """Relative path -> size of every file under ``root/folder`` (dot files aside)."""
    base = root / folder
    return {p.relative_to(base).as_posix(): p.stat().st_size for p in sorted(base.rglob("*"))
            if p.is_file() and not any(part.startswith(".") for part in
                                       p.relative_to(base).parts)}


def _lt3d(*args: str) -> subprocess.Popen[str]:
    """``lt3d ARGS`` as a user runs it: no Prefect server or home configured."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env["LT3D_LOG_LEVEL"] = "WARNING"
    return subprocess.Popen([sys.executable, "-m", "lt3d", *args], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _finish(procs: list[subprocess.Popen[str]], timeout_s: float = 900) -> list[str]:
    outs = [p.communicate(timeout=timeout_s)[0] for p in procs]
    for p, out in zip(procs, outs, strict=True):
        assert p.returncode == 0, out
        assert "Traceback" not in out, out
    return outs


@pytest.mark.parametrize("runner", ["--no-prefect", "prefect"])
def test_three_concurrent_benchmarks_on_one_fresh_store(reference: Path, tmp_path: Path,
                                                        runner: str) -> None:
    """In-process, or each through Prefect with its own temporary server on the store's home."""
    config = tmp_path / "small.toml"
    config.write_text(SMALL_TOML)
    store = tmp_path / "store"
    extra = ["--no-prefect"] if runner == "--no-prefect" else []
    outs = _finish([_lt3d("benchmark", str(config), "--store", str(store), *extra)
                    for _ in range(3)])
    assert not [o for o in outs if "Error" in o], outs
    assert artifact_digests(store) == artifact_digests(reference)
    assert _files(store, "sources") == _files(reference, "sources")  # every sensor file
    assert scan(Store(store), deep=True) == []
    runs = Registry(store).runs().to_pylist()
    assert len(runs) == 3 and {r["status"] for r in runs} == {"completed"}
    # each stage was computed by exactly one of the three runs; the others found it
    stages: dict[str, list[str]] = {}
    for r in runs:
        for s in Registry(store).run(r["run_id"])["stages"]:
            if s["stage"] != "check":
                stages.setdefault(s["slot"], []).append(s["status"])
    for slot, statuses in stages.items():
        assert sorted(statuses) == ["cached", "cached", "computed"], (slot, statuses)


def test_concurrent_detect_of_one_key_computes_it_once(reference: Path, tmp_path: Path) -> None:
    store = tmp_path / "store"
    shutil.copytree(reference, store)
    args = ("detect", "sim-lidar", "--dataset", "small", "--split", "mini_val", "--seed", "11",
            "--store", str(store))
    outs = _finish([_lt3d(*args) for _ in range(4)])
    statuses = sorted(o.split(": ", 1)[1].split(",")[0] for o in outs)
    assert statuses == ["cached", "cached", "cached", "computed"], outs
    keys = {o.split("key ")[1].split(",")[0] for o in outs}
    assert len(keys) == 1
    manifest = json.loads((store / "detections" / keys.pop() / "_manifest.json").read_text())
    assert manifest["run"]["scenes_reused"] == 0  # one run computed every scene


def test_damaged_artifacts_are_found_and_recomputed(reference: Path, tmp_path: Path) -> None:
    store = tmp_path / "store"
    shutil.copytree(reference, store)
    part = sorted((store / "detections").glob("sim-lidar-*/scene=*/part.parquet"))[0]
    part.write_bytes(part.read_bytes()[: part.stat().st_size // 2])  # truncated
    image = sorted((store / "sources").glob("*/samples/CAM_FRONT/*.jpg"))[0]
    image.unlink()  # a sensor file gone
    table = sorted((store / "evaluations").glob("*/eval_gt.parquet"))[0]
    table.write_bytes(bytes(table.stat().st_size))  # same size, other content
    calibration = sorted((store / "calibration").glob("*.json"))[0]
    calibration.write_text(calibration.read_text()[:100])

    found = {(f.kind, f.folder, f.key) for f in scan(Store(store))}
    assert found == {("damaged", "detections", part.parent.parent.name),
                     ("damaged", "sources", image.parents[2].name),
                     ("damaged", "evaluations", table.parent.name),
                     ("damaged", "calibration", calibration.stem)}

    run = run_benchmark(small_config(), Store(store))
    status = {slot: r.status for slot, r in run.results.items()}
    assert status["ingest"] == "computed"  # the source was generated again
    assert status[f"detect:lidar:{part_split(store, part)}"] == "computed"
    assert status["calibrate:mmlf"] == "computed"
    assert artifact_digests(store) == artifact_digests(reference)
    assert _files(store, "sources") == _files(reference, "sources")
    assert scan(Store(store), deep=True) == []


def part_split(store: Path, part: Path) -> str:
    """The split of the detection entry holding ``part``."""
    manifest = json.loads((part.parent.parent / "_manifest.json").read_text())
    return str(manifest["split"])


def test_force_recomputes_the_named_stages_only(reference: Path, tmp_path: Path) -> None:
    store = tmp_path / "store"
    shutil.copytree(reference, store)
    with pytest.raises(LT3DError, match=r"--force calibration: expected a stage, a step"):
        run_benchmark(small_config(), Store(store), force=["calibration"])
    run = run_benchmark(small_config(), Store(store),
                        force=["calibrate", "detect:lidar:mini_val"])
    computed = {slot for slot, r in run.results.items() if r.status == "computed"}
    assert computed == {"calibrate:mmlf", "detect:lidar:mini_val"}
    assert artifact_digests(store) == artifact_digests(reference)  # the same bytes again


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "LT3D_LOG_LEVEL": "WARNING", "COLUMNS": "200"}
    return subprocess.run([sys.executable, "-m", "lt3d", *args], env=env, text=True,
                          capture_output=True, timeout=600, check=False)


def test_check_lists_damage_and_debris_and_gc_removes_them(reference: Path,
                                                           tmp_path: Path) -> None:
    store = tmp_path / "store"
    shutil.copytree(reference, store)
    part = sorted((store / "detections").glob("sim-lidar-*/scene=*/part.parquet"))[0]
    damaged = part.parent.parent.name
    part.write_bytes(part.read_bytes()[:100])
    partial = store / "detections" / "sim-lidar-0123456789abcdef.partial"
    (partial / "scene=x").mkdir(parents=True)
    staging = store / "evaluations" / ".lt3d-0123456789abcdef.staging-otherhost-1-0badc0de"
    staging.mkdir()
    tmp_file = store / "calibration" / ".mmlf-x.json.tmp-1-0badc0de"
    tmp_file.write_text("{")

    res = _cli("check", "--store", str(store))
    assert res.returncode == 1, res.stdout + res.stderr
    assert "FAIL integrity: 4 damaged or left-over item(s)" in res.stdout, res.stdout
    assert damaged in res.stdout and "sim-lidar-0123456789abcdef" in res.stdout

    res = _cli("gc", "--store", str(store), "--dry-run")
    assert res.returncode == 0 and "would remove 4 item(s)" in res.stdout, res.stdout
    assert part.parent.parent.is_dir() and partial.is_dir() and tmp_file.is_file()

    res = _cli("gc", "--store", str(store))
    assert res.returncode == 0 and "removed 4 item(s)" in res.stdout, res.stdout
    assert not (store / "detections" / damaged).exists()
    assert not partial.exists() and not staging.exists() and not tmp_file.exists()
    res = _cli("check", "--store", str(store), "--deep")
    assert "pass integrity (deep)" in res.stdout, res.stdout

    # an entry no run refers to is kept by default and removed with --unreferenced
    res = _cli("detect", "sim-lidar", "--dataset", "small", "--split", "mini_val", "--seed", "5",
               "--store", str(store))
    assert res.returncode == 0, res.stderr
    key = res.stdout.split("key ")[1].split(",")[0]
    res = _cli("gc", "--store", str(store))
    assert "1 unreferenced artifact(s) kept" in res.stdout, res.stdout
    res = _cli("gc", "--store", str(store), "--unreferenced")
    assert res.returncode == 0 and key in res.stdout, res.stdout
    assert not (store / "detections" / key).exists()
    assert (store / "datasets" / "small").is_dir()  # referenced: kept


def test_detect_force_recomputes_the_same_bytes(reference: Path, tmp_path: Path) -> None:
    store = tmp_path / "store"
    shutil.copytree(reference, store)
    args = ("detect", "sim-lidar", "--dataset", "small", "--split", "mini_val",
            "--store", str(store))
    first = _cli(*args)
    assert first.returncode == 0 and ": cached, key " in first.stdout, first.stdout
    forced = _cli(*args, "--force")
    assert forced.returncode == 0 and ": computed, key " in forced.stdout, forced.stdout
    assert artifact_digests(store) == artifact_digests(reference)


def test_gc_unreferenced_collects_stale_check_records(reference: Path, tmp_path: Path) -> None:
    """A passed-checks record of a run the registry lost, or naming a removed dataset, is stale."""
    from lt3d.pipeline.maintenance import collect, referenced_keys, stale_checks

    store = tmp_path / "store"
    shutil.copytree(reference, store)
    checks = store / "artifacts" / "checks"
    live = sorted(checks.glob("*.json"))
    assert live, "the benchmark records the checks that passed"
    rec = json.loads(live[0].read_text())
    (checks / ("0" * 32 + ".json")).write_text(
        json.dumps({**rec, "run_id": "no-such-run"}))
    (checks / ("1" * 32 + ".json")).write_text(
        json.dumps({**rec, "datasets": ["gone-dataset"]}))
    (checks / ("2" * 32 + ".json")).write_text("{not json")
    found = {f.key: f.detail for f in stale_checks(Store(store), referenced_keys(Store(store)))}
    assert found == {
        "0" * 32: "its run no-such-run is not in the registry",
        "1" * 32: "names artifacts no longer in the store: gone-dataset",
        "2" * 32: "not a passed-checks record",
    }
    removed = collect(Store(store))  # stale records go without --unreferenced
    assert {f.key for f in removed} == set(found)
    assert sorted(checks.glob("*.json")) == live  # the live records are kept
