"""``lt3d ingest nuscenes`` on Lyft tables, ``lt3d info`` of them, and the help text."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from lt3d.cli import app

LYFT = Path(__file__).parent / "fixtures" / "lyft_v1.01"


def _flat(text: str) -> str:
    """The text without rich's panel borders and line wrapping."""
    return " ".join(text.replace("│", " ").replace("╭", " ").replace("╰", " ").split())


@pytest.mark.parametrize("columns", ["200", "80"])
def test_ingest_help_shows_the_splits_format(columns: str) -> None:
    res = CliRunner(env={"COLUMNS": columns}).invoke(app, ["ingest", "nuscenes", "--help"])
    assert res.exit_code == 0, res.output
    text = _flat(res.output)
    assert 'Split lists JSON {"splits": {name: [scene names]}} (default official).' in text
    assert "--taxonomy" in text and "lyft" in text


def test_ingest_lyft_and_info(tmp_path: Path) -> None:
    runner = CliRunner()
    store = tmp_path / "store"
    res = runner.invoke(app, ["ingest", "nuscenes", str(LYFT), "--version", "v1.01-train",
                              "--store", str(store), "--name", "lyft"])
    assert res.exit_code == 0, res.output
    out = _flat(res.output)
    assert "ingested lyft" in out and "(raw taxonomy lyft)" in out
    assert "1 of 1 scene(s) in no split" in out and "--splits" in out  # the warning, on stderr
    res = runner.invoke(app, ["info", "lyft", "--store", str(store), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["raw_taxonomy"] == "lyft" and doc["unmapped"] == {}
    assert doc["splits"] == {"(none)": {"scenes": 1, "samples": 1, "annotations": 4}}
    rows = {r["class"]: r["count"] for r in doc["classes"]}
    assert rows["car"] == 4 and sum(rows.values()) == 4
    res = runner.invoke(app, ["info", "lyft", "--store", str(store)])
    assert res.exit_code == 0, res.output
    assert "raw taxonomy lyft" in _flat(res.output) and "scenes_without_split" in res.output


def test_ingest_taxonomy_option(tmp_path: Path) -> None:
    runner = CliRunner()
    store = tmp_path / "store"
    res = runner.invoke(app, ["ingest", "nuscenes", str(LYFT), "--version", "v1.01-train",
                              "--store", str(store), "--name", "raw", "--taxonomy", "nuscenes"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["info", "raw", "--store", str(store)])
    out = _flat(res.output)
    assert res.exit_code == 0 and "not mapped to a class: car 4" in out
    assert "no annotation has a nuscenes-lt3d class" in out
    res = runner.invoke(app, ["info", "raw", "--store", str(store), "--taxonomy", "av2-lt3d"])
    assert res.exit_code == 2 and "expected one of its taxonomies" in _flat(res.output)
    res = runner.invoke(app, ["ingest", "nuscenes", str(LYFT), "--version", "v1.01-train",
                              "--store", str(store), "--taxonomy", "kitti"])
    assert res.exit_code == 2 and "unknown raw taxonomy 'kitti'" in _flat(res.output)
