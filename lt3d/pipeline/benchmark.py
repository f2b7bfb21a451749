"""A benchmark run: the plan of a config, the run's bookkeeping, and the sequential runner.

:func:`plan` turns a :class:`~lt3d.config.BenchmarkConfig` into an ordered list of
:class:`~lt3d.pipeline.stages.Step` (ingest, detect per role and split, calibrate, fuse,
evaluate per method and preset, report). A runner executes the steps in order; this module's
:func:`run_benchmark` runs them in-process (``lt3d benchmark --no-prefect``), the Prefect flows in
``flows/`` run the same steps as tasks and subflows. Both record the run through
:class:`BenchmarkRun` (the registry) and run the data checks after each stage.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import lt3d
from lt3d.config import BenchmarkConfig, av2_splits, is_av2_source
from lt3d.errors import LT3DError
from lt3d.fusion.params import resolve_params
from lt3d.io.store import Store
from lt3d.pipeline.registry import Registry, StageRecord, new_run_id
from lt3d.pipeline.stages import SCENE_STAGES, StageResult, Step, run_step

if TYPE_CHECKING:
    from lt3d.reports.duck import CheckResult, Scope

log = logging.getLogger(__name__)

STAGE_ORDER = ("ingest", "detect", "calibrate", "fuse", "evaluate", "ablate", "report")
_CAMERA_ROLE = {"late": "camera_2d", "mmf": "camera_3d"}


#: Callables told of every recorded stage result (the CLI's progress bar listens here).
LISTENERS: list[Callable[[StageResult], None]] = []


class CheckFailed(LT3DError):
    """A data check found offending rows after a stage."""


def method_kind(method: str) -> str:
    """``late``, ``mmf`` or ``identity`` (the LiDAR detections as they are)."""
    return resolve_params(method).method


def plan(cfg: BenchmarkConfig, run_id: str = "", force: Sequence[str] = ()) -> list[Step]:
    """The steps of a benchmark, in an order that respects their dependencies.

    ``force``: stages or steps to recompute even when their artifacts are stored.
    """
    common = {"_config": cfg.name}
    ingest_params = {**common, "dataset": cfg.dataset.name,
                     "source": cfg.dataset.source.model_dump(mode="json")}
    if is_av2_source(cfg.dataset.source):  # every AV2 split the config names, in one dataset
        av2 = av2_splits(cfg)
        ingest_params["split"] = av2[0] if len(av2) == 1 else list(av2)
    steps = [Step("ingest", "ingest", {}, ingest_params)]
    ev, cal = cfg.splits.evaluate, cfg.splits.calibrate
    roles_eval = {"lidar"} | {_CAMERA_ROLE[k] for m in cfg.fusion.methods
                              if (k := method_kind(m)) in _CAMERA_ROLE}
    needed: list[tuple[str, str]] = []
    if cfg.fusion.calibrate:
        needed += [("lidar", cal), ("camera_2d", cal)]
    if cfg.report.ablation:
        roles_eval |= {"camera_2d", "camera_3d"}
    needed += [(r, ev) for r in ("lidar", "camera_2d", "camera_3d") if r in roles_eval]
    for role, split in dict.fromkeys(needed):
        det = getattr(cfg.detectors, role)
        steps.append(Step("detect", f"detect:{role}:{split}", {"dataset": "ingest"}, {
            **common, "role": role, "split": split, "name": det.name, "seed": det.seed,
            "params": det.params,
            "import": det.import_.model_dump(mode="json") if det.import_ else None}))
    for method in cfg.fusion.calibrate:
        steps.append(Step("calibrate", f"calibrate:{method}", {
            "dataset": "ingest", "lidar": f"detect:lidar:{cal}",
            "camera": f"detect:camera_2d:{cal}"}, {
            **common, "method": method, "split": cal, "train_split": cfg.splits.train or cal,
            "params": cfg.fusion_params(method), "grid": cfg.fusion.grid.get(method) or {}}))
    evaluated: dict[str, dict[str, str]] = {}
    for method in cfg.fusion.methods:
        kind = method_kind(method)
        extra = {"calibration": f"calibrate:{method}"} if method in cfg.fusion.calibrate else {}
        if kind == "identity":
            evaluated[method] = {"detections": f"detect:lidar:{ev}"}
            continue
        steps.append(Step("fuse", f"fuse:{method}", {
            "dataset": "ingest", "lidar": f"detect:lidar:{ev}",
            "camera": f"detect:{_CAMERA_ROLE[kind]}:{ev}", **extra}, {
            **common, "method": method, "split": ev, "params": cfg.fusion_params(method)}))
        evaluated[method] = {"detections": f"fuse:{method}", **extra}
    evals = []
    for method, needs in evaluated.items():
        for preset in cfg.evaluation.presets:
            slot = f"evaluate:{method}:{preset}"
            evals.append(slot)
            steps.append(Step("evaluate", slot, {"dataset": "ingest", **needs}, {
                **common, "method": method, "preset": preset, "split": ev,
                "breakdowns": list(cfg.evaluation.breakdowns)}))
    report_needs = {s: s for s in evals}
    if cfg.report.ablation:
        steps.append(Step("ablate", "ablate", {
            "dataset": "ingest", "lidar": f"detect:lidar:{ev}",
            "camera_2d": f"detect:camera_2d:{ev}", "camera_3d": f"detect:camera_3d:{ev}"}, {
            **common, "split": ev, "train_split": cfg.splits.train or cfg.splits.calibrate,
            "grid": cfg.fusion.grid.get("mmlf") or {}}))
        report_needs["ablation"] = "ablate"
    if cfg.report.enabled:
        steps.append(Step("report", "report", report_needs, {**common, "run_id": run_id}))
    return _forced(steps, force)


def _forced(steps: list[Step], force: Sequence[str]) -> list[Step]:
    """Mark the steps named in ``force`` (a stage, a slot, a slot prefix, or ``all``).

    A forced step recomputes its artifact even when it is stored (``_force`` is read by the
    stage functions and is part of no key).

    Raises:
        LT3DError: a name that matches no step.
    """
    if not force:
        return steps
    out = list(steps)
    for name in force:
        hits = [i for i, s in enumerate(out) if name in ("all", s.stage, s.slot)
                or s.slot.startswith(f"{name}:")]
        if not hits:
            raise LT3DError(f"--force {name}: expected a stage, a step or 'all'; the plan has "
                            f"stages {sorted({s.stage for s in steps})} and steps "
                            f"{[s.slot for s in steps]}")
        for i in hits:
            out[i] = replace(out[i], params={**out[i].params, "_force": True})
    return out


def group_by_stage(steps: Sequence[Step]) -> list[tuple[str, list[Step]]]:
    """Consecutive steps of the same stage, in plan order."""
    out: list[tuple[str, list[Step]]] = []
    for s in steps:
        if out and out[-1][0] == s.stage:
            out[-1][1].append(s)
        else:
            out.append((s.stage, [s]))
    return out


@dataclass
class BenchmarkRun:
    """The bookkeeping of one run: its registry rows, results and checks.

    Use :meth:`start`, then :meth:`record` each result, :meth:`check` after each stage, and
    :meth:`finish`.
    """

    cfg: BenchmarkConfig
    store: Store
    run_id: str
    results: dict[str, StageResult] = field(default_factory=dict)
    started: float = field(default_factory=time.perf_counter)
    force: tuple[str, ...] = ()

    @classmethod
    def start(cls, cfg: BenchmarkConfig, store: Store, run_id: str | None = None,
              force: Sequence[str] = ()) -> BenchmarkRun:
        """Register a new run (status ``running``); ``force``: stages or steps to recompute."""
        plan(cfg, "", force)  # an unknown --force name fails before the run is registered
        run = cls(cfg, store, run_id or new_run_id(), force=tuple(force))
        Registry(store).start_run(run.run_id, cfg.name, cfg.config_hash(), cfg.canonical_json())
        log.info("run %s: config %s (%s)", run.run_id, cfg.name, cfg.config_hash())
        return run

    def steps(self) -> list[Step]:
        """The plan of this run."""
        return plan(self.cfg, self.run_id, self.force)

    def record(self, result: StageResult) -> None:
        """Record a stage result (and, for an evaluation, its metrics)."""
        self.results[result.slot] = result
        for listener in LISTENERS:
            listener(result)
        reg = Registry(self.store)
        reg.add_stage(self.run_id, StageRecord(result.stage, result.slot, result.key,
                                               result.status, result.reason, result.seconds,
                                               result.inputs))
        if result.stage == "ingest":
            reg.set_facts(self.run_id, dataset=result.ref["dataset"],
                          fingerprint=result.ref["fingerprint"],
                          calibrate_split=self.cfg.splits.calibrate,
                          evaluate_split=self.cfg.splits.evaluate)
        elif result.stage == "detect":
            reg.set_facts(self.run_id, detector_keys={
                s: r.key for s, r in self.results.items() if r.stage == "detect"})
        elif result.stage == "evaluate":
            summary = json.loads((Path(result.ref["path"]) / "metrics_summary.json").read_text())
            reg.add_evaluation(self.run_id, str(result.ref["method"]), str(result.ref["preset"]),
                               str(result.ref["detections"]), result.key, summary,
                               result.ref.get("calibration"))

    def check_scope(self) -> Scope:
        """What :meth:`check` checks: this run's dataset and the artifacts of its stages so far.

        A :class:`lt3d.reports.duck.Scope`: the ingested dataset, and the keys of every stage
        result recorded (detection and fused entries, evaluations; the others are not views).
        Artifacts of other runs in the store are left out (``lt3d check`` checks them all).
        """
        from lt3d.reports.duck import Scope

        ing = self.results.get("ingest")
        return Scope(datasets=frozenset([str(ing.ref["dataset"])] if ing else []),
                     keys=frozenset(r.key for r in self.results.values()))

    def check(self, stage: str) -> None:
        """Run the data checks after a stage on this run's artifacts (:meth:`check_scope`).

        Raises:
            CheckFailed: a check returned rows; the message names each check, its rows, the
                entries (or dataset) they are in and the command that fixes them.
        """
        if not self.cfg.report.checks:
            return
        t0 = time.perf_counter()
        scope = self.check_scope()
        passed = self._passed_before(scope)
        if passed is not None:
            Registry(self.store).add_stage(self.run_id, StageRecord(
                "check", f"check:{stage}", None, "passed",
                f"{passed} checks (passed before on the same artifacts)",
                time.perf_counter() - t0, {}))
            return
        from lt3d.reports.duck import run_checks

        results = run_checks(self.store, scope=scope)
        failed = [c for c in results if not c.passed]
        status = "failed" if failed else "passed"
        reason = "; ".join(_check_failure(c, self.cfg.name) for c in failed) or (
            f"{len(results)} checks")
        if not failed:
            self._record_passed(scope, len(results))
        Registry(self.store).add_stage(self.run_id, StageRecord(
            "check", f"check:{stage}", None, status, reason, time.perf_counter() - t0, {}))
        if failed:
            raise CheckFailed(f"data checks failed after {stage}: {reason}")

    def _checks_key(self, scope: Scope) -> str:
        """Content key of one check stage: the check queries' text and the scope's artifacts.

        Each artifact enters with its file record (``.files.json``: every file's size and
        SHA-256, rewritten whenever the folder's content is), a dataset with its fingerprint and
        record too, so checks that passed on the same key pass again; a stage finds a damaged
        artifact (files that differ from their record) and recomputes it before the checks run.
        """
        from lt3d.reports.duck import check_files

        h = hashlib.sha256(f"checks-v2 {lt3d.__version__}".encode())
        for path in check_files():
            h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
        root = self.store.root
        folders = [(f"dataset {name} {self.store.open_dataset(name).fingerprint}",
                    self.store.dataset_path(name)) for name in sorted(scope.datasets)]
        folders += [(f"key {key}", root / kind / key) for key in sorted(scope.keys)
                    for kind in ("detections", "evaluations") if (root / kind / key).is_dir()]
        for label, folder in folders:
            h.update(label.encode() + b"\0")
            try:
                h.update((folder / ".files.json").read_bytes())
            except OSError:
                h.update(b"no record")
        return h.hexdigest()[:32]

    def _passed_before(self, scope: Scope) -> int | None:
        """The number of checks when these checks passed on this scope before, else None."""
        path = self.store.root / "artifacts" / "checks" / f"{self._checks_key(scope)}.json"
        try:
            return int(json.loads(path.read_text())["passed"])
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def _record_passed(self, scope: Scope, n: int) -> None:
        from lt3d.io.store import write_json_atomic

        path = self.store.root / "artifacts" / "checks" / f"{self._checks_key(scope)}.json"
        write_json_atomic(path, {"passed": n, "datasets": sorted(scope.datasets),
                                 "keys": sorted(scope.keys), "run_id": self.run_id})

    def finish(self, error: BaseException | None = None) -> None:
        """Close the run as ``completed`` (or ``failed`` with the error), then write its page.

        The run's status and end time are recorded first. Then, when the run has a report, its
        own page is rendered into ``<store>/runs/<run_id>/`` from the report stage's shared
        folder and the run's record as it now is (:func:`lt3d.reports.html.write_run_report`:
        no figure is drawn again), so the page shows the run's real status, end time and
        stages, a cached re-run's included; that page is the run's ``report_path``. A report
        folder without a shared document (a stand-in writer's, in tests) is pointed at as it
        is. When the page cannot be written, a completed run is recorded as ``failed`` with
        that error, which is raised.
        """
        ing = self.results.get("ingest")
        dets = {s: r.key for s, r in self.results.items() if r.stage == "detect"}
        rep = self.results.get("report")
        shared = Path(rep.ref.get("dir") or Path(rep.ref["html"]).parent) if rep else None
        page: Path | None = None
        if shared is not None:
            from lt3d.reports.html import has_document, run_page_dir

            if has_document(shared):
                page = run_page_dir(self.store, self.run_id) / "report.html"
        reg = Registry(self.store)
        reg.finish_run(
            self.run_id, "failed" if error else "completed",
            dataset=ing.ref["dataset"] if ing else None,
            fingerprint=ing.ref["fingerprint"] if ing else None,
            calibrate_split=self.cfg.splits.calibrate, evaluate_split=self.cfg.splits.evaluate,
            detector_keys=dets or None, error=repr(error)[:2000] if error else None,
            report_path=str(page) if page else rep.ref["html"] if rep else None)
        if page is None or shared is None:
            return
        from lt3d.io import faults
        from lt3d.reports.html import write_run_report

        faults.SLOT[0] = "finish"  # the run's end, after its last stage
        try:
            write_run_report(self.store, self.run_id, shared, page.parent)
        except (LT3DError, OSError, ValueError) as exc:
            if error is not None:  # the run failed already: keep that error
                log.error("run %s: its report page could not be written: %s", self.run_id, exc)
                return
            reg.finish_run(self.run_id, "failed",
                           error=f"report page {page}: {exc!r}"[:2000])
            raise

    def table(self, preset: str | None = None) -> list[dict[str, Any]]:
        """The method table: one row per method with its headline figures under ``preset``."""
        preset = preset or self.cfg.evaluation.presets[0]
        rows = []
        for r in self.results.values():
            if r.stage == "evaluate" and r.ref["preset"] == preset:
                rows.append({"method": r.ref["method"], **r.ref["headline"]})
        order = {m: i for i, m in enumerate(self.cfg.fusion.methods)}
        return sorted(rows, key=lambda row: order.get(str(row["method"]), 99))


def _check_failure(result: CheckResult, config: str, most: int = 3) -> str:
    """One failed check as text: its rows, the entries or dataset they are in, and the fix.

    The fix is the check's own ``fix`` column where it has one, else removing the entry (a
    re-run computes it again) or re-ingesting the dataset.
    """
    rows = result.rows
    text = f"{result.name}: {result.num_rows} rows"
    names = rows.column_names
    if "detector_key" in names:
        keys = sorted({str(k) for k in rows.column("detector_key").to_pylist()})
        domains: dict[str, str] = {}
        if "score_domain" in names:
            for k, d in zip(rows.column("detector_key").to_pylist(),
                            rows.column("score_domain").to_pylist(), strict=True):
                domains.setdefault(str(k), str(d))
        shown = [f"{k} (score_domain {domains[k]})" if k in domains else k for k in keys[:most]]
        text += f" in entr{'y' if len(keys) == 1 else 'ies'} {', '.join(shown)}"
        text += f" and {len(keys) - most} more" if len(keys) > most else ""
        if "fix" in names:
            fixes = list(dict.fromkeys(str(f) for f in rows.column("fix").to_pylist()))
        else:
            fixes = [f"lt3d detections rm {k} (a re-run computes it again)" for k in keys]
        text += "; fix: " + "; ".join(fixes[:most]) + (" ..." if len(fixes) > most else "")
    elif "dataset" in names:
        datasets = sorted({str(d) for d in rows.column("dataset").to_pylist()})
        text += f" in dataset {', '.join(datasets)}; fix: ingest it again " \
                f"(lt3d benchmark {config} --force ingest)"
    return text


SceneMap = Callable[[Callable[[str], str], list[str]], Iterable[str]]

#: Tasks per fanned-out step and worker when the user gives no ``--scenes-per-task``: enough to
#: balance scenes of uneven cost over the workers, few enough that the per-task overhead
#: (Prefect's task runs, Dask's scheduling, the worker's imports) stays small against the work.
TASKS_PER_WORKER = 4


def scenes_per_task(n_scenes: int, workers: int, per_task: int = 0) -> int:
    """Scenes each fanned-out task computes.

    ``per_task`` when given, else about ``TASKS_PER_WORKER`` tasks per worker:
    ``ceil(n / (workers * TASKS_PER_WORKER))``, at least 1.
    """
    if per_task > 0:
        return per_task
    return max(1, -(-n_scenes // (max(1, workers) * TASKS_PER_WORKER)))


def scene_batches(scenes: Sequence[str], per_task: int) -> list[list[str]]:
    """``scenes`` in consecutive batches of ``per_task`` (the last may be smaller)."""
    k = max(1, per_task)
    return [list(scenes[i : i + k]) for i in range(0, len(scenes), k)]


@dataclass(frozen=True)
class ProcessSceneMap:
    """A :data:`SceneMap` over a pool of local worker processes (``--no-prefect --workers N``).

    Scenes go to the workers in batches (:func:`scenes_per_task`); the results come back in
    scene order. Every scene's computation is deterministic and written to its own staging
    file, so the outputs are the bytes of a sequential run.
    """

    workers: int
    per_task: int = 0

    def __call__(self, fn: Callable[[str], str], scenes: list[str]) -> Iterable[str]:
        """``fn`` of each scene, computed on the pool; the results in scene order."""
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        if self.workers <= 1 or len(scenes) <= 1:
            return [fn(s) for s in scenes]
        chunk = scenes_per_task(len(scenes), self.workers, self.per_task)
        # forkserver: the parent runs threads (the CLI's progress display, the signal guard).
        ctx = multiprocessing.get_context("forkserver")
        with ProcessPoolExecutor(min(self.workers, len(scenes)), mp_context=ctx) as pool:
            return list(pool.map(fn, scenes, chunksize=chunk))


@dataclass(frozen=True)
class _SceneCall:
    """One step's per-scene computation, as a picklable callable of the scene token."""

    fn: Callable[[Step, Mapping[str, StageResult], str, Store], str]
    step: Step
    upstream: Mapping[str, StageResult]
    store: Store

    def __call__(self, scene: str) -> str:
        return self.fn(self.step, self.upstream, scene, self.store)


def run_steps(run: BenchmarkRun, steps: Sequence[Step], *,
              scene_map: SceneMap | None = None,
              on_result: Callable[[StageResult], None] | None = None) -> None:
    """Run steps in order in this process; ``scene_map`` fans per-scene work out if given."""
    for stage, group in group_by_stage(steps):
        for step in group:
            t0 = time.perf_counter()
            scenes: list[str] = []
            if scene_map is not None and step.stage in SCENE_STAGES:
                list_scenes, one_scene = SCENE_STAGES[step.stage]
                up = {role: run.results[slot] for role, slot in step.needs.items()}
                scenes = list_scenes(step, up, run.store)
                if scenes:
                    list(scene_map(_SceneCall(one_scene, step, up, run.store), scenes))
            result = run_step(step, run.results, run.store, fanned_out=bool(scenes))
            result = replace(result, seconds=time.perf_counter() - t0)  # with the scenes' time
            run.record(result)
            if on_result is not None:
                on_result(result)
        run.check(stage)


def run_benchmark(cfg: BenchmarkConfig, store: Store | str | Path | None = None, *,
                  scene_map: SceneMap | None = None,
                  on_result: Callable[[StageResult], None] | None = None,
                  force: Sequence[str] = (), run_id: str | None = None) -> BenchmarkRun:
    """Run a whole benchmark in this process (no Prefect); return the finished run.

    ``force``: stages or steps (``calibrate``, ``detect:lidar:mini_val``, ``all``) recomputed
    even when their artifacts are stored. ``run_id``: the id to register the run under.
    """
    st = store if isinstance(store, Store) else Store(store)
    run = BenchmarkRun.start(cfg, st, run_id, force=force)
    try:
        run_steps(run, run.steps(), scene_map=scene_map, on_result=on_result)
    except BaseException as exc:
        run.finish(exc)
        raise
    run.finish()
    return run
