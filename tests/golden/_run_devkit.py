"""Devkit side of tests/golden/gen_nuscenes_golden.py: run the real nuScenes evaluation.

Runs in the devkit venv (``bench/.venv-devkit/bin/python``, nuscenes-devkit 1.2.0, numpy<2), never
in the project venv. Reads a job file (JSON) written by the generator:

    {"eval_set": "mini_val", "version": "v1.0-mini",
     "jobs": [{"kind": "eval", "dataroot": D, "submission": S, "out": DIR},
              {"kind": "bad", "dataroot": D, "submission": S, "error_file": F, "label": L}]}

``eval`` jobs write to ``DIR`` the devkit's ``metrics_summary.json`` and ``metrics_details.json``
(the bytes the devkit wrote, copied from a scratch folder) and ``devkit_counts.json`` (GT and
prediction counts per class after the devkit's loaders and filters, with the dropped boxes of each
sample and the reason). ``bad`` jobs run the same evaluation on a submission the devkit should
refuse and write to ``F`` the exception (type, message, where it was raised) or, if the devkit
accepts the submission, ``ACCEPTED`` with the headline numbers.

    bench/.venv-devkit/bin/python tests/golden/_run_devkit.py JOBS.json
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import tempfile
import traceback
from importlib.metadata import version
from pathlib import Path
from typing import Any

from nuscenes import NuScenes
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.common.loaders import (
    add_center_dist,
    filter_eval_boxes,
    load_gt,
    load_prediction,
)
from nuscenes.eval.detection.data_classes import DetectionBox, DetectionConfig
from nuscenes.eval.detection.evaluate import DetectionEval
from nuscenes.eval.detection.utils import category_to_detection_name

CONFIG_NAME = "detection_cvpr_2019"
REASONS = ("range", "points", "bike_rack")


def quiet() -> contextlib.ExitStack:
    """Silence the devkit's prints and tqdm bars."""
    stack = contextlib.ExitStack()
    stack.enter_context(contextlib.redirect_stdout(io.StringIO()))
    stack.enter_context(contextlib.redirect_stderr(io.StringIO()))
    return stack


def run_eval(
    nusc: NuScenes, cfg: DetectionConfig, submission: str, eval_set: str
) -> dict[str, bytes]:
    """The devkit's own evaluation; returns the bytes of the two JSON files it writes."""
    with tempfile.TemporaryDirectory(prefix="lt3d-devkit-") as tmp:
        with quiet():
            evaluator = DetectionEval(
                nusc,
                config=cfg,
                result_path=submission,
                eval_set=eval_set,
                output_dir=tmp,
                verbose=False,
            )
            evaluator.main(plot_examples=0, render_curves=False)
        return {
            name: (Path(tmp) / name).read_bytes()
            for name in ("metrics_summary.json", "metrics_details.json")
        }


def class_counts(boxes: list[DetectionBox], classes: list[str]) -> dict[str, int]:
    counts = dict.fromkeys(classes, 0)
    for box in boxes:
        counts[box.detection_name] += 1
    return counts


def devkit_counts(
    nusc: NuScenes, cfg: DetectionConfig, submission: str, eval_set: str
) -> dict[str, Any]:
    """GT and prediction counts after the devkit's loaders and filters, per class and per sample."""
    classes = list(cfg.class_names)
    with quiet():
        pred, _meta = load_prediction(submission, cfg.max_boxes_per_sample, DetectionBox)
        gt = load_gt(nusc, eval_set, DetectionBox)

    # Identify the boxes before filtering: GT by annotation token, predictions by list index.
    gt_token: dict[int, str] = {}
    for sample_token in gt.sample_tokens:
        anns = [
            ann
            for ann in nusc.get("sample", sample_token)["anns"]
            if category_to_detection_name(nusc.get("sample_annotation", ann)["category_name"])
            is not None
        ]
        assert len(anns) == len(gt[sample_token])
        for ann, box in zip(anns, gt[sample_token], strict=True):
            gt_token[id(box)] = ann
    pred_index = {id(box): i for st in pred.sample_tokens for i, box in enumerate(pred[st])}

    loaded: dict[str, dict[str, list[DetectionBox]]] = {}
    per_side: dict[str, Any] = {}
    for side, boxes in (("gt", gt), ("pred", pred)):
        add_center_dist(nusc, boxes)
        loaded[side] = {st: list(boxes[st]) for st in boxes.sample_tokens}
        with quiet():
            filtered: EvalBoxes = filter_eval_boxes(nusc, boxes, cfg.class_range)
        kept = {id(box) for st in filtered.sample_tokens for box in filtered[st]}
        status: dict[int, str] = {}
        for sample_boxes in loaded[side].values():
            for box in sample_boxes:
                in_range = bool(box.ego_dist < cfg.class_range[box.detection_name])
                has_pts = box.num_pts != 0
                if id(box) in kept:
                    assert in_range and has_pts
                    status[id(box)] = "kept"
                elif not in_range:
                    status[id(box)] = "range"
                elif not has_pts:
                    status[id(box)] = "points"
                else:
                    status[id(box)] = "bike_rack"
        all_loaded = [box for st in loaded[side] for box in loaded[side][st]]
        summary: dict[str, Any] = {"loaded": class_counts(all_loaded, classes)}
        for reason in REASONS:
            summary[f"dropped_{reason}"] = class_counts(
                [b for b in all_loaded if status[id(b)] == reason], classes
            )
        summary["evaluated"] = class_counts(
            [b for b in all_loaded if status[id(b)] == "kept"], classes
        )
        summary["total_loaded"] = len(all_loaded)
        summary["total_evaluated"] = sum(summary["evaluated"].values())
        per_side[side] = (summary, status)

    samples = []
    for st in gt.sample_tokens:
        row: dict[str, Any] = {"sample_token": st}
        for side, ident in (("gt", gt_token), ("pred", pred_index)):
            status = per_side[side][1]
            boxes = loaded[side].get(st, [])
            row[f"{side}_loaded"] = len(boxes)
            row[f"{side}_evaluated"] = sum(status[id(b)] == "kept" for b in boxes)
            dropped: dict[str, list[Any]] = {}
            for reason in REASONS:
                hits = [ident[id(b)] for b in boxes if status[id(b)] == reason]
                if hits:
                    dropped[reason] = hits
            row[f"{side}_dropped"] = dropped
        samples.append(row)

    return {
        "devkit": f"nuscenes-devkit {version('nuscenes-devkit')}",
        "config": CONFIG_NAME,
        "eval_set": eval_set,
        "note": (
            "after load_gt/load_prediction, add_center_dist and filter_eval_boxes; "
            "dropped reasons: range (not ego_dist < class_range), points (num_pts == 0), "
            "bike_rack (bicycle/motorcycle centre inside a static_object.bicycle_rack box); "
            "gt_dropped lists sample_annotation tokens, pred_dropped lists indices into the "
            "submission's list of that sample; samples in the devkit's GT order (sample table)"
        ),
        "n_split_samples": len(gt.sample_tokens),
        "n_prediction_samples": len(pred.sample_tokens),
        "classes": classes,
        "gt_filtered": per_side["gt"][0]["evaluated"],
        "pred_filtered": per_side["pred"][0]["evaluated"],
        "gt": per_side["gt"][0],
        "pred": per_side["pred"][0],
        "samples": samples,
    }


def where_raised(exc: BaseException) -> str:
    """The innermost frame of the traceback that lies in the devkit (or the innermost at all)."""
    frames = traceback.extract_tb(exc.__traceback__)
    chosen = frames[-1] if frames else None
    for frame in frames:
        parts = Path(frame.filename).parts
        if "nuscenes" in parts:
            chosen = frame
    if chosen is None:
        return "?"
    parts = Path(chosen.filename).parts
    name = "/".join(parts[parts.index("nuscenes") :]) if "nuscenes" in parts else parts[-1]
    return f"{name}:{chosen.lineno} in {chosen.name}"


def run_bad(nusc: NuScenes, cfg: DetectionConfig, job: dict[str, Any], eval_set: str) -> str:
    devkit = f"nuscenes-devkit {version('nuscenes-devkit')}"
    lines = [
        f"devkit: {devkit} ({CONFIG_NAME}, eval_set={eval_set})",
        f"case: {job['label']}",
        f"dataset: {job['dataset_label']}",
    ]
    try:
        files = run_eval(nusc, cfg, job["submission"], eval_set)
    except Exception as exc:
        lines += [
            "result: REJECTED",
            f"exception: {type(exc).__name__}",
            f"message: {exc}",
            f"raised_at: {where_raised(exc)}",
        ]
    else:
        summary = json.loads(files["metrics_summary.json"])
        lines += [
            "result: ACCEPTED (the devkit evaluates this submission without an error)",
            f"mean_ap: {summary['mean_ap']!r}",
            f"nd_score: {summary['nd_score']!r}",
        ]
        lines += [f"tp_errors.{k}: {v!r}" for k, v in summary["tp_errors"].items()]
    if job.get("note"):
        lines.append(f"note: {job['note']}")
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    spec = json.loads(Path(argv[1]).read_text())
    eval_set = spec["eval_set"]
    cfg = config_factory(CONFIG_NAME)
    cache: dict[str, NuScenes] = {}
    for job in spec["jobs"]:
        dataroot = job["dataroot"]
        if dataroot not in cache:
            cache[dataroot] = NuScenes(version=spec["version"], dataroot=dataroot, verbose=False)
        nusc = cache[dataroot]
        if job["kind"] == "eval":
            out = Path(job["out"])
            out.mkdir(parents=True, exist_ok=True)
            for name, data in run_eval(nusc, cfg, job["submission"], eval_set).items():
                (out / name).write_bytes(data)
            counts = devkit_counts(nusc, cfg, job["submission"], eval_set)
            (out / "devkit_counts.json").write_text(json.dumps(counts, indent=1) + "\n")
            print(f"devkit: evaluated {job['submission']}", flush=True)
        elif job["kind"] == "bad":
            Path(job["error_file"]).write_text(run_bad(nusc, cfg, job, eval_set))
            print(f"devkit: ran bad submission {job['submission']}", flush=True)
        else:
            raise ValueError(f"unknown job kind {job['kind']!r}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
