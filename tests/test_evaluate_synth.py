"""lt3d evaluate on the synthetic world, both presets, through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from lt3d.cli import app
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.store import Store
from lt3d.synth import generate
from lt3d.taxonomy import load_taxonomy


def _submission(ds_store: Path, split: str, taxonomy: str, seed: int) -> dict[str, object]:
    """Perturbed GT with sibling confusions and false positives (a stand-in detector)."""
    ds = Store(ds_store).open_dataset("w")
    tax = load_taxonomy(taxonomy)
    samples = [s for s in ds.read("samples").to_pylist() if split in s["splits"]]
    ann = ds.read("annotations").to_pylist()
    rng = np.random.default_rng(seed)
    results: dict[str, list[dict[str, object]]] = {s["sample_token"]: [] for s in samples}
    col = f"class_{taxonomy.replace('-', '_')}"
    for a in ann:
        if a["sample_token"] not in results or a[col] is None:
            continue
        cls = a[col]
        if rng.random() < 0.2:
            cls = str(rng.choice(tax.siblings(cls)))
        results[a["sample_token"]].append({
            "sample_token": a["sample_token"],
            "translation": [a["tx_m"] + rng.normal(0, 0.4), a["ty_m"] + rng.normal(0, 0.4),
                            a["tz_m"]],
            "size": [a["width_m"], a["length_m"], a["height_m"]],
            "rotation": [a["qw"], a["qx"], a["qy"], a["qz"]],
            "velocity": [0.0, 0.0], "detection_name": cls,
            "detection_score": float(rng.uniform(0.3, 1.0)), "attribute_name": ""})
    return {"meta": {"use_lidar": True}, "results": results}


def test_evaluate_both_presets_on_synthetic_world(tmp_path: Path) -> None:
    summary = generate(tmp_path / "world", scenes=10, samples_per_scene=2, seed=3)
    ingest_nuscenes(tmp_path / "world", summary["version"], tmp_path / "store", name="w")
    runner = CliRunner()
    for preset, taxonomy in (("nuscenes", "nuscenes-detection"), ("lt3d", "nuscenes-lt3d")):
        sub = tmp_path / f"{preset}.json"
        sub.write_text(json.dumps(_submission(tmp_path / "store", "mini_val", taxonomy, 1)))
        out = tmp_path / f"out-{preset}"
        res = runner.invoke(app, ["evaluate", str(sub), "--dataset", "w", "--split", "mini_val",
                                  "--preset", preset, "--out", str(out), "--store",
                                  str(tmp_path / "store"), "--by-visibility"])
        assert res.exit_code == 0, res.output
        s = json.loads((out / "metrics_summary.json").read_text())
        assert 0.2 < s["mean_ap"] <= 1.0 and 0.0 < s["nd_score"] <= 1.0
        assert (out / "breakdown_visibility.parquet").is_file()
        if preset == "lt3d":
            h = s["hierarchy"]
            for c in s["label_aps"]:
                a0, a1, a2 = (h[f"LCA{k}"]["mean_dist_aps"][c] for k in (0, 1, 2))
                # Ignoring false positives never lowers AP; the matched TPs are the same.
                assert a0 <= a1 + 1e-12 and a1 <= a2 + 1e-12, c
            assert h["LCA1"]["mean_ap"] > h["LCA0"]["mean_ap"]  # sibling confusions forgiven
            assert set(s["groups"]) == {"Many", "Medium", "Few", "All"}
