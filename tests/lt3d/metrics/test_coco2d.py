from __future__ import annotations

import contextlib
import io
from typing import Any

import numpy as np
import pytest

from lt3d.metrics.coco2d import COCO_IOU_THRESHOLDS, coco_map_2d


def _run(gt: list[tuple[int, int, list[float]]], dt: list[tuple[int, int, float, list[float]]],
         num_classes: int, **kw: Any) -> Any:
    return coco_map_2d(
        [g[0] for g in gt], [g[1] for g in gt], np.array([g[2] for g in gt]).reshape(-1, 4),
        [d[0] for d in dt], [d[1] for d in dt], [d[2] for d in dt],
        np.array([d[3] for d in dt]).reshape(-1, 4), num_classes, **kw)


SQ = [0.0, 0.0, 10.0, 10.0]


def test_perfect_detections() -> None:
    r = _run([(0, 0, SQ), (0, 0, [20, 20, 30, 40])],
             [(0, 0, 0.9, SQ), (0, 0, 0.8, [20, 20, 30, 40])], 1)
    np.testing.assert_array_equal(r.ap, [1.0])
    assert r.map == 1.0 and r.map50 == 1.0
    np.testing.assert_array_equal(r.recall, np.ones((10, 1)))
    np.testing.assert_array_equal(r.dt_match, [[0] * 10, [1] * 10])


def test_localisation_hand_computed() -> None:
    # A (score 0.9) has IoU 62 / 100 = 0.62 with the GT, B (0.8) is exact.
    # IoU 0.50, 0.55, 0.60: A is the TP, B a duplicate: precision 1 at recall 1 -> AP 1.
    # IoU 0.65 .. 0.95 (7 thresholds): A is an FP, B the TP: ranks (FP, TP), recall (0, 1),
    # precision (0, 1/2) -> made non-increasing (1/2, 1/2) -> AP 1/2.
    # AP = (3 * 1 + 7 * 0.5) / 10 = 0.65.
    r = _run([(0, 0, SQ)], [(0, 0, 0.9, [0, 0, 10, 6.2]), (0, 0, 0.8, SQ)], 1)
    assert r.ap[0] == pytest.approx(0.65, abs=1e-12)
    assert r.ap50[0] == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(r.ap_per_threshold[0], [1, 1, 1] + [0.5] * 7, atol=1e-12)
    assert r.dt_match[:, 2].tolist() == [0, -1]  # IoU 0.60: A matched
    assert r.dt_match[:, 3].tolist() == [-1, 0]  # IoU 0.65: B matched


def test_101_point_interpolation_hand_computed() -> None:
    # 3 GT; ranked detections TP, FP, TP: recall (1/3, 1/3, 2/3), precision (1, 1/2, 2/3),
    # non-increasing (1, 2/3, 2/3). Recall thresholds 0.00 .. 0.33 (34 points) read rank 1 (1.0),
    # 0.34 .. 0.66 (33 points) read rank 3 (2/3), 0.67 .. 1.00 (34 points) read nothing (0).
    # AP = (34 * 1 + 33 * 2/3) / 101 = 56 / 101.
    gt = [(0, 0, SQ), (0, 0, [20, 0, 30, 10]), (0, 0, [40, 0, 50, 10])]
    dt = [(0, 0, 0.9, SQ), (0, 0, 0.8, [60, 60, 70, 70]), (0, 0, 0.7, [20, 0, 30, 10])]
    r = _run(gt, dt, 1, iou_thresholds=[0.5])
    assert r.ap[0] == pytest.approx(56 / 101, abs=1e-12)
    assert r.recall[0, 0] == pytest.approx(2 / 3)


def test_empty_cases() -> None:
    # Class 0: GT and a match. Class 1: GT, no detection -> AP 0. Class 2: detections, no GT ->
    # no AP (NaN), left out of the mean. Class 3: nothing -> NaN.
    gt = [(0, 0, SQ), (1, 1, SQ)]
    dt = [(0, 0, 0.9, SQ), (2, 2, 0.5, SQ)]  # image 2 has no GT at all
    r = _run(gt, dt, 4)
    # COCO's precision is tp / (tp + fp + eps): one TP gives 1 / (1 + 2.2e-16) = 1 - 2.2e-16.
    assert r.ap[0] == pytest.approx(1.0, abs=1e-15) and r.ap[1] == 0.0
    assert np.isnan(r.ap[2]) and np.isnan(r.ap[3])
    assert r.map == pytest.approx(0.5)  # (1 + 0) / 2
    np.testing.assert_array_equal(r.num_gt, [1, 1, 0, 0])
    none = _run([], [], 3)
    assert np.isnan(none.ap).all() and np.isnan(none.map) and np.isnan(none.map50)
    assert none.dt_match.shape == (0, 10)
    gt_only = _run([(0, 1, SQ)], [], 2)
    assert gt_only.ap[1] == 0.0 and np.isnan(gt_only.ap[0]) and gt_only.map == 0.0


def test_false_positive_on_another_image() -> None:
    # The same box on an image without GT is an FP ranked above the TP: precision (0, 1/2).
    r = _run([(0, 0, SQ)], [(1, 0, 0.9, SQ), (0, 0, 0.8, SQ)], 1, iou_thresholds=[0.5])
    assert r.ap[0] == pytest.approx(0.5)


def test_max_dets_per_image_and_class() -> None:
    # Two FPs scored above the TP; with max_dets=2 the TP is not kept -> AP 0.
    gt = [(0, 0, SQ)]
    dt = [(0, 0, 0.9, [50, 50, 60, 60]), (0, 0, 0.8, [70, 70, 80, 80]), (0, 0, 0.7, SQ)]
    assert _run(gt, dt, 1, max_dets=2).ap[0] == 0.0
    kept = _run(gt, dt, 1, max_dets=3)
    assert kept.ap[0] == pytest.approx(1 / 3)  # precision 1/3 at recall 1
    # The cap is per class: a class-1 detection on the image does not push the TP out.
    r = _run(gt, [*dt[2:], (0, 1, 0.95, SQ)], 2, max_dets=1)
    assert r.ap[0] == pytest.approx(1.0, abs=1e-15)
    assert r.dt_kept.tolist() == [True, True]


def test_equal_iou_goes_to_the_last_gt() -> None:
    # Two identical GT boxes: COCOeval's loop keeps replacing its candidate on >=, so the only
    # detection matches the second one.
    r = _run([(0, 0, SQ), (0, 0, SQ)], [(0, 0, 0.9, SQ)], 1)
    assert (r.dt_match[0] == 1).all()


def test_permutation_invariance_with_distinct_scores() -> None:
    rng = np.random.default_rng(7)
    g, d = _random_set(rng, n_img=6, n_cls=3)
    d[:, 2] = rng.permutation(len(d)) / len(d)  # distinct scores: no ties to break
    a = coco_map_2d(g[:, 0].astype(int), g[:, 1].astype(int), g[:, 2:], d[:, 0].astype(int),
                    d[:, 1].astype(int), d[:, 2], d[:, 3:], 3)
    pg, pd = rng.permutation(len(g)), rng.permutation(len(d))
    g2, d2 = g[pg], d[pd]
    b = coco_map_2d(g2[:, 0].astype(int), g2[:, 1].astype(int), g2[:, 2:], d2[:, 0].astype(int),
                    d2[:, 1].astype(int), d2[:, 2], d2[:, 3:], 3)
    np.testing.assert_array_equal(a.precision, b.precision)
    assert a.map == b.map


@pytest.mark.parametrize(
    ("kwargs", "exception"),
    [
        ({"gt_class": [5]}, r"gt_class: expected classes in \[0, 2\)"),
        ({"dt_class": [-1]}, "dt_class"),
        ({"dt_score": [np.nan]}, "finite scores"),
        ({"dt_xyxy": [[5, 0, 1, 1]]}, "inverted"),
        ({"gt_xyxy": [[0, 0, np.inf, 1]]}, "finite coordinates"),
        ({"gt_xyxy": [[0, 0, 1]]}, r"expected shape \(1, 4\)"),
        ({"gt_image": [0.5]}, "integers"),
        ({"max_dets": 0}, "max_dets"),
        ({"iou_thresholds": [1.5]}, "iou_thresholds"),
    ],
    ids=["gt-class", "dt-class", "nan-score", "inverted", "inf", "shape", "float-image",
         "max-dets", "threshold"],
)
def test_rejects(kwargs: dict[str, Any], exception: str) -> None:
    args: dict[str, Any] = {
        "gt_image": [0], "gt_class": [0], "gt_xyxy": [SQ], "dt_image": [0], "dt_class": [1],
        "dt_score": [0.5], "dt_xyxy": [SQ], "num_classes": 2,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=exception):
        coco_map_2d(**args)


# -- differential test against pycocotools ----------------------------------------------------
def _q(rng: np.random.Generator, lo: float, hi: float, size: Any = None) -> Any:
    """Quarter-pixel values: x + w is then exact, as COCO computes x2 from (x, y, w, h)."""
    return rng.integers(int(lo * 4), int(hi * 4), size=size) / 4


def _random_set(rng: np.random.Generator, n_img: int, n_cls: int) -> tuple[np.ndarray, np.ndarray]:
    """GT rows (image, class, x1, y1, x2, y2) and detection rows (image, class, score, box).

    Realistic: 1600 x 900 images, boxes 4..400 px; detections are jittered GT (sometimes with
    the wrong class) or clutter; scores on a 0.05 grid (many ties); images 1 and 4 have no GT;
    image 2 has 130 detections of class 0 (beyond maxDets = 100); the last class has no GT;
    image 3 repeats a GT box (equal IoU to two GT).
    """
    gts: list[list[float]] = []
    dts: list[list[float]] = []
    for im in range(n_img):
        n_gt = 0 if im in (1, 4) else int(rng.integers(1, 14))
        for _ in range(n_gt):
            x, y = _q(rng, 0, 1500), _q(rng, 0, 800)
            gts.append([im, int(rng.integers(0, n_cls - 1)), x, y, x + _q(rng, 4, 400),
                        y + _q(rng, 4, 300)])
        if im == 3 and n_gt:
            gts.append(list(gts[-1]))
        mine = [g for g in gts if g[0] == im]
        n_dt = 130 if im == 2 else int(rng.integers(0, 30))
        for _ in range(n_dt):
            if mine and rng.random() < 0.6:
                g = mine[int(rng.integers(len(mine)))]
                c = 0 if im == 2 else (g[1] if rng.random() < 0.8 else int(rng.integers(n_cls)))
                j = _q(rng, -10, 10, 4)
                x1, y1 = g[2] + j[0], g[3] + j[1]
                box = [x1, y1, max(x1 + 1, g[4] + j[2]), max(y1 + 1, g[5] + j[3])]
            else:
                c = 0 if im == 2 else int(rng.integers(n_cls))
                x1, y1 = _q(rng, 0, 1500), _q(rng, 0, 800)
                box = [x1, y1, x1 + _q(rng, 2, 300), y1 + _q(rng, 2, 300)]
            dts.append([im, c, int(rng.integers(0, 20)) / 20, *box])
    return np.array(gts, dtype=float).reshape(-1, 6), np.array(dts, dtype=float).reshape(-1, 7)


def _pycocotools(g: np.ndarray, d: np.ndarray, n_img: int, n_cls: int) -> Any:
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    dataset = {
        "images": [{"id": i + 1, "width": 1600, "height": 900} for i in range(n_img)],
        "categories": [{"id": k + 1, "name": f"c{k}"} for k in range(n_cls)],
        "annotations": [
            {"id": i + 1, "image_id": int(r[0]) + 1, "category_id": int(r[1]) + 1,
             "bbox": [r[2], r[3], r[4] - r[2], r[5] - r[3]],
             "area": (r[4] - r[2]) * (r[5] - r[3]), "iscrowd": 0}
            for i, r in enumerate(g)
        ],
    }
    results = [
        {"image_id": int(r[0]) + 1, "category_id": int(r[1]) + 1,
         "bbox": [r[3], r[4], r[5] - r[3], r[6] - r[4]], "score": float(r[2])}
        for r in d
    ]
    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt = COCO()
        coco_gt.dataset = dataset
        coco_gt.createIndex()
        ev = COCOeval(coco_gt, coco_gt.loadRes(results), "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return ev


@pytest.mark.parametrize("seed", range(6))
def test_equals_pycocotools(seed: int) -> None:
    pytest.importorskip("pycocotools")
    n_img, n_cls = 10, 5
    g, d = _random_set(np.random.default_rng(seed), n_img, n_cls)
    ev = _pycocotools(g, d, n_img, n_cls)
    r = coco_map_2d(g[:, 0].astype(int), g[:, 1].astype(int), g[:, 2:], d[:, 0].astype(int),
                    d[:, 1].astype(int), d[:, 2], d[:, 3:], n_cls)
    ref = ev.eval["precision"][:, :, :, 0, -1]  # area "all", maxDets 100
    np.testing.assert_array_equal(np.isnan(r.precision), ref == -1)
    np.testing.assert_allclose(np.where(np.isnan(r.precision), -1, r.precision), ref,
                               rtol=0, atol=1e-9)
    # Stronger than asked: the same arithmetic, so the curves are bit-identical.
    np.testing.assert_array_equal(np.where(np.isnan(r.precision), -1, r.precision), ref)
    ref_recall = ev.eval["recall"][:, :, 0, -1]
    np.testing.assert_allclose(np.where(np.isnan(r.recall), -1, r.recall), ref_recall,
                               rtol=0, atol=1e-9)
    for k in range(n_cls):
        pk = ref[:, :, k]
        if (pk > -1).any():
            assert r.ap[k] == pytest.approx(float(np.mean(pk[pk > -1])), abs=1e-9)
        else:
            assert np.isnan(r.ap[k])
    assert np.isnan(r.ap[n_cls - 1])  # the class without GT (it has detections)
    assert r.map == pytest.approx(ev.stats[0], abs=1e-9)
    assert r.map50 == pytest.approx(ev.stats[1], abs=1e-9)
    assert 0.02 < r.map < 0.9  # a non-trivial case
    # The maxDets cut was exercised: image 2 has 130 class-0 detections, 100 kept.
    assert int(r.dt_kept[(d[:, 0] == 2) & (d[:, 1] == 0)].sum()) == 100
    assert (COCO_IOU_THRESHOLDS == ev.params.iouThrs).all()
