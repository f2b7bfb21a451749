from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from lt3d.detections.cli import app as detections_app

runner = CliRunner()


@pytest.fixture
def cli() -> typer.Typer:
    root = typer.Typer()
    root.add_typer(detections_app, name="detections")
    return root


def test_import_ls_show_export_rm(cli: typer.Typer, tmp_path: Path, world: Any,
                                  submission: Callable[..., dict[str, Any]]) -> None:
    store = world.copy_into(tmp_path / "store").root
    src = tmp_path / "results_nusc.json"
    src.write_text(json.dumps(submission()))
    args = ["detections", "import", "nusc", str(src), "--dataset", "synth", "--split", "all",
            "--name", "centerpoint", "--store", str(store)]
    res = runner.invoke(cli, args)
    assert res.exit_code == 0, res.output
    key = res.stdout.split(":")[0]
    assert key.startswith("centerpoint-") and "computed" in res.stdout
    res = runner.invoke(cli, [*args[:-4], "--detector", "centerpoint", "--store", str(store)])
    assert res.exit_code == 0 and f"{key}: cached" in res.stdout, res.output

    res = runner.invoke(cli, ["detections", "ls", "--store", str(store), "--json"])
    assert res.exit_code == 0, res.output
    listed = json.loads(res.stdout)
    assert [e["key"] for e in listed["entries"]] == [key] and listed["interrupted"] == {}
    assert listed["entries"][0]["rows"] == 2 * (len(world.samples) - 1)
    res = runner.invoke(cli, ["detections", "ls", "--store", str(store)])
    assert res.exit_code == 0 and "centerpoint" in res.stdout, res.output

    res = runner.invoke(cli, ["detections", "show", key[:16], "--store", str(store)])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["key"] == key

    out = tmp_path / "export.json"
    res = runner.invoke(cli, ["detections", "export", key, "--format", "nusc", "--out", str(out),
                              "--store", str(store)])
    assert res.exit_code == 0, res.output
    assert list(json.loads(out.read_text())["results"]) == world.samples

    res = runner.invoke(cli, ["detections", "rm", key, "--store", str(store)])
    assert res.exit_code == 0 and f"removed {key}" in res.stdout
    res = runner.invoke(cli, ["detections", "ls", "--store", str(store)])
    assert "no cached detections" in res.stdout


def test_bad_input_exits_2_and_caches_nothing(cli: typer.Typer, tmp_path: Path, world: Any,
                                              submission: Callable[..., dict[str, Any]]) -> None:
    store = world.copy_into(tmp_path / "store").root
    doc = submission()
    doc["results"][world.samples[1]][0]["detection_name"] = "unicorn"
    src = tmp_path / "bad.json"
    src.write_text(json.dumps(doc))
    res = runner.invoke(cli, ["detections", "import", "nusc", str(src), "--dataset", "synth",
                              "--split", "all", "--name", "x", "--store", str(store)])
    assert res.exit_code == 2
    assert str(src) in res.stderr and f"{world.samples[1]}[0]" in res.stderr
    assert "detection_name" in res.stderr and "unicorn" in res.stderr
    assert not (store / "detections").exists()
    res = runner.invoke(cli, ["detections", "show", "nope", "--store", str(store)])
    assert res.exit_code == 2 and "no detections 'nope'" in res.stderr
    res = runner.invoke(cli, ["detections", "import", "coco", str(src), "--dataset", "nope",
                              "--split", "all", "--name", "x", "--store", str(store)])
    assert res.exit_code == 2 and "no dataset 'nope'" in res.stderr


def test_ls_and_rm_interrupted_run(cli: typer.Typer, tmp_path: Path, world: Any,
                                   make_3d: Callable[..., Any]) -> None:
    from lt3d.detections.cache import DetectionCache, DetectorSpec

    store = world.copy_into(tmp_path / "store")
    cache = DetectionCache(store)
    dets = make_3d()

    def compute(scene: str) -> Any:
        if scene == world.scenes[1]:
            raise KeyboardInterrupt
        return dets.subset(np.asarray(dets.scene_token.to_pylist()) == scene)

    spec = DetectorSpec("centerpoint", "1")
    with pytest.raises(KeyboardInterrupt):
        cache.run(spec, store.open_dataset("synth"), "all", compute)
    key = cache.key(spec, store.open_dataset("synth"), "all")
    res = runner.invoke(cli, ["detections", "ls", "--store", str(store.root)])
    assert res.exit_code == 0, res.output
    assert "no cached detections" in res.stdout
    assert f"interrupted run {key}: 1 scene(s) staged" in res.stdout
    res = runner.invoke(cli, ["detections", "rm", key, "--store", str(store.root)])
    assert res.exit_code == 0 and cache.partial_keys() == {}


def test_show_and_ls_json_strict_write_null_for_nan(cli: typer.Typer, tmp_path: Path,
                                                     world: Any,
                                                     make_3d: Callable[..., Any]) -> None:
    import pyarrow.compute as pc

    from lt3d.detections.cache import DetectionCache, DetectorSpec

    store = world.copy_into(tmp_path / "store").root
    dets = make_3d()
    entry = DetectionCache(store).run(
        DetectorSpec("nanny", "1"), world.dataset, "all",
        lambda s: dets.subset(pc.equal(dets.scene_token, s).to_numpy(zero_copy_only=False)),
        notes={"calibration_error": float("nan")})

    plain = runner.invoke(cli, ["detections", "show", entry.key, "--store", str(store)])
    assert plain.exit_code == 0 and '"calibration_error": NaN' in plain.stdout, plain.output
    strict = runner.invoke(cli, ["detections", "show", entry.key, "--store", str(store),
                                 "--json-strict"])
    assert strict.exit_code == 0, strict.output
    doc = json.loads(strict.stdout, parse_constant=lambda c: pytest.fail(f"bare {c}"))
    assert doc["notes"]["calibration_error"] is None
    listed = runner.invoke(cli, ["detections", "ls", "--store", str(store), "--json",
                                 "--json-strict"])
    assert listed.exit_code == 0 and "NaN" not in listed.stdout, listed.output
