"""The evaluation stage: a submission against a dataset split under a preset."""

from __future__ import annotations

import time
from pathlib import Path

from lt3d.io.store import Store
from lt3d.metrics.evaluate import EvalResult, evaluate_boxes
from lt3d.metrics.inputs import load_split_gt, load_submission
from lt3d.metrics.outputs import write_evaluation
from lt3d.metrics.presets import load_preset


def run_evaluate(
    submission: str | Path,
    dataset: str,
    split: str,
    preset: str,
    out_dir: str | Path | None = None,
    store: Store | str | Path | None = None,
    breakdowns: tuple[str, ...] = (),
) -> EvalResult:
    """Evaluate a nuScenes submission JSON; write the outputs to ``out_dir`` if given.

    ``eval_time`` in the summary is the wall time from reading the submission to the metrics
    (the GT comes from the ingested store, so it is not re-parsed).
    """
    store = store if isinstance(store, Store) else Store(store)
    ds = store.open_dataset(dataset)
    p = load_preset(preset)
    t0 = time.perf_counter()
    gt = load_split_gt(ds, split, p)
    sub = load_submission(submission, gt, p)
    res = evaluate_boxes(sub.boxes, gt, p)
    res.summary["eval_time"] = time.perf_counter() - t0
    res.summary["meta"] = sub.meta
    res.summary["dataset"] = {"name": ds.name, "fingerprint": ds.fingerprint, "split": split}
    if out_dir is not None:
        write_evaluation(res, gt, out_dir, breakdowns)
    return res
