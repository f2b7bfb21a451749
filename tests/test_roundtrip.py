"""The synthetic world round trip: synth -> ingest -> the counts the generator wrote."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.store import Store
from lt3d.io.summary import summarize
from lt3d.synth import generate


def test_synth_ingest_round_trip(tmp_path: Path) -> None:
    root = tmp_path / "world"
    summary = generate(root, scenes=3, samples_per_scene=4, seed=7)
    res = ingest_nuscenes(root, summary["version"], tmp_path / "store", name="w",
                          check_files=True)
    assert res.warnings == {}
    tables = summary["counts"]["tables"]
    assert res.counts["scenes"] == tables["scene"]
    assert res.counts["samples"] == tables["sample"]
    assert res.counts["annotations"] == tables["sample_annotation"]
    assert res.counts["sensors"] == tables["sample_data"]  # key frames only
    ds = Store(tmp_path / "store").open_dataset("w")
    ann = ds.read("annotations")
    raw = ann.column("raw_category").to_pylist()
    per_cat = {c: raw.count(c) for c in set(raw)}
    expected = {k: v for k, v in summary["counts"]["annotations_per_category"].items() if v}
    assert per_cat == expected
    with_pts = {c: int(((np.array(raw) == c) & (ann.column("num_lidar_pts").to_numpy() > 0)).sum())
                for c in set(raw)}
    assert with_pts == {k: v for k, v in
                        summary["counts"]["annotations_with_lidar_pts_per_category"].items() if v}
    written = json.loads((root / "lt3d_synth.json").read_text())
    assert written["simulated"] is True
    # Every ingested scene has its split from the official lists.
    s = summarize(ds)
    assert sum(v["samples"] for v in s.splits.values()) == tables["sample"]
    assert "(none)" not in s.splits
