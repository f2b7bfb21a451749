"""The benchmark flow under Prefect: same artifacts as the in-process runner, also on Dask."""

from __future__ import annotations

from pathlib import Path

import pytest

from lt3d.io.store import Store
from lt3d.pipeline.benchmark import run_benchmark
from lt3d.pipeline.registry import Registry

from ..lt3d.pipeline.world import SMALL_TOML, artifact_digests, small_config

# One worker runs every flow test, so the session starts one Prefect server.
pytestmark = [pytest.mark.usefixtures("prefect_server"), pytest.mark.xdist_group("prefect")]


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The in-process (no Prefect) run of the small config."""
    root = tmp_path_factory.mktemp("flow_ref") / "store"
    run_benchmark(small_config(), Store(root))
    return root


def _config(tmp_path: Path) -> Path:
    path = tmp_path / "small.toml"
    path.write_text(SMALL_TOML)
    return path


def _task_runs_named(prefix: str) -> list[str]:
    from prefect import get_client
    from prefect.client.schemas.filters import TaskRunFilter, TaskRunFilterName

    with get_client(sync_client=True) as client:
        runs = client.read_task_runs(
            task_run_filter=TaskRunFilter(name=TaskRunFilterName(like_=prefix)), limit=200)
    return [t.name for t in runs if t.name.startswith(prefix)]


def test_flow_gives_the_in_process_artifacts(reference: Path, tmp_path: Path) -> None:
    from flows.benchmark import benchmark_flow

    store = tmp_path / "store"
    run_id = benchmark_flow(config=str(_config(tmp_path)), store=str(store))
    info = Registry(store).run(run_id)
    assert info["status"] == "completed"
    assert {s["status"] for s in info["stages"] if s["stage"] != "check"} == {"computed"}
    assert artifact_digests(store) == artifact_digests(reference)
    assert Path(info["report_path"]).is_file()
    # a second run through the flow is all cached
    again = Registry(store).run(benchmark_flow(config=str(_config(tmp_path)), store=str(store)))
    assert {s["status"] for s in again["stages"] if s["stage"] != "check"} == {"cached"}


def test_dask_two_workers_same_bytes(reference: Path, tmp_path: Path) -> None:
    from distributed import Client, LocalCluster

    from flows.benchmark import benchmark_flow

    store = tmp_path / "store"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        run_id = benchmark_flow(config=str(_config(tmp_path)), store=str(store.resolve()),
                                dask_address=cluster.scheduler_address, workers=2)
        pids = set(client.run(lambda: __import__("os").getpid()).values())
    assert len(pids) == 2
    info = Registry(store).run(run_id)
    assert info["status"] == "completed"
    assert artifact_digests(store) == artifact_digests(reference)
    # the scenes of detection and fusion ran as their own tasks (on the workers), in batches
    # of about 4 per worker: 10 scenes on 2 workers -> 5 tasks of 2 scenes
    scenes = Store(store).open_dataset("small").read("scenes").column("scene_token")
    val = [t for t in _task_runs_named("detect:lidar:mini_val: ") if not t.endswith("scenes")]
    assert 0 < len(val) < len(scenes)  # the mini_val scenes, one task each
    assert _task_runs_named("fuse:mmlf: ")
    world = _task_runs_named("ingest: scene-")
    assert len(world) == 5 and all(t.endswith(" +1") for t in world)
