"""One submission reader, one set of rules: evaluation and import refuse and accept alike.

Every case is one defect (or one oddity the devkit accepts) in a valid submission of the split.
Evaluation (``run_evaluate``) and import (``read_nusc``) must give the same error (file, record,
field) or both accept the file; the compiled parser and the exact reader must agree.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lt3d.detections.formats import read_nusc
from lt3d.errors import InputError
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.jsonparse.fastjson import FastPathError, read_submission_arrays
from lt3d.io.store import Store
from lt3d.io.submission import read_submission
from lt3d.metrics.run import run_evaluate

Tables = dict[str, list[dict[str, Any]]]


@pytest.fixture
def mini(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> tuple[Path, list[str]]:
    """(store, mini_val sample tokens) of the minimal table set."""
    root = tmp_path / "src" / "v1.0-mini"
    root.mkdir(parents=True)
    for name, rows in nusc_tables().items():
        (root / f"{name}.json").write_text(json.dumps(rows))
    ingest_nuscenes(tmp_path / "src", "v1.0-mini", tmp_path / "store", name="mini")
    samples = Store(tmp_path / "store").open_dataset("mini").read("samples").to_pylist()
    return tmp_path / "store", [s["sample_token"] for s in samples if s["split"] == "mini_val"]


def _box(token: str, i: int) -> dict[str, Any]:
    return {"sample_token": token, "translation": [110.0 + i, 205.0, 1.0],
            "size": [1.9, 4.5, 1.6], "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": [10.0, 0.0],
            "detection_name": "car", "detection_score": 0.1 * (i + 1),
            "attribute_name": "vehicle.moving"}


def _doc(samples: list[str]) -> dict[str, Any]:
    return {"meta": {"use_lidar": True},
            "results": {t: [_box(t, i) for i in range(3)] for t in samples}}


def _text(kind: str, samples: list[str]) -> tuple[str, str | None, str | None]:
    """The file text of a case, and the (record, field) of its error (None: accepted)."""
    doc = _doc(samples)
    t0, t1 = samples[0], samples[1]
    box = doc["results"][t1][2]
    where = f"{t1}[2]"
    refused: dict[str, tuple[Callable[[], None], str | None, str]] = {
        "no-meta": (lambda: doc.pop("meta"), None, "meta"),
        "no-results": (lambda: doc.pop("results"), None, "results"),
        "results-list": (lambda: doc.update(results=list(doc["results"].values())), None,
                         "results"),
        "samples-not-a-list": (lambda: doc["results"].update({t0: {"a": 1}}), t0, "results"),
        "box-not-object": (lambda: doc["results"][t1].__setitem__(2, [1, 2]), where, None),
        "own-token-differs": (lambda: box.update(sample_token=t0), where, "sample_token"),
        "short-translation": (lambda: box.update(translation=[1.0, 2.0]), where, "translation"),
        "string-in-size": (lambda: box.update(size=[1.0, "2", 1.0]), where, "size"),
        "bool-in-rotation": (lambda: box.update(rotation=[True, 0, 0, 0]), where, "rotation"),
        "null-in-translation": (lambda: box.update(translation=[None, 1.0, 1.0]), where,
                                "translation"),
        "null-in-velocity": (lambda: box.update(velocity=[None, 1.0]), where, "velocity"),
        "no-velocity": (lambda: box.pop("velocity"), where, "velocity"),
        "no-name": (lambda: box.pop("detection_name"), where, "detection_name"),
        "name-not-string": (lambda: box.update(detection_name=3), where, "detection_name"),
        "null-attribute": (lambda: box.update(attribute_name=None), where, "attribute_name"),
        "list-score": (lambda: box.update(detection_score=[0.5]), where, "detection_score"),
        "text-score-not-a-number": (lambda: box.update(detection_score="high"), where,
                                    "detection_score"),
        "nan-score": (lambda: box.update(detection_score=float("nan")), where,
                      "detection_score"),
        "inf-score": (lambda: box.update(detection_score=float("inf")), where,
                      "detection_score"),
        "nan-size": (lambda: box.update(size=[float("nan"), 1.0, 1.0]), where, "size"),
        "zero-size": (lambda: box.update(size=[0.0, 1.0, 1.0]), where, "size"),
        "zero-quaternion": (lambda: box.update(rotation=[0.0, 0.0, 0.0, 0.0]), where,
                            "rotation"),
        "underflowing-quaternion": (lambda: box.update(rotation=[1e-200, 0.0, 0.0, 0.0]), where,
                                    "rotation"),
        "inf-velocity": (lambda: box.update(velocity=[float("inf"), 0.0]), where, "velocity"),
    }
    accepted: dict[str, Callable[[], None]] = {
        "missing-score": lambda: box.pop("detection_score"),
        "text-score": lambda: box.update(detection_score="0.75"),
        "bool-score": lambda: box.update(detection_score=True),
        "integer-numbers": lambda: box.update(translation=[110, 205, 1], detection_score=1),
        "nan-velocity": lambda: box.update(velocity=[float("nan"), float("nan")]),
        "no-attribute": lambda: box.pop("attribute_name"),
        "no-own-token": lambda: box.pop("sample_token"),
        "extra-fields": lambda: box.update(num_pts=3, extra={"a": [1, None]}),
        "empty-list": lambda: doc["results"].update({t0: []}),
        "meta-not-object": lambda: doc.update(meta="lidar"),
    }
    if kind in refused:
        mutate, record, field = refused[kind]
        mutate()
        return json.dumps(doc), record, field
    if kind in accepted:
        accepted[kind]()
        return json.dumps(doc, indent=1), None, None
    text = json.dumps(doc)
    key = json.dumps(t1)
    if kind == "repeated-sample":  # json would keep the later list and lose the earlier one
        return text.replace('"results": {', f'"results": {{{key}: [], ', 1), t1, "results"
    if kind == "repeated-meta":
        return text.replace('{"meta": ', '{"meta": {}, "meta": ', 1), None, "meta"
    if kind == "repeated-results":
        return text[:-1] + ', "results": {}}', None, "results"
    if kind == "repeated-box-field":
        return (text.replace('"detection_name": "car"', '"detection_name": "car", '
                             '"detection_name": "bus"', 1), f"{t0}[0]", "detection_name")
    if kind == "repeated-ignored-field":  # ignored fields keep the last value, as json does
        return text.replace('"detection_name": "car"', '"x": 1, "x": 2, "detection_name": "car"',
                            1), None, None
    if kind == "escaped-meta-key":
        return text.replace('{"meta": ', '{"m\\u0065ta": ', 1), None, None
    if kind == "malformed":
        return text[:-20], None, None
    if kind == "not-an-object":
        return "[]", None, None
    raise AssertionError(kind)


REFUSED_ELSEWHERE = {"malformed": "malformed JSON", "not-an-object": "expected a JSON object"}
KINDS = [
    "no-meta", "no-results", "results-list", "samples-not-a-list", "box-not-object",
    "own-token-differs", "short-translation", "string-in-size", "bool-in-rotation",
    "null-in-translation", "null-in-velocity", "no-velocity", "no-name", "name-not-string",
    "null-attribute", "list-score", "text-score-not-a-number", "nan-score", "inf-score",
    "nan-size", "zero-size", "zero-quaternion", "underflowing-quaternion", "inf-velocity",
    "repeated-sample", "repeated-meta", "repeated-results", "repeated-box-field",
    "missing-score", "text-score", "bool-score", "integer-numbers", "nan-velocity",
    "no-attribute", "no-own-token", "extra-fields", "empty-list", "meta-not-object",
    "repeated-ignored-field", "escaped-meta-key", "malformed", "not-an-object",
]


def _outcome(read: Callable[[], object]) -> tuple[str | None, str | None, str | None] | str:
    try:
        read()
    except InputError as exc:
        return exc.file, exc.record, exc.field
    return "accepted"


@pytest.mark.parametrize("kind", KINDS)
def test_evaluation_and_import_apply_the_same_rules(
        tmp_path: Path, mini: tuple[Path, list[str]], kind: str) -> None:
    store, samples = mini
    text, record, field = _text(kind, samples)
    p = tmp_path / "s.json"
    p.write_text(text)
    ds = Store(store).open_dataset("mini")
    by_eval = _outcome(lambda: run_evaluate(p, "mini", "mini_val", "nuscenes", None, store))
    by_import = _outcome(lambda: read_nusc(p, ds, "mini_val"))
    assert by_eval == by_import, (by_eval, by_import)
    fast = _outcome(lambda: read_submission(p))
    exact = _outcome(lambda: read_submission(p, fast=False))
    assert fast == exact == by_eval
    if kind in REFUSED_ELSEWHERE:
        with pytest.raises(InputError, match=REFUSED_ELSEWHERE[kind]):
            read_submission(p)
    elif record is None and field is None:
        assert by_eval == "accepted"
        a, b = read_submission(p), read_submission(p, fast=False)
        assert a.meta == b.meta and a.sample_keys == b.sample_keys
        for f in ("xyz", "wlh", "quat", "vel", "score"):
            assert np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True), f
        assert [a.names[i] for i in a.name] == [b.names[i] for i in b.name]
        assert [a.names[i] for i in a.attr] == [b.names[i] for i in b.attr]
    else:
        assert by_eval == (str(p), record, field)


def test_missing_and_text_scores_read_as_the_devkit(
        tmp_path: Path, mini: tuple[Path, list[str]]) -> None:
    store, samples = mini
    doc = _doc(samples)
    t0 = samples[0]
    del doc["results"][t0][0]["detection_score"]
    doc["results"][t0][1]["detection_score"] = "0.75"
    p = tmp_path / "s.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(FastPathError):  # the compiled parser leaves these to the exact reader
        read_submission_arrays(p)
    a = read_submission(p)
    assert a.score[:3].tolist() == [-1.0, 0.75, 0.30000000000000004]
    d = read_nusc(p, Store(store).open_dataset("mini"), "mini_val")
    assert d.score[:2].tolist() == [-1.0, 0.75]


def test_the_reader_and_the_evaluator_check_values_alike() -> None:
    """A cache entry skips the reader: the evaluator's kernel applies the same checks."""
    from lt3d.io.submission import VALUE_CHECKS
    from lt3d.metrics.kernels import CHECKS

    assert tuple(name for name, _, _ in VALUE_CHECKS) == CHECKS
