from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from lt3d.detections.tables import (
    Detections2D,
    Detections3D,
    DetectionValueError,
    positions_within,
)
from lt3d.errors import InputError, SchemaError
from lt3d.io.parquet import read_table, write_table
from lt3d.io.schemas import BOX_FIELDS, schema_of

TAX = "nuscenes-lt3d"


def _cols3d(n: int = 2, **kw: Any) -> dict[str, Any]:
    cols: dict[str, Any] = {
        "sample_token": ["s0"] * n, "scene_token": ["sc"] * n, "class_name": ["car"] * n,
        "score": [0.5] * n, "tx_m": [1.0] * n, "ty_m": [2.0] * n, "tz_m": [0.5] * n,
        "length_m": [4.5] * n, "width_m": [1.9] * n, "height_m": [1.6] * n,
        "qw": [1.0] * n, "qx": [0.0] * n, "qy": [0.0] * n, "qz": [0.0] * n,
    }
    cols.update(kw)
    return cols


def _cols2d(n: int = 2, **kw: Any) -> dict[str, Any]:
    cols: dict[str, Any] = {
        "sample_token": ["s0"] * n, "scene_token": ["sc"] * n, "sample_data_token": ["sd"] * n,
        "channel": ["CAM_FRONT"] * n, "class_name": ["car"] * n, "score": [0.5] * n,
        "x1_px": [10.0] * n, "y1_px": [20.0] * n, "x2_px": [30.0] * n, "y2_px": [40.0] * n,
    }
    cols.update(kw)
    return cols


def test_schema_keeps_box_fields_in_av2_order() -> None:
    names = schema_of("detections_3d").names
    assert [n for n in names if n in BOX_FIELDS] == list(BOX_FIELDS)
    assert names[:3] == ["sample_token", "scene_token", "detection_index"]
    assert schema_of("detections_2d").names[:5] == [
        "sample_token", "scene_token", "sample_data_token", "channel", "detection_index"]


def test_from_columns_defaults_and_round_trip(make_3d: Callable[..., Detections3D],
                                              tmp_path: Path) -> None:
    d = Detections3D.from_columns(TAX, **_cols3d(3, sample_token=["a", "b", "a"]))
    assert d.detection_index.tolist() == [0, 0, 1]  # position within the sample's list
    assert np.isnan(d.vx_m_per_s).all() and np.isnan(d.logit).all()
    assert d.attribute_name.null_count == 3
    assert d.class_index.tolist() == [0, 0, 0] and d.classes[0] == "car"
    t = d.to_arrow()
    assert t.schema.equals(schema_of("detections_3d"), check_metadata=True)
    assert t.column("logit").null_count == 3
    assert Detections3D.from_arrow(t, TAX).equals(d)
    # Through Parquet, with NaN velocities, null attributes, logits.
    big = make_3d()
    big = Detections3D(**{**big.__dict__, "logit": np.linspace(-2, 2, len(big))})
    back = Detections3D.from_arrow(
        read_table(write_table(big.to_arrow(), tmp_path / "d.parquet", "detections_3d"),
                   "detections_3d"), TAX)
    assert back.equals(big) and np.isnan(back.vx_m_per_s).any()
    assert not back.equals(big.subset(np.arange(len(big)) > 0))


def test_2d_round_trip(make_2d: Callable[..., Detections2D]) -> None:
    d = make_2d()
    assert Detections2D.from_arrow(d.to_arrow(), TAX).equals(d)
    assert not d.equals(Detections3D.empty(TAX))


def test_empty_subset_take_concat(make_3d: Callable[..., Detections3D]) -> None:
    for cls in (Detections3D, Detections2D):
        e = cls.empty(TAX)
        assert len(e) == 0 and e.score.shape == (0,) and e.to_arrow().num_rows == 0
        assert len(e.subset(np.zeros(0, dtype=bool))) == 0
    d = make_3d()
    mask = d.score > 0.5
    s = d.subset(mask)
    assert len(s) == int(mask.sum())
    assert s.sample_token.to_pylist() == [t for t, m in zip(d.sample_token.to_pylist(), mask,
                                                            strict=True) if m]
    assert np.array_equal(s.tx_m, d.tx_m[mask])
    assert d.take(np.arange(len(d))[::-1]).take(np.arange(len(d))[::-1]).equals(d)
    assert Detections3D.concat([d.subset(mask), d.subset(~mask)], TAX).to_arrow().num_rows == len(d)
    with pytest.raises(ValueError, match=r"expected a boolean mask of shape \(18,\)"):
        d.subset(np.ones(3, dtype=bool))
    with pytest.raises(ValueError, match="expected a boolean mask"):
        d.subset(np.ones(len(d)))  # type: ignore[arg-type]


def test_shapes_and_types_are_checked(make_3d: Callable[..., Detections3D]) -> None:
    d = make_3d()
    fields = dict(d.__dict__)
    with pytest.raises(ValueError, match=r"Detections3D.score: expected shape \(N,\)"):
        Detections3D(**{**fields, "score": d.score[:, None]})
    with pytest.raises(ValueError, match=r"Detections3D.tx_m: expected shape \(N,\)=\(18,\)"):
        Detections3D(**{**fields, "tx_m": d.tx_m[:5]})
    with pytest.raises(ValueError, match="class_index: expected indices into the 18 classes"):
        Detections3D(**{**fields, "class_index": np.full(len(d), 18)})
    with pytest.raises(ValueError, match="class_index: expected an integer array"):
        Detections3D(**{**fields, "class_index": d.class_index.astype(float)})
    with pytest.raises(ValueError, match="sample_token: expected no nulls"):
        Detections3D(**{**fields, "sample_token": pa.nulls(len(d), pa.string())})
    with pytest.raises(SchemaError, match="missing"):
        Detections3D.from_arrow(d.to_arrow().drop_columns(["scene_token"]), TAX)


NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize(
    ("cls", "cols", "field", "message"),
    [
        (Detections3D, _cols3d(class_name=["car", "cat"]), "class_name", "got 'cat'"),
        (Detections3D, _cols3d(class_name=["car", "pedestrian"]), "class_name",
         "got 'pedestrian'"),
        (Detections3D, _cols3d(score=[0.5, NAN]), "score", "finite score, got nan"),
        (Detections3D, _cols3d(tx_m=[1.0, NAN]), "tx_m/ty_m/tz_m", "finite numbers"),
        (Detections3D, _cols3d(ty_m=[1.0, INF]), "tx_m/ty_m/tz_m", "finite numbers"),
        (Detections3D, _cols3d(width_m=[1.0, -1.0]), "width_m", "positive size, got -1.0"),
        (Detections3D, _cols3d(height_m=[1.0, 0.0]), "height_m", "positive size"),
        (Detections3D, _cols3d(qw=[1.0, 0.0]), "qw/qx/qy/qz", "non-zero quaternion"),
        (Detections3D, _cols3d(qx=[0.0, NAN]), "qw/qx/qy/qz", "finite numbers"),
        (Detections3D, _cols3d(vx_m_per_s=[0.0, INF]), "vx_m_per_s/vy_m_per_s", "or NaN"),
        (Detections3D, _cols3d(logit=[0.0, -INF]), "logit", "finite logit"),
        (Detections3D, _cols3d(detection_index=[0, -1]), "detection_index", "non-negative"),
        (Detections3D, _cols3d(detection_index=[4, 4]), "detection_index", "got 4 twice"),
        (Detections2D, _cols2d(x2_px=[30.0, 5.0]), "x2_px", "x2_px >= x1_px, got [10.0, 5.0]"),
        (Detections2D, _cols2d(y2_px=[40.0, 19.0]), "y2_px", "y2_px >= y1_px"),
        (Detections2D, _cols2d(x1_px=[1.0, NAN]), "x1_px", "finite coordinate"),
        (Detections2D, _cols2d(score=[INF, 0.5]), "score", "finite score"),
        (Detections2D, _cols2d(class_name=["car", "bicycle_rack"]), "class_name",
         "bicycle_rack"),
    ],
    ids=["unknown-class", "superclass-is-not-a-class", "nan-score", "nan-translation",
         "inf-translation", "negative-size", "zero-size", "zero-quaternion", "nan-rotation",
         "inf-velocity", "inf-logit", "negative-index", "duplicate-index", "x2<x1", "y2<y1",
         "nan-coordinate", "inf-score", "dropped-class"],
)
def test_bad_values_name_record_and_field(
    cls: type[Detections3D] | type[Detections2D], cols: dict[str, Any], field: str, message: str
) -> None:
    with pytest.raises(DetectionValueError, match=message.replace("[", r"\[")) as exc:
        cls.from_columns(TAX, **cols)
    err = exc.value
    assert isinstance(err, InputError) and err.field == field
    row = 0 if "score" in message and cls is Detections2D else 1
    assert err.row == row
    head = "s0" if cls is Detections3D else "s0@CAM_FRONT"
    index = {"got 4 twice": 4, "non-negative": -1}.get(message, row)
    assert err.record == f"{head}[{index}]"


def test_zero_width_2d_box_is_accepted() -> None:
    d = Detections2D.from_columns(TAX, **_cols2d(x2_px=[10.0, 10.0], y2_px=[20.0, 20.0]))
    assert len(d) == 2


def test_same_index_in_different_images_is_fine() -> None:
    d = Detections2D.from_columns(TAX, **_cols2d(channel=["CAM_FRONT", "CAM_BACK"],
                                                 detection_index=[0, 0]))
    assert d.detection_index.tolist() == [0, 0]


def test_positions_within() -> None:
    keys = pa.array(["b", "a", "b", "c", "a", "b"])
    assert positions_within(keys).tolist() == [0, 0, 1, 0, 1, 2]
    assert positions_within(pa.array([], pa.string())).tolist() == []
