"""The evaluation stage: a submission against a dataset split under a preset."""

from __future__ import annotations

import importlib
import logging
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa

from lt3d.errors import InputError
from lt3d.io.store import Store
from lt3d.metrics.gt import load_split_gt
from lt3d.metrics.outputs import check_output_dir, write_evaluation
from lt3d.metrics.presets import load_preset

if TYPE_CHECKING:
    from lt3d.metrics.evaluate import EvalResult

log = logging.getLogger(__name__)

#: The modules with the compiled kernels (numba and its compiler take ~0.5 s to start).
KERNEL_MODULES = ("lt3d.metrics.evaluate", "lt3d.metrics.inputs")


def _import_in_background(modules: tuple[str, ...]) -> threading.Thread | None:
    """Import ``modules`` in a thread (None if all are loaded): numba starts while the GT loads.

    The caller joins the thread, then imports the modules itself: an import that failed here
    raises there, with its own error.
    """
    missing = [m for m in modules if m not in sys.modules]
    if not missing:
        return None

    def target() -> None:
        for m in missing:
            try:
                importlib.import_module(m)
            except BaseException:  # the caller's own import raises it
                return

    thread = threading.Thread(target=target, name="lt3d-kernels", daemon=True)
    thread.start()
    return thread


def run_evaluate(
    submission: str | Path,
    dataset: str,
    split: str,
    preset: str,
    out_dir: str | Path | None = None,
    store: Store | str | Path | None = None,
    breakdowns: tuple[str, ...] = (),
    manifest: Mapping[str, Any] | None = None,
    *,
    per_box: bool = True,
) -> EvalResult:
    """Evaluate a submission JSON (or a cached detections key); write outputs to ``out_dir``.

    ``eval_time`` in the summary is the wall time from reading the split's GT and the
    submission to the metrics (the GT comes from the ingested store, so it is not re-parsed).
    In a process that has not loaded the compiled kernels yet, they are imported in a thread
    while the GT is read (numba's start, ~0.5 s, overlaps the read), so that part is counted.

    ``out_dir`` is replaced as a whole by the outputs (:func:`~lt3d.metrics.outputs.
    write_evaluation`): it must be absent, empty or an earlier evaluation's output; ``manifest``
    is committed with them as ``_manifest.json``. ``per_box=False`` leaves out the per-box
    tables (``eval_detections.parquet``, ``eval_gt.parquet``: the largest outputs, for SQL).

    When the split's GT has no box of the evaluated classes (or the filters keep none), the
    metrics say nothing: that is logged as a warning and listed under the summary's
    ``warnings`` key (absent when there is none; :func:`~lt3d.metrics.evaluate.gt_warnings`).
    """
    if out_dir is not None:
        check_output_dir(out_dir)  # before the work: a file or a user's folder is refused
    store = store if isinstance(store, Store) else Store(store)
    ds = store.open_dataset(dataset)
    p = load_preset(preset)
    kernels = _import_in_background(KERNEL_MODULES)
    t0 = time.perf_counter()
    try:
        gt = load_split_gt(ds, split, p)
    finally:
        if kernels is not None:
            kernels.join()
    from lt3d.metrics.evaluate import evaluate_boxes, gt_warnings
    from lt3d.metrics.inputs import boxes_from_detections, load_submission

    # Arrow's allocator keeps freed memory for reuse; hand it back between the big phases.
    pool = pa.default_memory_pool()
    pool.release_unused()
    from lt3d.detections.cache import DetectionCache

    cache = DetectionCache(store)
    if Path(submission).is_file() or not cache.has(str(submission)):
        sub = load_submission(submission, gt, p)
    else:  # a cached detections entry
        entry = cache.get(str(submission))
        if entry.table != "detections_3d":
            raise InputError(f"expected 3D detections, got {entry.table}",
                             record=str(submission), field="key")
        sub = boxes_from_detections(cache.open(str(submission)), gt, p, entry.taxonomy,
                                    f"detections cache entry {entry.key}")
    pool.release_unused()
    meta = sub.meta
    handover = [sub.boxes]
    del sub  # evaluate_boxes then holds the only reference and frees what it filters out
    res = evaluate_boxes(handover.pop(), gt, p)
    res.summary["eval_time"] = time.perf_counter() - t0
    res.summary["meta"] = meta
    res.summary["dataset"] = {"name": ds.name, "fingerprint": ds.fingerprint, "split": split}
    warnings = gt_warnings(gt, p, f"split {split!r} of dataset {ds.name!r}", res.gt_keep)
    for w in warnings:
        log.warning("%s", w)
    if warnings:
        res.summary["warnings"] = warnings
    if out_dir is not None:
        write_evaluation(res, gt, out_dir, breakdowns, manifest, per_box=per_box)
    return res
