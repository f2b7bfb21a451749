"""Run av2 0.3.4's ``evaluate_hierarchy`` on the golden cases (inside bench/.venv-av2-0.3.4).

Called by gen_av2_hierarchy_golden.py as ``_run_av2_hierarchy.py CASES_DIR``: for each
``CASES_DIR/<case>/`` with ``case.json``, ``dts.feather`` and ``gts.feather`` it calls
``av2.evaluation.detection.eval.evaluate_hierarchy(dts, gts, DetectionCfg(...), n_jobs=1)`` with
LT3D's configuration (``max_range_m=50``; ``dataset_dir`` = the case's ``dataset_dir`` when ROI
filtering is on, else ``eval_only_roi_instances=False``) and writes

* ``upstream.json``: ``{"LCA0": {category: value}, "LCA1": ..., "LCA2": ...}`` from the returned
  ``LCA=0`` / ``LCA=1`` / ``LCA=2`` columns, or ``{"error": type, "message": ...}`` if it raised;
  plus ``"argsort"``: per category, the number of detections ``accumulate_hierarchy`` received
  and the sha256 of its ``np.argsort(-scores)`` (int64 bytes), recorded by wrapping the module
  attribute ``evaluate_hierarchy`` looks up at call time (the identity case's tie order);
* ``upstream_roi.json`` (ROI cases): ``{"dts": [0/1 per input row], "gts": [...]}``, av2's own
  ``compute_objects_in_roi_mask`` of every row with its sweep's map and pose.

Only ``GroundHeightLayer.from_file`` is replaced (it loads the ground-height raster, which the
ROI test never reads and which tests/fixtures does not hold, for size); everything else is av2's
own code. The module also writes ``lca_sets.json`` (av2's ``HIERARCHY`` / ``LCA`` constants as
each category's LCA 0 / 1 / 2 sets) next to the cases.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import av2.evaluation.detection.eval as av2_eval
import av2.map.map_api as map_api
import numpy as np
import pandas as pd
from av2.evaluation.detection.constants import HIERARCHY, LCA
from av2.evaluation.detection.utils import (
    DetectionCfg,
    compute_objects_in_roi_mask,
    load_mapped_avm_and_egoposes,
)
from av2.structures.cuboid import ORDERED_CUBOID_COL_NAMES


def _no_ground_height(cls: object, log_map_dirpath: object) -> None:
    return None


def _roi_masks(dts: pd.DataFrame, gts: pd.DataFrame, dataset_dir: Path) -> dict[str, list[int]]:
    logs = sorted(set(gts["log_id"]) | set(dts["log_id"]))
    avms, poses = load_mapped_avm_and_egoposes(logs, dataset_dir)
    out: dict[str, list[int]] = {}
    for key, df in (("dts", dts), ("gts", gts)):
        mask = np.zeros(len(df), dtype=bool)
        for (log, ts), idx in df.groupby(["log_id", "timestamp_ns"]).indices.items():
            cub = df.iloc[idx][list(ORDERED_CUBOID_COL_NAMES)].to_numpy().astype(np.float64)
            mask[idx] = compute_objects_in_roi_mask(cub, poses[log][int(ts)], avms[log])
        out[key] = mask.astype(int).tolist()
    return out


def main(root: Path) -> None:
    map_api.GroundHeightLayer.from_file = classmethod(_no_ground_height)  # type: ignore[assignment]
    orders: dict[str, list[object]] = {}
    original = av2_eval.accumulate_hierarchy

    def recording(*args: Any) -> Any:
        dts, dts_cats, cat = args[0], args[2], args[6]
        keep = np.array([bool(c == cat) for c in dts_cats], dtype=bool)
        scores = dts[keep][..., -1] if len(keep) else np.zeros(0)
        perm = np.argsort(-scores).astype(np.int64)
        orders[cat] = [len(scores), hashlib.sha256(perm.tobytes()).hexdigest()]
        return original(*args)

    av2_eval.accumulate_hierarchy = recording
    sets = {}
    for cat in HIERARCHY["FINEGRAIN"]:
        i = HIERARCHY["FINEGRAIN"].index(cat)
        sets[cat] = {f"LCA{k}": sorted(set(LCA[HIERARCHY[level][i]]))
                     for k, level in enumerate(HIERARCHY)}
    (root / "lca_sets.json").write_text(json.dumps(sets, indent=1, sort_keys=True) + "\n")
    for case_dir in sorted(p for p in root.iterdir() if (p / "case.json").is_file()):
        case = json.loads((case_dir / "case.json").read_text())
        inputs = case_dir / case["inputs"]
        dts = pd.read_feather(inputs / "dts.feather")
        gts = pd.read_feather(inputs / "gts.feather")
        kw: dict[str, Any] = {"max_range_m": float(case["max_range_m"])}
        if case["roi"]:
            kw["dataset_dir"] = (case_dir / case["dataset_dir"]).resolve()
            (case_dir / "upstream_roi.json").write_text(
                json.dumps(_roi_masks(dts, gts, kw["dataset_dir"])) + "\n")
        else:
            kw["eval_only_roi_instances"] = False
        orders.clear()
        try:
            table = av2_eval.evaluate_hierarchy(dts, gts, DetectionCfg(**kw), n_jobs=1)
        except Exception as exc:  # recorded as the case's outcome
            doc: dict[str, Any] = {"error": type(exc).__name__, "message": str(exc)}
            print(f"{case_dir.name}: {type(exc).__name__}: {exc}")
        else:
            doc = {f"LCA{k}": {str(c): float(table.loc[c, col]) for c in table.index}
                   for k, col in enumerate(table.columns)}
            doc["argsort"] = dict(sorted(orders.items()))
            means = {k: round(float(np.mean(list(doc[k].values()))), 4) for k in doc
                     if k.startswith("LCA")}
            print(f"{case_dir.name}: mean {means}")
        (case_dir / "upstream.json").write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
