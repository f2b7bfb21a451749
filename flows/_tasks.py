"""The tasks every stage flow uses: one stage call, and one scene of a fanned-out stage."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import replace

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE
from prefect.futures import wait
from prefect.utilities.annotations import unmapped

from lt3d.io.store import Store
from lt3d.pipeline.benchmark import scene_batches, scenes_per_task
from lt3d.pipeline.stages import SCENE_STAGES, StageResult, Step, run_step

Results = Mapping[str, StageResult]


@task(name="stage", cache_policy=NO_CACHE, task_run_name="{step.slot}")
def stage_task(step: Step, upstream: Results, store: str, fanned_out: bool = False
               ) -> StageResult:
    """Run one step; log its status and reason."""
    result = run_step(step, upstream, Store(store), fanned_out=fanned_out)
    get_run_logger().info(
        "%s: %s in %.2f s (%s)", step.slot, result.status, result.seconds, result.reason
    )
    return result


@task(name="scenes", cache_policy=NO_CACHE, task_run_name="{step.slot}: scenes")
def scenes_task(step: Step, upstream: Results, store: str) -> list[str]:
    """The scenes a fanned-out step still has to compute."""
    return SCENE_STAGES[step.stage][0](step, upstream, Store(store))


@task(name="scenes-batch", cache_policy=NO_CACHE, retries=1,
      task_run_name="{step.slot}: {label}")
def scene_task(step: Step, upstream: Results, scenes: list[str], store: str, label: str = ""
               ) -> list[str]:
    """Compute a batch of scenes of a fanned-out step into its staging area, in order.

    Retried once (I/O); a retry skips the scenes already staged.
    """
    one = SCENE_STAGES[step.stage][1]
    st = Store(store)
    return [one(step, upstream, scene, st) for scene in scenes]


def run_steps(
    steps: Sequence[Step], upstream: Results, store: str, fan_out: bool = False,
    workers: int = 1, per_task: int = 0,
) -> dict[str, StageResult]:
    """Run a stage's steps as tasks on the flow's task runner; scenes fan out if asked.

    Fanned-out scenes go in batches (:func:`lt3d.pipeline.benchmark.scenes_per_task`: about
    four tasks per worker, or ``per_task`` scenes each): one task per scene would spend more
    on task runs than on many scenes' work.
    """
    done: dict[str, StageResult] = {}
    for step in steps:
        t0 = time.perf_counter()
        up = {role: {**upstream, **done}[slot] for role, slot in step.needs.items()}
        scenes: list[str] = []
        if fan_out and step.stage in SCENE_STAGES:
            scenes = scenes_task(step, up, store)
            if scenes:
                batches = scene_batches(scenes, scenes_per_task(len(scenes), workers, per_task))
                labels = [b[0] if len(b) == 1 else f"{b[0]} +{len(b) - 1}" for b in batches]
                futures = scene_task.map(unmapped(step), unmapped(up), batches, unmapped(store),
                                         labels)
                wait(futures)
                for f in futures:
                    f.result()
        result = stage_task(
            step, {s: r for s, r in {**upstream, **done}.items() if s in step.needs.values()},
            store, fanned_out=bool(scenes),
        )
        done[step.slot] = replace(result, seconds=time.perf_counter() - t0)  # with the scenes
    return done
