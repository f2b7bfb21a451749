"""Run av2 0.3.6's detection evaluation on the golden cases (inside bench/.venv-av2-0.3.6).

Called by gen_av2_golden.py as ``_run_av2.py CASES_DIR``: for each ``CASES_DIR/<case>/`` with
``case.json``, ``dts.feather`` and ``gts.feather``, and each variant ``noroi`` (ROI filtering
off) and ``roi`` (on, ``dataset_dir`` the case's), it calls
``av2.evaluation.detection.eval.evaluate(dts, gts, DetectionCfg(...), n_jobs=1)`` as a user
would (the case's ``cfg`` entries passed to ``DetectionCfg``) and writes

* ``<variant>_metrics.json`` (or, where av2 raises, ``{"error", "message"}``): the returned
  (rounded) table, and the unrounded table: the
  ``summarize_metrics`` result ``evaluate`` computes (recorded by wrapping that module
  attribute, which ``evaluate`` looks up at call time) with ``AVERAGE_METRICS = .mean()``
  appended as ``evaluate`` does before it rounds;
* ``<variant>_dts.feather`` / ``<variant>_gts.feather``: the returned per-box tables' metric columns
  (``evaluate`` returns them sorted by (log_id, timestamp_ns, category); the input row number
  is kept in column ``row``).

Only ``GroundHeightLayer.from_file`` is replaced (it loads the ground-height raster, which the
ROI test never reads and which is not copied into tests/fixtures for size); everything else is
av2's own code.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import av2.evaluation.detection.eval as av2_eval
import av2.map.map_api as map_api
import pandas as pd
from av2.evaluation.detection.utils import DetectionCfg


def _no_ground_height(cls: object, log_map_dirpath: object) -> None:
    return None


def _table(df: pd.DataFrame) -> dict[str, dict[str, float]]:
    return {str(i): {str(c): float(df.loc[i, c]) for c in df.columns} for i in df.index}


def main(root: Path) -> None:
    map_api.GroundHeightLayer.from_file = classmethod(_no_ground_height)  # type: ignore[assignment]
    recorded: list[pd.DataFrame] = []
    original = av2_eval.summarize_metrics

    def recording(dts: pd.DataFrame, gts: pd.DataFrame, cfg: DetectionCfg) -> pd.DataFrame:
        out = original(dts, gts, cfg)
        recorded.append(out.copy())
        return out

    av2_eval.summarize_metrics = recording
    for case_dir in sorted(p for p in root.iterdir() if (p / "case.json").is_file()):
        case = json.loads((case_dir / "case.json").read_text())
        for variant in ("noroi", "roi"):
            run_case(case_dir, case, variant, recorded)
    if len(sys.argv) > 2:
        roi_rasters(Path(sys.argv[2]), root / "roi_rasters.json")


def roi_rasters(dataset_dir: Path, out: Path) -> None:
    """av2's ROI raster of each log of ``dataset_dir``: shape, Sim(2) t, cells in ROI, SHA-256."""
    import hashlib

    import numpy as np
    from av2.map.map_api import ArgoverseStaticMap

    doc = {}
    for log_dir in sorted(p for p in dataset_dir.iterdir() if (p / "map").is_dir()):
        avm = ArgoverseStaticMap.from_map_dir(log_dir / "map", build_raster=True)
        roi, sim2 = avm.get_rasterized_roi()
        doc[log_dir.name] = {
            "shape": list(roi.shape), "sim2_t": [float(x) for x in sim2.translation],
            "sim2_s": float(sim2.scale), "cells_in_roi": int(roi.sum()),
            "sha256": hashlib.sha256(np.ascontiguousarray(roi).tobytes()).hexdigest(),
        }
    out.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    print(f"ROI rasters of {len(doc)} logs -> {out.name}")


def run_case(case_dir: Path, case: dict[str, object], variant: str,
             recorded: list[pd.DataFrame]) -> None:
    """Evaluate one case with ROI filtering off (``noroi``) or on (``roi``)."""
    dts = pd.read_feather(case_dir / "dts.feather")
    gts = pd.read_feather(case_dir / "gts.feather")
    dts["row"] = range(len(dts))
    gts["row"] = range(len(gts))
    kw: dict[str, object] = dict(case.get("cfg", {}))  # type: ignore[call-overload]
    if variant == "roi":
        kw["dataset_dir"] = (case_dir / str(case["dataset_dir"])).resolve()
    else:
        kw["eval_only_roi_instances"] = False
    cfg = DetectionCfg(**kw)  # type: ignore[arg-type]
    recorded.clear()
    name = f"{case_dir.name}/{variant}"
    try:
        out_dts, out_gts, metrics = av2_eval.evaluate(dts, gts, cfg, n_jobs=1)
    except Exception as exc:  # recorded as the case's outcome
        (case_dir / f"{variant}_metrics.json").write_text(json.dumps(
            {"error": type(exc).__name__, "message": str(exc)}, indent=1) + "\n")
        print(f"{name}: {type(exc).__name__}: {exc}")
        return
    unrounded = recorded[0]
    unrounded.loc["AVERAGE_METRICS"] = unrounded.mean()
    (case_dir / f"{variant}_metrics.json").write_text(json.dumps(
        {"unrounded": _table(unrounded), "rounded": _table(metrics)}, indent=1) + "\n")
    cols = ["row", *[c for c in out_dts.columns if not isinstance(c, str)],
            "ATE", "ASE", "AOE", "is_evaluated"]
    for df, which in ((out_dts, "dts"), (out_gts, "gts")):
        keep = df[cols].copy()
        keep.columns = [c if isinstance(c, str) else f"t_{c}" for c in keep.columns]
        keep.reset_index(drop=True).to_feather(case_dir / f"{variant}_{which}.feather",
                                               compression="zstd")
    avg = metrics.loc["AVERAGE_METRICS"]
    print(f"{name}: AP {avg['AP']} CDS {avg['CDS']}")

if __name__ == "__main__":
    main(Path(sys.argv[1]))  # optional argv[2]: the dataset_dir whose ROI rasters to record
