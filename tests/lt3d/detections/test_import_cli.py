"""``lt3d detections import``: ``--key-out``, and samples of a scene that is in no split."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from lt3d.data import SplitLists
from lt3d.detections.formats import read_coco, read_nusc, read_txt
from lt3d.errors import InputError
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.store import Dataset, Store

runner = CliRunner()


def test_import_key_out(tmp_path: Path, world: Any,
                        submission: Callable[..., dict[str, Any]]) -> None:
    from lt3d.cli import app

    store = world.copy_into(tmp_path / "store").root
    src = tmp_path / "s.json"
    src.write_text(json.dumps(submission()))
    key_file = tmp_path / "keys" / "lidar.key"
    args = ["detections", "import", "nusc", str(src), "--dataset", "synth", "--split", "all",
            "--name", "centerpoint", "--store", str(store), "--key-out", str(key_file)]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    key = res.stdout.split(":")[0]
    assert key_file.read_text() == key + "\n"
    key_file.unlink()
    res = runner.invoke(app, args)  # cached: the key is written all the same
    assert res.exit_code == 0 and "cached" in res.stdout and key_file.read_text() == key + "\n"


@pytest.fixture(scope="module")
def partial(world: Any, tmp_path_factory: pytest.TempPathFactory) -> tuple[Dataset, list[str]]:
    """The world ingested with only its first scene in a split (``some``); (dataset, names)."""
    root = world.dataset.dataroot
    version = world.dataset.manifest["version"]
    names = [s["name"] for s in json.loads((root / version / "scene.json").read_text())]
    store = tmp_path_factory.mktemp("partial") / "store"
    splits = SplitLists("test", "test splits", {"some": (names[0],)}, {})
    ingest_nuscenes(root, version, store, name="partial", splits=splits)
    return Store(store).open_dataset("partial"), names


def test_sample_of_a_scene_in_no_split_is_named(
        tmp_path: Path, world: Any, partial: tuple[Dataset, list[str]],
        submission: Callable[..., dict[str, Any]]) -> None:
    ds, names = partial
    samples = ds.read("samples").to_pylist()
    outside = next(s for s in samples if s["scene_name"] == names[1])
    doc = submission()
    doc["results"] = {s["sample_token"]: doc["results"][s["sample_token"]]
                      for s in samples if s["scene_name"] in (names[0], names[1])}
    p = tmp_path / "s.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(InputError) as exc:
        read_nusc(p, ds, "some")
    want = (f"expected a sample of split 'some', got sample {outside['sample_token']} of scene "
            f"{names[1]!r} ({outside['scene_token']}), which is in no split")
    assert want in str(exc.value)
    assert (exc.value.record, exc.value.field) == (outside["sample_token"], "results")
    # The 2D formats say the same.
    im = next(r for r in ds.read("sensors").to_pylist()
              if r["sample_token"] == outside["sample_token"] and r["modality"] == "camera")
    coco = tmp_path / "c.json"
    coco.write_text(json.dumps([{"image_id": im["file_path"], "category_id": 1,
                                 "bbox": [1.0, 2.0, 3.0, 4.0], "score": 0.5}]))
    with pytest.raises(InputError, match="which is in no split") as exc:
        read_coco(coco, ds, "some")
    assert f"scene {names[1]!r}" in str(exc.value) and exc.value.field == "image_id"
    folder = tmp_path / "txt"
    folder.mkdir()
    (folder / f"{outside['sample_token']}@{im['channel']}.txt").write_text("0 1 2 3 4 0.5\n")
    with pytest.raises(InputError, match="which is in no split"):
        read_txt(folder, ds, "some")


def test_sample_of_another_split_names_it(tmp_path: Path, world: Any,
                                          submission: Callable[..., dict[str, Any]]) -> None:
    p = tmp_path / "s.json"
    p.write_text(json.dumps(submission()))
    with pytest.raises(InputError, match=r"got a sample of another split \('all'\)"):
        read_nusc(p, world.dataset, "one")
