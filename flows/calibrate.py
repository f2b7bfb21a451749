"""The calibrate stage as a Prefect flow (the calibrate steps of a benchmark plan)."""

from __future__ import annotations

from collections.abc import Sequence

from prefect import flow

from flows._tasks import Results, run_steps
from lt3d.pipeline.stages import StageResult, Step


@flow(name="calibrate", validate_parameters=False)
def calibrate_flow(
    steps: Sequence[Step], upstream: Results, store: str, fan_out: bool = False
) -> dict[str, StageResult]:
    """Run the calibrate steps; ``fan_out`` maps per-scene work onto the task runner."""
    return run_steps(steps, upstream, store, fan_out=False)  # nothing per scene in this stage
