"""2D detection mAP of a camera detector against the projected 3D GT (the paper's comparison)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from lt3d.io.store import Dataset
from lt3d.metrics.coco2d import coco_map_2d
from lt3d.metrics.gt2d import split_gt_2d
from lt3d.taxonomy import load_taxonomy


@dataclass(frozen=True)
class Eval2DResult:
    """COCO-style 2D AP per class (NaN where the class has no GT) and the means."""

    classes: tuple[str, ...]
    ap: dict[str, float]
    ap50: dict[str, float]
    num_gt: dict[str, int]
    map: float
    map50: float

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        return {"map": self.map, "map50": self.map50, "ap": self.ap, "ap50": self.ap50,
                "num_gt": self.num_gt}


def evaluate_2d(
    dataset: Dataset, split: str, detections: pa.Table, taxonomy: str = "nuscenes-lt3d"
) -> Eval2DResult:
    """COCO mAP (IoU 0.50:0.95) and AP50 of ``detections_2d`` rows against the split's 2D GT.

    Images are the key-frame camera records (``sample_data_token``); the GT is the split's 3D GT
    projected into every camera with the default projection (exact near-plane clipping, the
    in-image extent).
    """
    tax = load_taxonomy(taxonomy)
    gt = split_gt_2d(dataset, split, taxonomy=taxonomy)
    images = sorted(set(gt.column("sample_data_token").to_pylist())
                    | set(detections.column("sample_data_token").to_pylist()))
    image_id = {t: i for i, t in enumerate(images)}
    cls_id = {c: i for i, c in enumerate(tax.classes)}

    def arrays(t: pa.Table) -> tuple[Any, Any, Any]:
        img = np.array([image_id[x] for x in t.column("sample_data_token").to_pylist()], int)
        cls = np.array([cls_id[c] for c in t.column("class_name").to_pylist()], int)
        box = np.column_stack([np.asarray(t.column(c).to_numpy(), float)
                               for c in ("x1_px", "y1_px", "x2_px", "y2_px")]).reshape(-1, 4)
        return img, cls, box

    gi, gc, gb = arrays(gt)
    di, dc, db = arrays(detections)
    res = coco_map_2d(gi, gc, gb, di, dc, np.asarray(detections.column("score").to_numpy(),
                                                    float), db, len(tax.classes))
    ap = {c: float(res.ap[k]) for k, c in enumerate(tax.classes)}
    ap50 = {c: float(res.ap50[k]) for k, c in enumerate(tax.classes)}
    num_gt = {c: int(res.num_gt[k]) for k, c in enumerate(tax.classes)}
    return Eval2DResult(tax.classes, ap, ap50, num_gt, float(res.map), float(res.map50))
