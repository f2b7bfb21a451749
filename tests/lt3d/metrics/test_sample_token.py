"""A box whose own ``sample_token`` is not its ``results`` key is refused by both readers.

The nuscenes-devkit matches a box against the GT of the box's ``sample_token``, not of the key it
is listed under; scoring it under the key would silently differ from the devkit.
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
from lt3d.io.store import Store
from lt3d.metrics.fastjson import FastPathError, read_submission_arrays
from lt3d.metrics.inputs import load_split_gt, load_submission
from lt3d.metrics.presets import load_preset
from lt3d.metrics.run import run_evaluate

Tables = dict[str, list[dict[str, Any]]]
PRESET = load_preset("nuscenes")


@pytest.fixture
def mini(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> tuple[Path, list[str], list[str]]:
    """(store, mini_val sample tokens, mini_train sample tokens)."""
    root = tmp_path / "src" / "v1.0-mini"
    root.mkdir(parents=True)
    for name, rows in nusc_tables().items():
        (root / f"{name}.json").write_text(json.dumps(rows))
    ingest_nuscenes(tmp_path / "src", "v1.0-mini", tmp_path / "store", name="mini")
    samples = Store(tmp_path / "store").open_dataset("mini").read("samples").to_pylist()
    return (tmp_path / "store",
            [s["sample_token"] for s in samples if s["split"] == "mini_val"],
            [s["sample_token"] for s in samples if s["split"] == "mini_train"])


def _box(token: Any, i: int) -> dict[str, Any]:
    return {"sample_token": token, "translation": [110.0 + i, 205.0, 1.0],
            "size": [1.9, 4.5, 1.6], "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": [10.0, 0.0],
            "detection_name": "car", "detection_score": 0.1 * (i + 1),
            "attribute_name": "vehicle.moving"}


def _sub(samples: list[str]) -> dict[str, Any]:
    return {"meta": {"use_lidar": True},
            "results": {t: [_box(t, i) for i in range(3)] for t in samples}}


def _write(path: Path, doc: Any) -> Path:
    path.write_text(json.dumps(doc, indent=1))
    return path


def _readers(p: Path, store: Path) -> list[Callable[[], object]]:
    ds = Store(store).open_dataset("mini")
    return [
        lambda: run_evaluate(p, "mini", "mini_val", "nuscenes", None, store),
        lambda: read_nusc(p, ds, "mini_val"),
    ]


@pytest.mark.parametrize("other", ["train sample", "split sample", "not a string", "null",
                                   "empty"])
def test_mismatch_refused(tmp_path: Path, mini: tuple[Path, list[str], list[str]],
                          other: str) -> None:
    store, val, train = mini
    doc = _sub(val)
    value = {"train sample": train[0], "split sample": val[0], "not a string": 7,
             "null": None, "empty": ""}[other]
    doc["results"][val[1]][2]["sample_token"] = value
    p = _write(tmp_path / "s.json", doc)
    with pytest.raises(FastPathError):
        read_submission_arrays(p)
    for read in _readers(p, store):
        with pytest.raises(InputError) as exc:
            read()
        err = exc.value
        assert (err.file, err.record, err.field) == (str(p), f"{val[1]}[2]", "sample_token")
        assert repr(value) in str(err) and repr(val[1]) in str(err)


def test_matching_or_absent_tokens_accepted(
    tmp_path: Path, mini: tuple[Path, list[str], list[str]]
) -> None:
    store, val, _ = mini
    with_tokens = _write(tmp_path / "a.json", _sub(val))
    doc = _sub(val)
    for boxes in doc["results"].values():
        for b in boxes:
            del b["sample_token"]
    without = _write(tmp_path / "b.json", doc)
    read_submission_arrays(with_tokens)  # the fast path takes matching tokens
    ds = Store(store).open_dataset("mini")
    split = load_split_gt(ds, "mini_val", PRESET)
    a = load_submission(with_tokens, split, PRESET).boxes
    b = load_submission(without, split, PRESET).boxes
    assert np.array_equal(a.sample, b.sample) and np.array_equal(a.xyz, b.xyz)
    assert read_nusc(with_tokens, ds, "mini_val").to_arrow().equals(
        read_nusc(without, ds, "mini_val").to_arrow())


def test_escaped_spelling_of_the_key_accepted(
    tmp_path: Path, mini: tuple[Path, list[str], list[str]]
) -> None:
    """The same token spelled with a JSON escape is the same token (the exact reader decides)."""
    store, val, _ = mini
    doc = _sub(val)
    text = json.dumps(doc)
    key = val[0]
    escaped = f"\\u{ord(key[0]):04x}" + key[1:]
    text = text.replace(f'"sample_token": "{key}"', f'"sample_token": "{escaped}"', 1)
    assert escaped in text
    p = tmp_path / "s.json"
    p.write_text(text)
    for read in _readers(p, store):
        read()
