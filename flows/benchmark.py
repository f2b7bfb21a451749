"""The benchmark flow: every stage of a config's plan as a subflow, recorded in the registry."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from prefect import flow, get_run_logger

from flows.ablate import ablate_flow
from flows.calibrate import calibrate_flow
from flows.detect import detect_flow
from flows.evaluate import evaluate_flow
from flows.fuse import fuse_flow
from flows.ingest import ingest_flow
from flows.report import report_flow
from lt3d.config import load_config, parse_config
from lt3d.io.store import Store
from lt3d.pipeline.benchmark import BenchmarkRun, group_by_stage

STAGE_FLOWS: dict[str, Any] = {
    "ingest": ingest_flow,
    "detect": detect_flow,
    "calibrate": calibrate_flow,
    "fuse": fuse_flow,
    "evaluate": evaluate_flow,
    "ablate": ablate_flow,
    "report": report_flow,
}
FANNED_OUT = ("ingest", "detect", "fuse")


def task_runner(dask_address: str | None) -> Any:
    """The task runner of the fanned-out stages: Dask at ``dask_address``, else threads."""
    if dask_address:
        from prefect_dask.task_runners import DaskTaskRunner

        return DaskTaskRunner(address=dask_address)
    from prefect.task_runners import ThreadPoolTaskRunner

    return ThreadPoolTaskRunner(max_workers=1)


@flow(name="benchmark", validate_parameters=False)
def benchmark_flow(
    config: str = "synth",
    store: str = "data",
    config_text: str | None = None,
    dask_address: str | None = None,
    run_id: str | None = None,
    force: list[str] | None = None,
    workers: int = 1,
    scenes_per_task: int = 0,
) -> str:
    """Run a benchmark config (a shipped name or a TOML path); return the run id.

    ``config_text`` (the TOML itself) wins over ``config`` when given, so a deployment runs
    the config as it was when served. ``dask_address`` fans ingestion, detection and fusion out
    per scene on that Dask scheduler (the workers must share the store's file system).
    ``force`` names stages or steps to recompute even when stored (``lt3d benchmark --force``).
    ``workers`` (the Dask workers) and ``scenes_per_task`` size the fanned-out tasks' batches of
    scenes (:func:`lt3d.pipeline.benchmark.scenes_per_task`).
    """
    logger = get_run_logger()
    cfg = parse_config(config_text, config) if config_text else load_config(config)
    run = BenchmarkRun.start(cfg, Store(store), run_id, force=force or ())
    logger.info("run %s of %s (%s)", run.run_id, cfg.name, cfg.config_hash())
    try:
        for stage, steps in group_by_stage(run.steps()):
            sub = STAGE_FLOWS[stage]
            if stage in FANNED_OUT and dask_address:
                sub = sub.with_options(task_runner=task_runner(dask_address))
                done = sub(steps, dict(run.results), store, fan_out=True, workers=workers,
                           per_task=scenes_per_task)
            else:
                done = sub(steps, dict(run.results), store, fan_out=False)
            for step in steps:
                run.record(done[step.slot])
            run.check(stage)
    except BaseException as exc:
        run.finish(exc)
        raise
    run.finish()
    for row in run.table():
        logger.info("%s", row)
    return run.run_id


@contextmanager
def using_api(url: str) -> Iterator[None]:
    """Prefect talks to the API at ``url`` in this block.

    Also when Prefect read its settings before ``PREFECT_API_URL`` was set (imported earlier).
    """
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings(updates={PREFECT_API_URL: url}):
        yield


def flush_to_api(timeout_s: float = 10.0) -> None:
    """Send the logs and events Prefect still queues, before a temporary server stops.

    Prefect drains them at interpreter exit; a server lt3d stops earlier would leave them
    failing (``--- Error logging to API ---``).
    """
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    for worker in (APILogWorker, EventsWorker):
        worker.drain_all(timeout=timeout_s)
