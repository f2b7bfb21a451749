"""The ablation of each fusion step (the paper's table, lt3d_reference.md sections 8 and 9).

Rows, each evaluated in memory under the ``lt3d`` preset on the same split:

1. ``LiDAR only``: the LiDAR detections as they are (``lidar-only``).
2. ``+ MMF``: multimodal filtering with the camera-3D detections (``mmf`` preset).
3. ``+ MMLF``: the paper's late-fusion rules with the preset's uncalibrated values (``mmlf``:
   tau = 1, i.e. the detectors' own scores, p = 0.1 for every class, w = 0.4).
4. ``+ calibration``: ``mmlf`` with the calibrated temperatures ``tau_2d`` and the tuned ``w`` of
   :func:`lt3d.fusion.calibrate.calibrate`, the prior left at the preset's 0.1.
5. ``+ probabilistic fusion``: the full calibrated ``mmlf``: the calibrated temperatures, ``w``
   and the per-class priors p(c).

Like the paper's, the rows after MMF are not stacked on MMF: each fusion starts from the LiDAR
detections. Rows 4 and 5 are tuned on the evaluated split (the paper tunes on val and reports
val), so they are optimistic estimates of what the calibration gives on unseen data.

:func:`matching_grid` is the paper's second analysis, camera detector (2D or 3D) by matching
(image plane or 3D), each cell fused from the LiDAR detections with the presets' uncalibrated
values and evaluated like the rows above:

* 2D detector, image-plane IoU: ``mmlf``;
* 2D detector, 3D centre distance: ``mmlf-3d`` (2D boxes inflated with the key-frame LiDAR
  points);
* 3D detector, 3D centre distance: ``mmlf-3d`` with the camera-3D boxes' own centres instead of
  inflated ones (each box taking part in every camera it projects into);
* 3D detector, image plane: ``mmlf`` on the camera-3D boxes projected into each camera as 2D
  boxes (:func:`lt3d.fusion.camera3d.camera_3d_as_2d`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import pyarrow.compute as pc

from lt3d.errors import InputError
from lt3d.fusion.api import fuse
from lt3d.fusion.calibrate import calibrate, load_inputs
from lt3d.fusion.camera3d import camera_3d_as_2d
from lt3d.fusion.points import LIDAR_CHANNEL, load_points
from lt3d.io.store import Store

ROW_NAMES = ("LiDAR only", "+ MMF", "+ MMLF", "+ calibration", "+ probabilistic fusion")


@dataclass(frozen=True)
class AblationRow:
    """One row of the ablation table (mAP values in [0, 1]).

    Attributes:
        name: the row (:data:`ROW_NAMES`).
        method: the fusion preset.
        params: overrides of the preset.
        all: mean LCA0 AP over all classes.
        many: over the Many classes.
        medium: over the Medium classes.
        few: over the Few classes.
        map_h_lca1: hierarchical mAP at LCA 1 (All).
        map_h_lca2: hierarchical mAP at LCA 2 (All).
        nds: the NDS over the preset's classes.
    """

    name: str
    method: str
    params: Mapping[str, Any]
    all: float
    many: float
    medium: float
    few: float
    map_h_lca1: float
    map_h_lca2: float
    nds: float

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly."""
        return asdict(self)

    def numbers(self) -> tuple[float, ...]:
        """The metrics, in table order (All, Many, Medium, Few, LCA1, LCA2, NDS)."""
        return (self.all, self.many, self.medium, self.few, self.map_h_lca1, self.map_h_lca2,
                self.nds)


def _row(name: str, method: str, params: Mapping[str, Any], summary: Mapping[str, Any]
         ) -> AblationRow:
    g = summary["groups"]
    return AblationRow(
        name=name,
        method=method,
        params=dict(params),
        all=float(g["All"]["LCA0"]),
        many=float(g["Many"]["LCA0"]),
        medium=float(g["Medium"]["LCA0"]),
        few=float(g["Few"]["LCA0"]),
        map_h_lca1=float(g["All"]["LCA1"]),
        map_h_lca2=float(g["All"]["LCA2"]),
        nds=float(summary["nd_score"]),
    )


def ablate(
    dataset: str,
    split: str,
    lidar: str,
    camera_2d: str,
    camera_3d: str,
    store: Store | str | Path | None = None,
    *,
    train_split: str = "mini_train",
    grid: Mapping[str, Any] | None = None,
) -> list[AblationRow]:
    """The five ablation rows (module docstring) on ``split``.

    Args:
        dataset: the dataset.
        split: the evaluated (and tuned) split.
        lidar: cache key of the LiDAR 3D detections.
        camera_2d: cache key of the 2D detections.
        camera_3d: cache key of the camera-3D detections (for MMF).
        store: the store.
        train_split: the split whose counts order the calibration's classes.
        grid: the calibration grid (default: the shipped temperature grid).

    Returns:
        The rows in :data:`ROW_NAMES` order.

    Raises:
        InputError: a camera key of the wrong kind.
        UnknownName: an unknown dataset or key.
    """
    st = store if isinstance(store, Store) else Store(store)
    inputs = load_inputs(dataset, split, lidar, camera_2d, st)
    mmf_inputs = load_inputs(dataset, split, lidar, camera_3d, st)
    if mmf_inputs.camera_entry is None or mmf_inputs.camera_entry.table != "detections_3d":
        raise InputError("expected camera 3D detections for MMF", record=camera_3d,
                         field="camera_3d")
    cal = calibrate("mmlf", dataset, split, lidar, camera_2d, st, grid=grid,
                    train_split=train_split, inputs=inputs)
    tuned = cal.params
    no_prior = {k: v for k, v in tuned.items() if k != "prior"}
    rows = [
        _row(ROW_NAMES[0], "lidar-only", {}, inputs.evaluate(inputs.lidar).summary),
        _row(ROW_NAMES[1], "mmf", {},
             mmf_inputs.evaluate(mmf_inputs.fuse("mmf", None)).summary),
    ]
    for name, params in ((ROW_NAMES[2], {}), (ROW_NAMES[3], no_prior), (ROW_NAMES[4], tuned)):
        rows.append(_row(name, "mmlf", params, inputs.evaluate(inputs.fuse("mmlf", params))
                         .summary))
    return rows


def format_table(rows: list[AblationRow]) -> str:
    """The rows as a Markdown table (mAP in percent)."""
    head = "| method | All | Many | Medium | Few | mAP_H LCA1 | mAP_H LCA2 | NDS |"
    lines = [head, "|---|" + "---|" * 7]
    for r in rows:
        cells = [f"{100 * x:.1f}" if math.isfinite(x) else "n/a" for x in r.numbers()]
        lines.append(f"| {r.name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


#: The grid's cells: (camera detector, matching, how the cell is fused).
GRID_CELLS = (
    ("2D", "image-plane IoU", "mmlf"),
    ("2D", "3D centre distance", "mmlf-3d"),
    ("3D", "3D centre distance", "mmlf-3d (camera-3D centres)"),
    ("3D", "image-plane IoU", "mmlf (camera-3D boxes projected)"),
)


@dataclass(frozen=True)
class GridRow:
    """One cell of the matching grid (mAP values in [0, 1]).

    Attributes:
        detector: the camera detector, ``2D`` or ``3D``.
        matching: ``image-plane IoU`` or ``3D centre distance``.
        method: how the cell is fused (:data:`GRID_CELLS`).
        all: mean LCA0 AP over all classes.
        many: over the Many classes.
        medium: over the Medium classes.
        few: over the Few classes.
    """

    detector: str
    matching: str
    method: str
    all: float
    many: float
    medium: float
    few: float

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly."""
        return asdict(self)

    def numbers(self) -> tuple[float, ...]:
        """All, Many, Medium, Few."""
        return (self.all, self.many, self.medium, self.few)


def matching_grid(
    dataset: str,
    split: str,
    lidar: str,
    camera_2d: str,
    camera_3d: str,
    store: Store | str | Path | None = None,
) -> list[GridRow]:
    """The camera detector x matching grid (module docstring) on ``split``.

    Args:
        dataset: the dataset.
        split: the evaluated split.
        lidar: cache key of the LiDAR 3D detections.
        camera_2d: cache key of the 2D detections.
        camera_3d: cache key of the camera-3D detections.
        store: the store.

    Returns:
        The cells in :data:`GRID_CELLS` order.

    Raises:
        InputError: a camera key of the wrong kind; a sample without its LIDAR_TOP row or
            point file.
        UnknownName: an unknown dataset or key.
    """
    st = store if isinstance(store, Store) else Store(store)
    inputs = load_inputs(dataset, split, lidar, camera_2d, st)
    if inputs.camera_entry is None or inputs.camera_entry.table != "detections_2d":
        raise InputError("expected 2D detections", record=camera_2d, field="camera_2d")
    cam3 = load_inputs(dataset, split, lidar, camera_3d, st)
    if cam3.camera_entry is None or cam3.camera_entry.table != "detections_3d":
        raise InputError("expected camera 3D detections", record=camera_3d, field="camera_3d")
    assert inputs.camera is not None and cam3.camera is not None
    samples = inputs.lidar.column("sample_token").unique()
    sens = inputs.dataset.read("sensors").filter(pc.field("sample_token").isin(samples))
    cams = sens.filter(pc.field("modality") == "camera")
    sens = sens.filter((pc.field("modality") == "camera")
                       | (pc.field("channel") == LIDAR_CHANNEL))
    with_dets = set(inputs.camera.column("sample_token").unique().to_pylist())
    tokens = sorted(str(t) for t in samples.to_pylist() if t in with_dets)
    points = load_points(inputs.dataset.dataroot, sens, tokens)
    as2d = camera_3d_as_2d(cam3.camera.filter(pc.field("sample_token").isin(samples)), cams)
    fused = (
        fuse("mmlf", inputs.lidar, inputs.camera, None, cams),
        fuse("mmlf-3d", inputs.lidar, inputs.camera, None, sens, points=points),
        fuse("mmlf-3d", inputs.lidar, as2d.detections, None, sens, det_centers=as2d.centers),
        fuse("mmlf", inputs.lidar, as2d.detections, None, cams),
    )
    rows = []
    for (detector, matching, method), res in zip(GRID_CELLS, fused, strict=True):
        g = inputs.evaluate(res.detections).summary["groups"]
        rows.append(GridRow(detector, matching, method, *(
            float(g[k]["LCA0"]) for k in ("All", "Many", "Medium", "Few"))))
    return rows


def format_grid(rows: list[GridRow]) -> str:
    """The grid as a Markdown table (mAP in percent)."""
    lines = ["| camera detector | matching | method | All | Many | Medium | Few |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        cells = [f"{100 * x:.1f}" if math.isfinite(x) else "n/a" for x in r.numbers()]
        lines.append(f"| {r.detector} | {r.matching} | {r.method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
