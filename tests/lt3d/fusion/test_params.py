from __future__ import annotations

import math

import pytest

from lt3d.errors import InputError, UnknownName
from lt3d.fusion import available_presets, load_preset, resolve_params
from lt3d.fusion.late_fusion import bayes_fuse, score_logit, sigmoid


def test_shipped_presets() -> None:
    assert set(available_presets()) == {
        "mmlf", "mmlf-reference", "mmf", "agreement-only", "lidar-only", "mmlf-3d", "mmf-av2",
        "mmlf-av2"}
    paper = load_preset("mmlf")
    assert (paper.w, paper.iou_threshold, paper.calibration) == (0.4, 0.5, "temperature")
    assert paper.class_value("tau_2d", "child") == 1.0
    assert paper.class_value("prior", "child") == 0.1
    ref = load_preset("mmlf-reference")
    assert (ref.w, ref.lidar_score_threshold, ref.camera_score_threshold) == (0.3, 0.1, 0.2)
    assert (ref.lidar_score_gate, ref.camera_score_gate) == ("gt", "ge")
    assert ref.class_value("factor", "child") == 4.1
    assert ref.class_value("factor", "adult") == 0.3
    assert len(ref.factor) == 18 and set(ref.prior.values()) == {0.1}
    assert (ref.projection_rule, ref.truncate, ref.disagreement) == (
        "reference", True, "relabel_raw")
    mmf = load_preset("mmf")
    assert mmf.mmf_radius_m == 8.0 and len(mmf.mmf_classes) == 14
    assert not {"car", "adult", "traffic_cone", "barrier"} & set(mmf.mmf_classes)
    for name in available_presets():
        assert load_preset(name).description and load_preset(name).provenance
    assert len({load_preset(n).config_hash() for n in available_presets()}) == 8
    av2 = load_preset("mmlf-av2")  # the paper's MMLF for the 26 AV2 classes
    assert av2.taxonomy == "av2-lt3d" and paper.taxonomy == "nuscenes-lt3d"
    same = ("w", "iou_threshold", "calibration", "projection_rule", "disagreement",
            "not_projected", "default_tau", "default_prior")
    assert [getattr(av2, k) for k in same] == [getattr(paper, k) for k in same]


def test_overrides() -> None:
    p = resolve_params("mmlf-reference", {"w": 0.35, "factor": {"child": 3.0}})
    assert p.w == 0.35 and p.factor["child"] == 3.0 and p.factor["car"] == 0.6
    assert p.name == "mmlf-reference"
    assert p.config_hash() != load_preset("mmlf-reference").config_hash()
    assert resolve_params("mmlf") is load_preset("mmlf")


@pytest.mark.parametrize("overrides", [
    {"nope": 1}, {"w": -1.0}, {"w": "x"}, {"w": math.nan}, {"prior": {"car": 1.0}},
    {"tau_2d": {"unicorn": 1.0}}, {"tau_3d": {"car": 0.0}}, {"calibration": "cubic"},
    {"truncate": 1}, {"mmf_classes": ["unicorn"]}, {"iou_threshold": 1.0}, {"prior": 0.2},
])
def test_bad_overrides(overrides: dict[str, object]) -> None:
    with pytest.raises(InputError):
        resolve_params("mmlf", overrides)


def test_unknown_preset() -> None:
    with pytest.raises(UnknownName, match="mmlf"):
        load_preset("nope")


def test_score_helpers() -> None:
    assert sigmoid([0.0, 1000.0, -1000.0]).tolist() == [0.5, 1.0, 0.0]
    lg = score_logit([0.5, 0.0, 1.0, 0.7], [math.nan, math.nan, math.nan, 3.0])
    assert lg[0] == 0.0 and lg[1] < -30 and lg[2] > 30 and lg[3] == 3.0
    assert float(bayes_fuse(0.5, 0.5, 0.5)) == pytest.approx(0.5)
