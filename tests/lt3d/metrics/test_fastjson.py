"""The one-pass submission reader and its float parser against Python's json and float()."""

from __future__ import annotations

import json
import math
import random
import re
import struct
from decimal import Decimal, localcontext
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lt3d.metrics import fastjson
from lt3d.metrics.fastjson import FastPathError, read_submission_arrays, read_submission_columns
from lt3d.metrics.floatparse import EXACT_NEEDED, INVALID, OK, parse_numbers

JSON_NUMBER = re.compile(r"-?(0|[1-9][0-9]*)(\.[0-9]+)?([eE][+-]?[0-9]+)?\Z")


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def _reference(text: str) -> float:
    """What json + float() make of a JSON number text."""
    if any(c in text for c in ".eE"):
        return float(text)
    return float(int(text))


def _random_double(rng: random.Random) -> float:
    while True:
        x = struct.unpack("<d", struct.pack("<Q", rng.getrandbits(64)))[0]
        if math.isfinite(x):
            return float(x)


def _number_texts(rng: random.Random, n: int) -> list[str]:
    texts = [repr(_random_double(rng)) for _ in range(n)]
    texts += [repr(rng.uniform(-2000.0, 2000.0)) for _ in range(n)]
    texts += [repr(rng.gauss(0.0, 1.0) * 10.0 ** rng.randint(-30, 30)) for _ in range(n)]
    texts += [format(rng.random(), f".{rng.randint(1, 25)}g") for _ in range(n)]
    for _ in range(n):  # random digit strings: long significands, leading zeros, exponents
        digits = "".join(rng.choice("0123456789") for _ in range(rng.randint(1, 30)))
        digits = digits.lstrip("0") or "0"
        k = rng.randint(0, len(digits))
        s = (digits[:k] or "0") + ("." + digits[k:] if k < len(digits) else "")
        if rng.random() < 0.5:
            s += rng.choice("eE") + rng.choice(["", "+", "-"]) + str(rng.randint(0, 350))
        texts.append(("-" if rng.random() < 0.5 else "") + s)
    with localcontext() as ctx:
        ctx.prec = 1200
        for _ in range(n // 4):  # exact halfway points between neighbours, and truncations
            x = abs(_random_double(rng)) if rng.random() < 0.3 else rng.uniform(1e-5, 1e7)
            if x == 0.0:
                continue
            mid = (Decimal(x) + Decimal(math.nextafter(x, math.inf))) / 2
            texts.append(format(mid, "f") if abs(mid.adjusted()) < 30 else format(mid, "e"))
            texts += [format(mid, f".{d}e") for d in (15, 16, 17, 18, 19, 20, 25)]
    for _ in range(n // 4):  # halfway integers between doubles above 2**53, in many spellings
        v = rng.randint(2**52, 2**53 - 1) * 2 ** (k := rng.randint(1, 10)) + 2 ** (k - 1)
        t = str(v)
        texts += [t, t + ".0", t + "e0", t[:-3] + "." + t[-3:] + "e3", str(v + 1) + ".0"]
    texts += [str(rng.randint(-(10 ** rng.randint(1, 25)), 10 ** rng.randint(1, 25)))
              for _ in range(n // 4)]
    return texts


SPECIAL = ["0", "-0", "0.0", "-0.0", "0e0", "-0e-5", "0.000", "1e308", "1.7976931348623157e308",
           "1.7976931348623159e308", "2.2250738585072014e-308", "2.2250738585072011e-308",
           "4.9e-324", "5e-324", "2.4e-324", "1e-400", "1e400", "-1e400", "9007199254740993",
           "9007199254740993.0", "9007199254740992.5", "123456789012345678901234567890", "0.1",
           "0.3", "1e22", "1e23", "8.98846567431158e307", "0." + "0" * 400 + "1", "1e0000005",
           "7.2057594037927933e16", "1448997445238699", "4.35", "0.46", "1629.5293381203546"]
INVALID_TEXTS = ["", "-", "01", "1.", ".5", "1e", "1e+", "+1", "00", "-01", "1.e5", "1..2",
                 "--1", "0x10", "1e5.5", "NaN", "Inf", "1 ", " 1", "1,"]


def test_numbers_parse_to_the_same_double_as_float() -> None:
    rng = random.Random(20240613)
    texts = _number_texts(rng, 40000) + SPECIAL + INVALID_TEXTS
    values, status = parse_numbers(texts)
    n_ok = 0
    for text, v, st in zip(texts, values.tolist(), status.tolist(), strict=True):
        if not JSON_NUMBER.match(text):
            assert st == INVALID, text
            continue
        assert st in (OK, EXACT_NEEDED), text
        if st == OK:
            n_ok += 1
            assert _bits(v) == _bits(_reference(text)), (text, v, _reference(text))
    assert n_ok > 0.6 * len(texts)  # the rest: long significands, subnormals, overflow


def test_exact_fallback_is_rare_for_usual_numbers() -> None:
    rng = random.Random(7)
    texts = [repr(rng.uniform(-2000.0, 2000.0)) for _ in range(50000)]
    texts += [repr(round(rng.betavariate(2, 3), 3)) for _ in range(50000)]
    texts += [repr(float(x)) for x in np.random.default_rng(1).normal(0, 1, 50000)]
    values, status = parse_numbers(texts)
    assert (status == OK).all()
    assert all(_bits(v) == _bits(float(t)) for t, v in zip(texts, values.tolist(), strict=True))


# -- the document reader -------------------------------------------------------------------------
NAMES = ["car", "truck", "pedestrian", "barrier"]
ATTRS = ["", "vehicle.moving", "pedestrian.standing"]


def _box(rng: random.Random, token: str) -> dict[str, Any]:
    def num() -> Any:
        r = rng.random()
        if r < 0.05:
            return rng.randint(-5, 5)
        if r < 0.08:
            return float(f"{rng.uniform(-1, 1):.3e}")
        return rng.uniform(-2000, 2000)

    vel: list[Any] = [num(), num()]
    if rng.random() < 0.1:
        vel = [float("nan"), float("nan")]
    box: dict[str, Any] = {
        "sample_token": token,
        "translation": [num(), num(), num()],
        "size": [rng.uniform(0.1, 5), rng.uniform(0.1, 5), rng.uniform(0.1, 5)],
        "rotation": [num(), 0.0, -0.0, num()],
        "velocity": vel,
        "detection_name": rng.choice(NAMES),
        "detection_score": rng.choice([round(rng.random(), 3), 1, 0, rng.random()]),
    }
    if rng.random() < 0.8:
        box["attribute_name"] = rng.choice(ATTRS)
    if rng.random() < 0.1:
        box["extra"] = {"nested": [1, 2.5, "x\\u00e9\\n", True, None, {"a": []}], "e": {}}
    keys = list(box)
    rng.shuffle(keys)
    return {k: box[k] for k in keys}


def _doc(rng: random.Random, n_samples: int, per: int) -> dict[str, Any]:
    results = {}
    for s in range(n_samples):
        token = f"{s:032x}"
        results[token] = [_box(rng, token) for _ in range(rng.randint(0, per))]
    return {"meta": {"use_lidar": True, "note": "zoé"}, "results": results}


def _expected(doc: dict[str, Any]) -> dict[str, Any]:
    """What the reader must return, from Python's json view of the document."""
    rows: dict[str, list[Any]] = {k: [] for k in ("vals", "name", "attr", "key")}
    for k, (_, boxes) in enumerate(doc["results"].items()):
        for b in boxes:
            vals = []
            for f in ("translation", "size", "rotation", "velocity"):
                vals += [float("nan") if x is None else float(x) for x in b[f]]
            vals.append(float(b["detection_score"]))
            rows["vals"].append(vals)
            rows["name"].append(b["detection_name"])
            rows["attr"].append(b.get("attribute_name", ""))
            rows["key"].append(k)
    return rows


def _check(path: Path, doc: dict[str, Any]) -> None:
    a = read_submission_arrays(path)
    exp = _expected(doc)
    assert a.meta == doc.get("meta")
    assert a.sample_keys == list(doc["results"])
    got = np.column_stack([a.xyz, a.wlh, a.quat, a.vel, a.score])
    want = np.array(exp["vals"], dtype=np.float64).reshape(-1, 13)
    assert got.shape == want.shape
    # Bit-identical (-0.0 is not 0.0), NaN where NaN.
    nan = np.isnan(want)
    assert np.array_equal(np.isnan(got), nan)
    assert (np.ascontiguousarray(got).view(np.int64)[~nan] == want.view(np.int64)[~nan]).all()
    names = np.array(a.names, dtype=object)
    assert names[a.name].tolist() == exp["name"]
    assert names[a.attr].tolist() == exp["attr"]
    assert a.box_sample.tolist() == exp["key"]


@pytest.mark.parametrize("style", ["compact", "default", "indent", "tabs"])
def test_reader_matches_json(tmp_path: Path, style: str) -> None:
    rng = random.Random(hash(style) % 1000)
    doc = _doc(rng, 40, 12)
    dump = {"compact": {"separators": (",", ":")}, "default": {}, "indent": {"indent": 2},
            "tabs": {"indent": "\t"}}[style]
    p = tmp_path / "s.json"
    p.write_text(json.dumps(doc, **dump))  # type: ignore[arg-type]
    _check(p, doc)


def test_reader_pauses_and_grows(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = random.Random(3)
    doc = _doc(rng, 300, 6)
    doc["results"]["e" * 32] = []
    p = tmp_path / "s.json"
    p.write_text(json.dumps(doc, indent=1))
    monkeypatch.setattr(fastjson, "_PAUSE", 997)  # pause and release pages every ~1 kB
    monkeypatch.setattr(fastjson, "_KEY_CAP", 4)
    monkeypatch.setattr(fastjson, "_EXACT_CAP", 2)
    monkeypatch.setattr(fastjson, "_MIN_BOX_BYTES", 100000)  # start with room for few boxes
    _check(p, doc)


def test_numbers_needing_the_exact_method(tmp_path: Path) -> None:
    token = "a" * 32
    texts = ["1e-320", "2.4703282292062328e-324", "123456789012345678901234567890",
             "0.1000000000000000055511151231257827", "9007199254740992.5", "1e400"]
    template = ('{"translation": [T, 1, 2], "size": [1, 1, 1], "rotation": [1, 0, 0, 0], '
                '"velocity": [null, T], "detection_name": "car", "detection_score": T}')
    boxes = [template.replace("T", t) for t in texts]
    p = tmp_path / "s.json"
    p.write_text('{"meta": {}, "results": {"' + token + '": [' + ", ".join(boxes) + "]}}")
    a = read_submission_arrays(p)
    for i, t in enumerate(texts):
        ref = _reference(t)
        assert _bits(float(a.xyz[i, 0])) == _bits(ref)
        assert _bits(float(a.score[i])) == _bits(ref)
        assert np.isnan(a.vel[i, 0]) and _bits(float(a.vel[i, 1])) == _bits(ref)


@pytest.mark.parametrize(
    "text",
    [
        '{"meta": {}, "results": []}',
        '{"meta": {}, "results": {"a": {}}}',
        '{"meta": {}, "results": {"a": [1]}}',
        '{"meta": {}, "results": {"a": [{}]}}',
        '{"meta": {}, "results": {}}',
        '{"meta": {}}',
        '{"meta": {}, "results": {"a": [{"translation": [1, 2]}]}}',
        '{"meta": {}, "results": {"a": []}, "results": {"a": []}}',
        '[]',
        '',
        '{"meta": {}, "results": {"a": []}} x',
    ],
)
def test_reader_refuses_what_it_cannot_vouch_for(tmp_path: Path, text: str) -> None:
    p = tmp_path / "s.json"
    p.write_text(text)
    with pytest.raises(FastPathError):
        read_submission_arrays(p)


def _small_doc_text() -> str:
    rng = random.Random(11)
    doc = _doc(rng, 3, 2)
    doc["results"]["b" * 32] = [_box(rng, "b" * 32)]
    return json.dumps(doc)


def test_every_truncation_is_refused(tmp_path: Path) -> None:
    text = _small_doc_text().encode()
    p = tmp_path / "s.json"
    for k in range(1, len(text)):
        p.write_bytes(text[:k])
        with pytest.raises(FastPathError):
            read_submission_arrays(p)


def test_mutated_documents_are_read_as_json_reads_them_or_refused(tmp_path: Path) -> None:
    """Soundness: whatever the reader returns, json reads the same values from the file."""
    text = _small_doc_text().encode()
    rng = random.Random(5)
    p = tmp_path / "s.json"
    alphabet = b'{}[]",:0123456789.-+eEnNaIfinity lutrs\\x\n\t'
    accepted = 0
    for _ in range(3000):
        b = bytearray(text)
        for _ in range(rng.randint(1, 3)):
            i = rng.randrange(len(b))
            op = rng.random()
            if op < 0.4:
                b[i] = rng.choice(alphabet)
            elif op < 0.7:
                del b[i]
            else:
                b.insert(i, rng.choice(alphabet))
        p.write_bytes(bytes(b))
        try:
            got = read_submission_arrays(p)
        except FastPathError:
            continue
        doc = json.loads(bytes(b))  # must not fail: the reader accepted the file
        if len(set(got.sample_keys)) != len(got.sample_keys):
            continue  # json keeps the last duplicate; the caller then uses the exact reader
        accepted += 1
        _check(p, doc)
    assert accepted > 100


def test_columns_table_keeps_the_earlier_layout(tmp_path: Path) -> None:
    rng = random.Random(2)
    doc = _doc(rng, 5, 4)
    p = tmp_path / "s.json"
    p.write_text(json.dumps(doc))
    raw = read_submission_columns(p)
    assert raw.boxes.column_names == list(fastjson.CSV_COLUMNS)
    exp = _expected(doc)
    assert raw.boxes.num_rows == len(exp["vals"])
    vx = raw.boxes.column("vx")
    assert vx.null_count == sum(math.isnan(v[10]) for v in exp["vals"])
    assert raw.boxes.column("detection_name").to_pylist() == exp["name"]


def test_segmented_reads_of_mutated_and_truncated_documents(tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch,
                                                           ) -> None:
    """The same soundness, the file parsed in three segments (threads) whatever its size."""
    monkeypatch.setattr(fastjson, "_segments_wanted", lambda n: 3)
    test_every_truncation_is_refused(tmp_path)
    test_mutated_documents_are_read_as_json_reads_them_or_refused(tmp_path)
