"""End-to-end tests of lt3d.fusion.fuse on hand-made cameras and boxes.

The camera: fx = fy = 100, principal point (50, 40), image 100 x 80, at the origin of the ego
frame (= the global frame: identity ego pose) looking along +x (nuScenes' mount rotation, camera
z = ego x, camera x = -ego y, camera y = -ego z). A 2 x 2 x 2 m box centred at (10, 0, 0) spans
depths 9..11 and camera x, y in [-1, 1]: its clip projection is [350/9, 260/9, 550/9, 460/9] =
[38.89, 28.89, 61.11, 51.11]; with the reference rule (int truncation) it is [38, 28, 61, 51].
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from lt3d.errors import InputError, UnknownName
from lt3d.fusion import PROVENANCE, fuse
from lt3d.io.parquet import conform

K = [100.0, 0.0, 50.0, 0.0, 100.0, 40.0, 0.0, 0.0, 1.0]
CLIP = [350 / 9, 260 / 9, 550 / 9, 460 / 9]  # projection of the box at (10, 0, 0), clip rule
REF = [38.0, 28.0, 61.0, 51.0]  # the same, reference rule
MOUNT = (0.5, -0.5, 0.5, -0.5)  # ego_SE3_cam rotation of a camera looking along +x


def lidar(rows: list[dict[str, Any]]) -> pa.Table:
    """detections_3d rows; each: sample, cls, score, optional x, y, z, logit, attr."""
    out: dict[str, list[Any]] = {k: [] for k in (
        "sample_token", "scene_token", "detection_index", "class_name", "score", "tx_m", "ty_m",
        "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz", "vx_m_per_s",
        "vy_m_per_s", "attribute_name", "logit")}
    counts: dict[str, int] = {}
    for r in rows:
        s = r.get("sample", "s0")
        out["sample_token"].append(s)
        out["scene_token"].append("scene")
        out["detection_index"].append(counts.get(s, 0))
        counts[s] = counts.get(s, 0) + 1
        out["class_name"].append(r["cls"])
        out["score"].append(r["score"])
        for k, v in (("tx_m", r.get("x", 10.0)), ("ty_m", r.get("y", 0.0)),
                     ("tz_m", r.get("z", 0.0)), ("length_m", 2.0), ("width_m", 2.0),
                     ("height_m", 2.0), ("qw", 1.0), ("qx", 0.0), ("qy", 0.0), ("qz", 0.0),
                     ("vx_m_per_s", 1.0), ("vy_m_per_s", 0.0)):
            out[k].append(v)
        out["attribute_name"].append(r.get("attr", "vehicle.moving"))
        out["logit"].append(r.get("logit"))
    return conform(pa.table(out), "detections_3d")


def dets2d(rows: list[dict[str, Any]]) -> pa.Table:
    """detections_2d rows; each: cls, score, box, optional sample, channel, logit."""
    out: dict[str, list[Any]] = {k: [] for k in (
        "sample_token", "scene_token", "sample_data_token", "channel", "detection_index",
        "class_name", "score", "x1_px", "y1_px", "x2_px", "y2_px", "logit")}
    counts: dict[tuple[str, str], int] = {}
    for r in rows:
        s, ch = r.get("sample", "s0"), r.get("channel", "CAM_FRONT")
        out["sample_token"].append(s)
        out["scene_token"].append("scene")
        out["sample_data_token"].append(f"{s}/{ch}")
        out["channel"].append(ch)
        out["detection_index"].append(counts.get((s, ch), 0))
        counts[(s, ch)] = counts.get((s, ch), 0) + 1
        out["class_name"].append(r["cls"])
        out["score"].append(r["score"])
        for k, v in zip(("x1_px", "y1_px", "x2_px", "y2_px"), r["box"], strict=True):
            out[k].append(float(v))
        out["logit"].append(r.get("logit"))
    return conform(pa.table(out), "detections_2d")


def sensors(samples: list[str], channels: tuple[str, ...] = ("CAM_FRONT",)) -> pa.Table:
    """One camera row per sample and channel, all the same camera; plus a LIDAR_TOP row."""
    out: dict[str, list[Any]] = {k: [] for k in (
        "sample_token", "sample_data_token", "channel", "camera_intrinsic", "width_px",
        "height_px")}
    for p in ("ego", "sensor"):
        for a in ("tx_m", "ty_m", "tz_m", "qw", "qx", "qy", "qz"):
            out[f"{p}_{a}"] = []
    for s in samples:
        for ch in (*channels, "LIDAR_TOP"):
            cam = ch != "LIDAR_TOP"
            out["sample_token"].append(s)
            out["sample_data_token"].append(f"{s}/{ch}")
            out["channel"].append(ch)
            out["camera_intrinsic"].append(K if cam else None)
            out["width_px"].append(100 if cam else None)
            out["height_px"].append(80 if cam else None)
            for p, q in (("ego", (1.0, 0.0, 0.0, 0.0)), ("sensor", MOUNT if cam else
                                                          (1.0, 0.0, 0.0, 0.0))):
                for a, v in zip(("tx_m", "ty_m", "tz_m"), (0.0, 0.0, 0.0), strict=True):
                    out[f"{p}_{a}"].append(v)
                for a, v in zip(("qw", "qx", "qy", "qz"), q, strict=True):
                    out[f"{p}_{a}"].append(v)
    types = {"camera_intrinsic": pa.list_(pa.float64(), 9), "width_px": pa.int32(),
             "height_px": pa.int32()}
    return pa.table({k: pa.array(v, type=types.get(k)) for k, v in out.items()})


def run(method: str, lid: pa.Table, d2: pa.Table | None = None, **kw: Any) -> tuple[
        list[dict[str, Any]], list[dict[str, Any]]]:
    samples = sorted(set(lid.column("sample_token").to_pylist()) | {"s0"})
    sens = kw.pop("sensors", sensors(samples, kw.pop("channels", ("CAM_FRONT",))))
    res = fuse(method, lid, d2 if d2 is not None else dets2d([]), kw.pop("camera_3d", None),
               sens, kw.pop("params", None))
    assert res.detections.schema.equals(conform(res.detections, "detections_3d").schema)
    assert res.provenance.schema.equals(PROVENANCE, check_metadata=False)
    assert res.detections.num_rows == res.provenance.num_rows
    return res.detections.to_pylist(), res.provenance.to_pylist()


# -- mmlf (the paper) ------------------------------------------------------------------------


def test_agreement_fuses_with_the_bayes_formula() -> None:
    det, prov = run("mmlf", lidar([{"cls": "car", "score": 0.6}]),
                    dets2d([{"cls": "car", "score": 0.7, "box": CLIP}]))
    # tau = 1: a = 0.7, b = 0.6, p = 0.1. a b / p = 0.42 / 0.1 = 4.2;
    # (1 - a)(1 - b) / (1 - p) = 0.3 * 0.4 / 0.9 = 2/15; s = 4.2 / (4.2 + 2/15) = 63/65.
    assert det[0]["score"] == pytest.approx(63 / 65, abs=1e-12)
    assert det[0]["class_name"] == "car"
    assert det[0]["logit"] is None  # the score changed
    assert det[0]["attribute_name"] == "vehicle.moving"
    assert prov[0]["source"] == "fused"
    assert prov[0]["channel"] == "CAM_FRONT"
    assert prov[0]["sample_data_token"] == "s0/CAM_FRONT"
    assert prov[0]["camera_detection_index"] == 0
    assert prov[0]["iou"] == pytest.approx(1.0)
    assert prov[0]["lidar_score"] == 0.6


def test_agreement_with_logits_and_temperatures() -> None:
    det, _ = run("mmlf", lidar([{"cls": "car", "score": 0.6, "logit": 1.0}]),
                 dets2d([{"cls": "car", "score": 0.7, "logit": 2.0, "box": CLIP}]),
                 params={"tau_2d": {"car": 2.0}, "tau_3d": {"car": 0.5}, "prior": {"car": 0.2}})
    # a = sigmoid(2 / 2) = sigmoid(1), b = sigmoid(1 / 0.5) = sigmoid(2), p = 0.2:
    # logit(s) = 1 + 2 - logit(0.2) = 3 + ln 4.
    assert det[0]["score"] == pytest.approx(1 / (1 + math.exp(-(3 + math.log(4)))), abs=1e-12)


def test_disagreement_relabels_with_the_calibrated_2d_score() -> None:
    det, prov = run("mmlf", lidar([{"cls": "car", "score": 0.6}]),
                    dets2d([{"cls": "truck", "score": 0.7, "box": CLIP}]),
                    params={"tau_2d": {"truck": 2.0}})
    # a = sigmoid(logit(0.7) / 2) = 1 / (1 + sqrt(3/7)).
    assert det[0]["class_name"] == "truck"
    assert det[0]["score"] == pytest.approx(1 / (1 + math.sqrt(3 / 7)), abs=1e-12)
    assert det[0]["attribute_name"] is None
    assert prov[0]["source"] == "relabelled"
    assert prov[0]["lidar_class_name"] == "car"


def test_unmatched_lidar_is_down_weighted_and_not_projected_keeps_its_score() -> None:
    lid = lidar([
        {"cls": "car", "score": 0.5},  # projects; the only 2D box does not overlap it
        {"cls": "car", "score": 0.5, "x": -10.0},  # behind the camera
        {"cls": "car", "score": 0.5, "y": 30.0},  # beside the camera, outside its view
    ])
    det, prov = run("mmlf", lid, dets2d([{"cls": "car", "score": 0.9, "box": [0, 0, 10, 10]}]))
    assert [d["score"] for d in det] == pytest.approx([0.5 * 0.4, 0.5, 0.5])
    assert [p["source"] for p in prov] == ["unmatched_lidar", "not_projected", "not_projected"]
    assert det[1]["logit"] is None and prov[0]["channel"] is None
    det, prov = run("mmlf", lid, params={"not_projected": "unmatched"})
    assert [d["score"] for d in det] == pytest.approx([0.2, 0.2, 0.2])


def test_iou_threshold_is_strict() -> None:
    # A 2D box of half the projected box's area inside it: IoU = 0.5 exactly -> no match.
    x1, y1, x2, y2 = REF
    half = [x1, y1, x1 + (x2 - x1) / 2, y2]
    _, prov = run("mmlf-reference", lidar([{"cls": "car", "score": 0.5}]),
                    dets2d([{"cls": "car", "score": 0.9, "box": half}]))
    assert prov[0]["source"] == "unmatched_lidar"
    _det, prov = run("mmlf-reference", lidar([{"cls": "car", "score": 0.5}]),
                    dets2d([{"cls": "car", "score": 0.9, "box": [x1, y1, x1 + 12, y2]}]))
    assert prov[0]["source"] == "fused" and prov[0]["iou"] == pytest.approx(12 / 23)


def test_one_to_one_the_better_iou_wins() -> None:
    # Box 0 is shifted 0.2 m left (camera x + 0.2): its projection overlaps CLIP with IoU < 1.
    lid = lidar([{"cls": "car", "score": 0.9, "y": -0.2}, {"cls": "car", "score": 0.5}])
    _det, prov = run("mmlf", lid, dets2d([{"cls": "car", "score": 0.7, "box": CLIP}]))
    assert [p["source"] for p in prov] == ["unmatched_lidar", "fused"]
    # Box 0 alone does match the 2D box (IoU in (0.5, 1)): it lost to the better IoU.
    _det0, prov0 = run("mmlf", lidar([{"cls": "car", "score": 0.9, "y": -0.2}]),
                      dets2d([{"cls": "car", "score": 0.7, "box": CLIP}]))
    assert prov0[0]["source"] == "fused" and 0.5 < prov0[0]["iou"] < 1


@pytest.mark.parametrize("scores", [(0.5, 0.9), (0.9, 0.5)])
def test_reference_tie_goes_to_the_lower_lidar_index(scores: tuple[float, float]) -> None:
    lid = lidar([{"cls": "car", "score": scores[0]}, {"cls": "car", "score": scores[1]}])
    det, prov = run("mmlf-reference", lid, dets2d([{"cls": "car", "score": 0.7, "box": REF}]))
    assert [p["source"] for p in prov] == ["fused", "unmatched_lidar"]
    assert det[1]["score"] == pytest.approx(scores[1] * 0.3)
    assert prov[0]["iou"] == 1.0  # truncated projection equals the 2D box exactly


def test_max_over_cameras_and_earlier_camera_on_a_tie() -> None:
    lid = lidar([{"cls": "car", "score": 0.6}])
    chans = ("CAM_FRONT", "CAM_FRONT_LEFT")  # sensors rows: CAM_FRONT first
    d2 = dets2d([{"cls": "car", "score": 0.5, "box": CLIP, "channel": "CAM_FRONT_LEFT"},
                 {"cls": "car", "score": 0.8, "box": CLIP, "channel": "CAM_FRONT"}])
    det, prov = run("mmlf", lid, d2, channels=chans)
    # a = 0.8, b = 0.6: 4.8 / (4.8 + 0.08 / 0.9) = 54/55.
    assert det[0]["score"] == pytest.approx(54 / 55, abs=1e-12)
    assert prov[0]["channel"] == "CAM_FRONT"
    d2 = dets2d([{"cls": "car", "score": 0.7, "box": CLIP, "channel": "CAM_FRONT"},
                 {"cls": "car", "score": 0.7, "box": CLIP, "channel": "CAM_FRONT_LEFT"}])
    for method in ("mmlf", "mmlf-reference"):
        _, prov = run(method, lid, d2, channels=chans)
        assert prov[0]["channel"] == "CAM_FRONT_LEFT"  # earlier in the reference order
    # A box unmatched in one camera and matched in another takes the match.
    d2 = dets2d([{"cls": "car", "score": 0.7, "box": CLIP, "channel": "CAM_FRONT"}])
    det, prov = run("mmlf", lid, d2, channels=chans)
    assert prov[0]["source"] == "fused" and det[0]["score"] == pytest.approx(63 / 65)


# -- mmlf-reference ----------------------------------------------------------------------------


def test_reference_gates_factor_above_one_and_raw_relabel() -> None:
    lid = lidar([
        {"cls": "child", "score": 0.5},
        {"cls": "car", "score": 0.1},  # not > 0.1: deleted
        {"cls": "car", "score": 0.5, "sample": "s1"},
        {"cls": "car", "score": 0.5, "sample": "s2"},
    ])
    d2 = dets2d([
        {"cls": "child", "score": 0.5, "box": REF},
        {"cls": "child", "score": 0.2, "box": REF, "sample": "s1"},  # >= 0.2: kept
        {"cls": "car", "score": 0.19, "box": REF, "sample": "s2"},  # < 0.2: ignored
    ])
    det, prov = run("mmlf-reference", lid, d2)
    assert [(d["sample_token"], d["detection_index"]) for d in det] == [
        ("s0", 0), ("s1", 0), ("s2", 0)]
    assert [p["lidar_detection_index"] for p in prov] == [0, 0, 0]
    # child: s2' = 4.1 * 0.5 = 2.05, s3 = 0.5, p = 0.1: 2.05 * 0.5 / 0.1 = 10.25;
    # (1 - 2.05)(1 - 0.5) / 0.9 = -0.525 / 0.9 = -7/12; s = 10.25 / (10.25 - 7/12) = 123/116.
    assert det[0]["score"] == pytest.approx(123 / 116, abs=1e-12)
    assert det[0]["score"] > 1
    # Disagreement: the 2D class and its raw score (not 4.1 * 0.2).
    assert (det[1]["class_name"], det[1]["score"]) == ("child", pytest.approx(0.2))
    assert prov[1]["source"] == "relabelled"
    assert det[2]["score"] == pytest.approx(0.15) and prov[2]["source"] == "unmatched_lidar"


def test_reference_projection_truncates() -> None:
    lid = lidar([{"cls": "car", "score": 0.5}])
    _, prov = run("mmlf-reference", lid, dets2d([{"cls": "car", "score": 0.9, "box": REF}]))
    assert prov[0]["iou"] == 1.0
    _, prov = run("mmlf", lid, dets2d([{"cls": "car", "score": 0.9, "box": REF}]))
    assert prov[0]["iou"] < 1.0


# -- agreement-only, lidar-only ----------------------------------------------------------------


def test_agreement_only_never_relabels() -> None:
    lid = lidar([{"cls": "car", "score": 0.6}])
    det, prov = run("agreement-only", lid, dets2d([{"cls": "truck", "score": 0.7, "box": CLIP}]))
    assert (det[0]["class_name"], prov[0]["source"]) == ("car", "unmatched_lidar")
    assert det[0]["score"] == pytest.approx(0.24)
    # A same-class 2D box is preferred even when a different-class one overlaps better.
    d2 = dets2d([{"cls": "truck", "score": 0.7, "box": CLIP},
                 {"cls": "car", "score": 0.7, "box": [40, 30, 61, 51]}])
    det, prov = run("agreement-only", lid, d2)
    assert prov[0]["source"] == "fused" and prov[0]["camera_detection_index"] == 1


def test_lidar_only_is_the_identity() -> None:
    lid = lidar([{"cls": "car", "score": 0.6, "logit": 0.4}, {"cls": "adult", "score": 0.01},
                 {"cls": "bus", "score": 0.3, "sample": "s1"}])
    res = fuse("lidar-only", lid, None, None, None)
    assert res.detections.equals(lid)
    assert res.provenance.column("source").to_pylist() == ["passthrough"] * 3
    assert res.provenance.schema.metadata[b"lt3d.fusion.preset"] == b"lidar-only"


# -- mmf ---------------------------------------------------------------------------------------


def test_mmf_radius_whitelist_and_empty_sample() -> None:
    lid = lidar([
        {"cls": "truck", "score": 0.5, "x": 0.0},  # camera truck 7.9 m away (BEV): kept
        {"cls": "truck", "score": 0.4, "x": 20.0},  # nearest camera truck 8 m away: dropped
        {"cls": "bus", "score": 0.3, "x": 0.0},  # only a camera truck near: dropped
        {"cls": "car", "score": 0.2, "x": 0.0},  # not filtered: passes
        {"cls": "truck", "score": 0.5, "sample": "s1"},  # no camera truck in s1: dropped
        {"cls": "adult", "score": 0.5, "sample": "s1"},  # not filtered
        {"cls": "child", "score": 0.5, "sample": "s2"},  # s2 has no camera dets at all
    ])
    cam3d = lidar([
        {"cls": "truck", "score": 0.9, "x": 7.9, "z": 100.0},  # height ignored in BEV
        {"cls": "truck", "score": 0.9, "x": 28.0},
        {"cls": "car", "score": 0.9, "sample": "s1"},
    ])
    res = fuse("mmf", lid, None, cam3d, None)
    det = res.detections.to_pylist()
    assert [(d["sample_token"], d["class_name"], d["score"]) for d in det] == [
        ("s0", "truck", 0.5), ("s0", "car", 0.2), ("s1", "adult", 0.5)]
    # each fused box keeps its LiDAR detection_index (not renumbered 0, 1, 0)
    assert [d["detection_index"] for d in det] == [0, 3, 1]
    prov = res.provenance.to_pylist()
    assert [p["camera_detection_index"] for p in prov] == [0, None, None]
    assert {p["source"] for p in prov} == {"passthrough"}
    assert {p["outcome"] for p in prov} == {"passthrough"}
    assert prov[0]["center_dist_m"] == pytest.approx(7.9)  # BEV: the 100 m height ignored
    assert [p["center_dist_m"] for p in prov[1:]] == [None, None]
    gone = res.suppressed.to_pylist()
    assert [(g["sample_token"], g["detection_index"], g["lidar_class_name"]) for g in gone] == [
        ("s0", 1, "truck"), ("s0", 2, "bus"), ("s1", 0, "truck"), ("s2", 0, "child")]
    assert {(g["source"], g["outcome"]) for g in gone} == {("suppressed", "suppressed")}
    assert all(g["camera_detection_index"] is None and g["channel"] is None for g in gone)
    res = fuse("mmf", lid, None, cam3d, None, {"mmf_distance": "3d"})
    assert res.detections.num_rows == 2  # the truck's camera box is 100 m up
    res = fuse("mmf", lid, None, cam3d, None, {"mmf_radius_m": 8.5})
    assert res.detections.num_rows == 4


# -- empty and bad inputs ----------------------------------------------------------------------


@pytest.mark.parametrize("method", ["mmlf", "mmlf-reference", "agreement-only", "lidar-only"])
def test_no_lidar_boxes(method: str) -> None:
    det, prov = run(method, lidar([]), dets2d([{"cls": "car", "score": 0.9, "box": CLIP}]))
    assert det == [] and prov == []
    res = fuse("mmf", lidar([]), None, lidar([]), None)
    assert res.detections.num_rows == 0


def test_no_2d_boxes_and_no_cameras() -> None:
    lid = lidar([{"cls": "car", "score": 0.5}, {"cls": "car", "score": 0.5, "x": -10.0}])
    det, prov = run("mmlf", lid, dets2d([]))
    assert [p["source"] for p in prov] == ["unmatched_lidar", "not_projected"]
    # Boxes behind every camera; and a sample without camera rows.
    det, prov = run("mmlf", lidar([{"cls": "car", "score": 0.5, "x": -10.0}]), dets2d([]),
                    channels=("CAM_FRONT", "CAM_BACK"))
    assert prov[0]["source"] == "not_projected" and det[0]["score"] == 0.5
    det, prov = run("mmlf", lid, dets2d([]), sensors=sensors(["other"]))
    assert [p["source"] for p in prov] == ["not_projected"] * 2


@pytest.mark.parametrize("where", ["lidar", "camera_2d", "logit"])
def test_nan_scores_are_refused(where: str) -> None:
    lid = lidar([{"cls": "car", "score": math.nan if where == "lidar" else 0.5,
                  "logit": math.nan if where == "logit" else None}])
    d2 = dets2d([{"cls": "car", "score": math.nan if where == "camera_2d" else 0.5,
                  "box": CLIP}])
    with pytest.raises(InputError, match=r"NaN|nan") as info:
        run("mmlf", lid, d2)
    assert info.value.field in ("score", "logit")
    assert info.value.record == "s0"


def test_nan_in_mmf_and_identity_refused() -> None:
    bad = lidar([{"cls": "car", "score": math.nan}])
    with pytest.raises(InputError, match="score"):
        fuse("lidar-only", bad, None, None, None)
    with pytest.raises(InputError, match="score"):
        fuse("mmf", lidar([{"cls": "car", "score": 0.5}]), None, bad, None)


def test_bad_inputs() -> None:
    lid = lidar([{"cls": "car", "score": 0.5}])
    with pytest.raises(InputError, match="camera_2d"):
        fuse("mmlf", lid, None, None, sensors(["s0"]))
    with pytest.raises(InputError, match="sensors"):
        fuse("mmlf", lid, dets2d([]), None, None)
    with pytest.raises(InputError, match="camera_3d"):
        fuse("mmf", lid, None, None, None)
    with pytest.raises(UnknownName):
        fuse("mmlf-v2", lid, dets2d([]), None, sensors(["s0"]))
    with pytest.raises(InputError, match="CAM_BACK"):
        run("mmlf", lid, dets2d([{"cls": "car", "score": 0.5, "box": CLIP,
                                   "channel": "CAM_BACK"}]))
    with pytest.raises(InputError, match="score in"):  # no logit, score > 1: no logit(score)
        run("mmlf", lidar([{"cls": "car", "score": 1.5}]))
    with pytest.raises(InputError, match="columns"):
        fuse("lidar-only", lid.drop_columns(["score"]), None, None, None)


def test_many_samples_are_independent() -> None:
    rng = np.random.default_rng(0)
    n = 60
    rows = [{"cls": "car", "score": float(rng.uniform(0.2, 0.9)), "sample": f"s{i % 5}",
             "y": float(rng.uniform(-3, 3)), "x": float(rng.uniform(5, 30))} for i in range(n)]
    lid = lidar(rows)
    d2 = dets2d([{"cls": "car", "score": 0.8, "box": CLIP, "sample": f"s{i}"} for i in range(5)])
    sens = sensors([f"s{i}" for i in range(5)])
    full = fuse("mmlf", lid, d2, None, sens).detections
    for i in range(5):
        one = fuse("mmlf", lid.filter(pa.compute.equal(lid.column("sample_token"), f"s{i}")),
                   d2, None, sens).detections
        mine = full.filter(pa.compute.equal(full.column("sample_token"), f"s{i}"))
        assert one.equals(mine)
