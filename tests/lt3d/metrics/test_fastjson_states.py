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


# -- a large file is parsed in segments (threads): the arrays of one run, guesses checked --------
def _segmented(monkeypatch: pytest.MonkeyPatch, k: int) -> None:
    """Parse every file in ``k`` segments, whatever its size and the CPUs."""
    monkeypatch.setattr(fastjson, "_segments_wanted", lambda n: k)


def _many_names_doc(n_samples: int = 40) -> dict[str, Any]:
    """Boxes whose names first appear late in the file (a later segment meets new names)."""
    doc = _doc(n_samples, 4)
    for s, boxes in enumerate(doc["results"].values()):
        for i, box in enumerate(boxes):
            box["detection_name"] = f"class_{(s * 4 + i) // 7}"
            if s % 5 == 1:
                box["translation"][0] = 1e-320  # a number read exactly (per segment)
            if s % 7 == 2:
                box["velocity"] = [None, 1.0]  # a null, counted
    return doc


@pytest.mark.parametrize("indent", [None, 1])
@pytest.mark.parametrize("meta_first", [True, False])
def test_segments_read_what_one_run_reads(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                          indent: int | None, meta_first: bool) -> None:
    doc = _many_names_doc()
    if meta_first:
        doc = {"meta": doc.pop("meta"), **doc}
    p = tmp_path / "s.json"
    p.write_text(json.dumps(doc, indent=indent))
    _segmented(monkeypatch, 1)
    whole = read_submission_arrays(p)
    assert len(set(whole.names)) == len(whole.names) > 20 and whole.nulls > 0
    for k in (2, 3, 5, 16):
        for pause in (1 << 24, 97):
            _segmented(monkeypatch, k)
            monkeypatch.setattr(fastjson, "_PAUSE", pause)
            monkeypatch.setattr(fastjson, "_KEY_CAP", 2)
            _same(read_submission_arrays(p), whole)


def test_segments_after_a_wrong_guess(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Text that looks like a list's end and a key, where it is not: kept as one run reads it."""
    doc = _doc(12, 3)
    for boxes in doc["results"].values():
        for box in boxes:
            box["extra"] = [{"a": 1}]  # '... [{"a": 1}], "detection_name": ...' inside a box
    doc = {"meta": {"notes": [{"x": 1}], "more": [{}, {}], "z": 1}, **doc}
    p = tmp_path / "s.json"
    p.write_text(json.dumps(doc))
    _segmented(monkeypatch, 1)
    whole = read_submission_arrays(p)
    for k in (2, 4, 9, 30):
        _segmented(monkeypatch, k)
        _same(read_submission_arrays(p), whole)


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ('"meta": {', '"meta": {}, "meta": {'),  # meta twice, both after results
        (', "other"', ', "results": {}, "other"'),  # results twice
        ('"detection_name": "class_5"', '"detection_name": "class_5", "x": nul'),  # malformed
    ],
    ids=["meta-twice", "results-twice", "malformed-late"],
)
def test_segments_refuse_what_one_run_refuses(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                              old: str, new: str) -> None:
    text = json.dumps(_many_names_doc())
    assert old in text
    p = tmp_path / "s.json"
    p.write_text(text.replace(old, new, 1))
    for k in (1, 2, 4):
        _segmented(monkeypatch, k)
        with pytest.raises(FastPathError):
            read_submission_arrays(p)


def test_segments_count_names_over_the_whole_file(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """Each segment meets at most 64 distinct names, the file more: refused as one run does."""
    doc = _doc(40, 4)
    for s, boxes in enumerate(doc["results"].values()):
        for i, box in enumerate(boxes):
            box["detection_name"] = f"n{s * 4 + i}"  # about 100 distinct names
    p = tmp_path / "s.json"
    p.write_text(json.dumps(doc))
    for k in (1, 2, 4):
        _segmented(monkeypatch, k)
        with pytest.raises(FastPathError):
            read_submission_arrays(p)


def test_large_files_are_cut_only_where_a_key_may_start(tmp_path: Path) -> None:
    text = json.dumps(_doc(30, 3)).encode()
    p = tmp_path / "s.json"
    p.write_bytes(text)
    import mmap

    with p.open("rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        cuts = fastjson._cuts(mm, len(mm), 6)
    assert cuts == sorted(set(cuts)) and len(cuts) == 5
    for c in cuts:
        assert text[c : c + 1] == b'"' and text[:c].rstrip().endswith(b"],")
