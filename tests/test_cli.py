from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from typer.testing import CliRunner

from lt3d.cli import app

runner = CliRunner()
Tables = dict[str, list[dict[str, Any]]]


def _write(root: Path, tables: Tables) -> Path:
    (root / "v1.0-mini").mkdir(parents=True)
    for name, rows in tables.items():
        (root / "v1.0-mini" / f"{name}.json").write_text(json.dumps(rows))
    return root


def test_ingest_and_info(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    root = _write(tmp_path / "src", nusc_tables())
    store = tmp_path / "store"
    res = runner.invoke(app, ["ingest", "nuscenes", str(root), "--version", "v1.0-mini",
                              "--store", str(store), "--name", "mini"])
    assert res.exit_code == 0, res.output
    assert "ingested mini" in res.output
    res = runner.invoke(app, ["info", "mini", "--store", str(store), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["splits"] == {
        "mini_train": {"scenes": 1, "samples": 3, "annotations": 5},
        "mini_val": {"scenes": 1, "samples": 3, "annotations": 5},
    }
    rows = {(r["class"], r["split"]): r for r in doc["classes"]}
    assert rows[("car", "mini_val")]["count"] == 3 and rows[("car", "mini_val")]["group"] == "Many"
    assert rows[("child", "mini_train")]["count"] == 0
    assert doc["unmapped"] == {"static_object.bicycle_rack": 2}
    res = runner.invoke(app, ["info", "mini", "--store", str(store)])
    assert res.exit_code == 0 and "annotations per class" in res.output


def test_env_store(tmp_path: Path, nusc_tables: Callable[[], Tables], monkeypatch: Any) -> None:
    root = _write(tmp_path / "src", nusc_tables())
    monkeypatch.setenv("LT3D_STORE", str(tmp_path / "envstore"))
    res = runner.invoke(app, ["ingest", "nuscenes", str(root), "--version", "v1.0-mini"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "envstore" / "datasets" / "nuscenes-v1.0-mini" / "_manifest.json").is_file()


def test_errors_exit_2_with_location(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    tables = nusc_tables()
    tables["sample_annotation"][0]["rotation"] = [0.0, 0.0, 0.0, 0.0]
    root = _write(tmp_path / "src", tables)
    res = runner.invoke(app, ["ingest", "nuscenes", str(root), "--version", "v1.0-mini",
                              "--store", str(tmp_path / "s")])
    assert res.exit_code == 2
    msg = " ".join(res.output.split())
    assert "sample_annotation.json" in msg and tables["sample_annotation"][0]["token"] in msg
    assert "'rotation'" in msg and "unit quaternion" in msg
    res = runner.invoke(app, ["info", "nope", "--store", str(tmp_path / "s")])
    assert res.exit_code == 2 and "no dataset 'nope'" in " ".join(res.output.split())


def test_custom_splits_file(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> None:
    root = _write(tmp_path / "src", nusc_tables())
    splits = tmp_path / "splits.json"
    splits.write_text(json.dumps({"splits": {"mine": ["scene-0103"], "rest": ["scene-0061"]}}))
    res = runner.invoke(app, ["ingest", "nuscenes", str(root), "--version", "v1.0-mini",
                              "--store", str(tmp_path / "s"), "--splits", str(splits)])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["info", "nuscenes-v1.0-mini", "--store", str(tmp_path / "s"),
                              "--json"])
    assert set(json.loads(res.stdout)["splits"]) == {"mine", "rest"}
    splits.write_text("[1, 2]")
    res = runner.invoke(app, ["ingest", "nuscenes", str(root), "--version", "v1.0-mini",
                              "--store", str(tmp_path / "s"), "--splits", str(splits)])
    assert res.exit_code == 2 and "split-lists JSON" in res.output
