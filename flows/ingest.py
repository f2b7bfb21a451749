"""The ingest stage as a Prefect flow (the steps of a benchmark plan that are ingest steps)."""

from __future__ import annotations

from collections.abc import Sequence

from prefect import flow

from flows._tasks import Results, run_steps
from lt3d.pipeline.stages import StageResult, Step


@flow(name="ingest", validate_parameters=False)
def ingest_flow(
    steps: Sequence[Step], upstream: Results, store: str, fan_out: bool = False,
    workers: int = 1, per_task: int = 0,
) -> dict[str, StageResult]:
    """Run the ingest steps; ``fan_out`` maps per-scene work onto the task runner.

    Scenes go in batches sized from ``workers`` and ``per_task`` (``flows._tasks.run_steps``).
    """
    return run_steps(steps, upstream, store, fan_out=fan_out, workers=workers,
                     per_task=per_task)
