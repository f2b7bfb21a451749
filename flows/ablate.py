"""The ablate stage as a Prefect flow (the steps of a benchmark plan that are ablate steps)."""

from __future__ import annotations

from collections.abc import Sequence

from prefect import flow

from flows._tasks import Results, run_steps
from lt3d.pipeline.stages import StageResult, Step


@flow(name="ablate", validate_parameters=False)
def ablate_flow(
    steps: Sequence[Step], upstream: Results, store: str, fan_out: bool = False
) -> dict[str, StageResult]:
    """Run the ablate steps; ``fan_out`` maps per-scene work onto the task runner."""
    return run_steps(steps, upstream, store, fan_out=False)  # nothing per scene in this stage
