"""The parser's states (one compiled function each): resuming at every pause point, and the
facts the reader's rules need (``meta`` present, ``null`` counted, keys it leaves to json)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lt3d.io.jsonparse import fastjson
from lt3d.io.jsonparse.fastjson import FastPathError, read_submission_arrays


def _doc(n_samples: int = 6, per: int = 3) -> dict[str, Any]:
    results: dict[str, list[dict[str, Any]]] = {}
    for s in range(n_samples):
        token = f"{s:032x}"
        results[token] = [
            {"sample_token": token, "translation": [s + 0.5, -1.25 * i, 0.1],
             "size": [1.5, 4.0, 1.7], "rotation": [0.5, 0.5, -0.5, 0.5],
             "velocity": [float("nan"), 2.0 ** -i], "detection_name": ["car", "bus"][i % 2],
             "detection_score": 0.1 * (i + 1), "attribute_name": ["", "vehicle.moving"][s % 2]}
            for i in range(per if s % 3 else 0)
        ]
    return {"results": results, "other": [1, {"x": "y"}], "meta": {"use_lidar": True}}


def _same(a: Any, b: Any) -> None:
    for f in ("xyz", "wlh", "quat", "vel", "score", "name", "attr", "box_sample"):
        x, y = np.ascontiguousarray(getattr(a, f)), np.ascontiguousarray(getattr(b, f))
        assert x.shape == y.shape and x.tobytes() == y.tobytes(), f
    assert (a.meta, a.sample_keys, a.names, a.has_meta, a.nulls) == (
        b.meta, b.sample_keys, b.names, b.has_meta, b.nulls)


@pytest.mark.parametrize("indent", [None, 2])
def test_resumes_at_every_pause_point(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                      indent: int | None) -> None:
    p = tmp_path / "s.json"
    p.write_text(json.dumps(_doc(), indent=indent))
    whole = read_submission_arrays(p)
    assert len(whole) == 12 and whole.meta == {"use_lidar": True} and whole.has_meta
    for pause in (1, 7, 64):  # 1: a pause before every sample key and after every box
        monkeypatch.setattr(fastjson, "_PAUSE", pause)
        monkeypatch.setattr(fastjson, "_KEY_CAP", 1)
        monkeypatch.setattr(fastjson, "_MIN_BOX_BYTES", 10**9)
        _same(read_submission_arrays(p), whole)


def test_meta_presence_and_nulls_are_reported(tmp_path: Path) -> None:
    p = tmp_path / "s.json"
    doc = _doc()
    doc["meta"] = None
    token = next(k for k, v in doc["results"].items() if v)
    doc["results"][token][1]["velocity"] = [None, None]
    doc["results"][token][0]["translation"][0] = None
    p.write_text(json.dumps(doc))
    a = read_submission_arrays(p)
    assert a.has_meta and a.meta is None and a.nulls == 3
    assert np.isnan(a.vel[1]).all() and np.isnan(a.xyz[0, 0])
    del doc["meta"]
    p.write_text(json.dumps(doc))
    assert not read_submission_arrays(p).has_meta


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ('"meta": {', '"meta": {}, "meta": {'),  # json keeps the last: the parser gives up
        ('"meta": {', '"m\\u0065ta": {'),  # an escaped key may spell meta ...
        ('"results": {', '"r\\u0065sults": {'),  # ... or results
    ],
    ids=["meta-twice", "escaped-meta", "escaped-results"],
)
def test_leaves_top_level_keys_it_cannot_vouch_for_to_json(tmp_path: Path, old: str,
                                                           new: str) -> None:
    p = tmp_path / "s.json"
    text = json.dumps(_doc())
    assert old in text
    p.write_text(text.replace(old, new, 1))
    with pytest.raises(FastPathError):
        read_submission_arrays(p)
