"""``--preset av2`` on an ingested AV2 dataset (``--dataset/--split``), and the box-file writer.

The golden case ``outside_roi`` (both fixture logs, boxes in and out of the ROI) is evaluated
from the store (GT of the split, poses and maps from ``<dataset>/av2/``): its detections' ROI
filtering must be av2's; a detection of a sweep that is not a sample of the split is refused.
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pytest

from lt3d.errors import InputError
from lt3d.io.av2.boxes import read_av2_boxes, write_av2_boxes
from lt3d.metrics.av2.run import run_evaluate_av2

TESTS = Path(__file__).resolve().parents[2]
GOLDEN = TESTS / "golden" / "av2" / "outside_roi"


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from lt3d.io.av2.ingest import ingest_av2

    root = tmp_path_factory.mktemp("av2")
    (root / "val").symlink_to(TESTS / "fixtures" / "av2" / "val", target_is_directory=True)
    st = root / "store"
    ingest_av2(root, "val", st, name="av2-fixture")
    return st


def test_dataset_path_matches_av2(store: Path, tmp_path: Path) -> None:
    """GT, poses and maps from the store; the detections' ROI filtering is av2's.

    The store holds every GT box of the fixture logs (av2's GT is the case's own subset), so
    the numbers differ; a detection's ``is_evaluated`` (range, cap, ROI) does not depend on the
    GT, and equals the one av2 returned with the ROI on.
    """
    import numpy as np
    import pyarrow.feather as feather

    res, summary = run_evaluate_av2(GOLDEN / "dts.feather", "av2", tmp_path / "out",
                                    dataset="av2-fixture", split="val", store=store)
    assert summary["inputs"]["num_ground_truth"] == 23442
    ref = feather.read_table(GOLDEN / "roi_dts.feather")
    rows = ref.column("row").to_numpy()
    want = ref.column("is_evaluated").to_numpy().astype(bool)
    assert np.array_equal(res.dts.column("is_evaluated").to_numpy()[rows], want)
    assert 0 < int(want.sum()) < len(want)  # some boxes are outside the ROI
    written = json.loads((tmp_path / "out" / "metrics_summary.json").read_text())
    assert written["dataset"]["split"] == "val" and written["roi"] is True
    assert written["categories"]["PEDESTRIAN"] == res.metrics["PEDESTRIAN"]


def test_sweep_not_in_split_is_refused(store: Path, tmp_path: Path) -> None:
    """A detection whose (log_id, timestamp_ns) is no sample of the split: InputError."""
    dts = read_av2_boxes(GOLDEN / "dts.feather", "dts")
    ts = dts.column("timestamp_ns").to_pylist()
    ts[3] = ts[3] + 1
    bad = dts.set_column(dts.schema.get_field_index("timestamp_ns"), "timestamp_ns",
                         pa.array(ts, pa.int64()))
    path = write_av2_boxes(bad, tmp_path / "bad.feather")
    with pytest.raises(InputError, match=r"row 3.*timestamp_ns.*not a sample of the split"):
        run_evaluate_av2(path, "av2", tmp_path / "out", dataset="av2-fixture", split="val",
                         store=store)
    assert not (tmp_path / "out").exists()


def test_write_av2_boxes_round_trip_and_bytes(tmp_path: Path) -> None:
    """write -> read gives the same table; writing twice gives the same bytes."""
    dts = read_av2_boxes(GOLDEN / "dts.feather", "dts")
    a = write_av2_boxes(dts, tmp_path / "a.feather")
    b = write_av2_boxes(dts, tmp_path / "b.feather")
    assert a.read_bytes() == b.read_bytes()
    assert read_av2_boxes(a, "dts").equals(dts)


def test_av2_lt3d_groups_from_train_counts(store: Path, tmp_path: Path) -> None:
    """Many / Medium / Few from the given train counts (> 50000, < 5000), means of mAP_H.

    Without counts the summary has no groups and says where they come from; with them each
    group's value is the plain mean of its categories' hierarchical APs at that level.
    """
    from lt3d.metrics.av2.run import load_train_counts

    _res, plain = run_evaluate_av2(GOLDEN / "dts.feather", "av2-lt3d", None,
                                   dataset="av2-fixture", split="val", store=store)
    assert plain["groups"] == {} and "--train-counts" in plain["warnings"][-1]
    counts = {"REGULAR_VEHICLE": 60000, "PEDESTRIAN": 50001, "BOLLARD": 50000, "SIGN": 4999}
    path = tmp_path / "counts.json"
    path.write_text(json.dumps(counts))
    _res, s = run_evaluate_av2(GOLDEN / "dts.feather", "av2-lt3d", None, dataset="av2-fixture",
                               split="val", store=store, train_counts=load_train_counts(path))
    assert s["group_of"]["REGULAR_VEHICLE"] == s["group_of"]["PEDESTRIAN"] == "Many"
    assert s["group_of"]["BOLLARD"] == "Medium"
    assert s["group_of"]["SIGN"] == s["group_of"]["DOG"] == "Few"  # a missing class counts 0
    for level, per_cat in s["hierarchy"].items():
        aps = per_cat["label_aps"]
        for grp in ("Many", "Medium", "Few"):
            members = [aps[c] for c, g in s["group_of"].items() if g == grp]
            assert s["groups"][grp][level] == pytest.approx(sum(members) / len(members))
    assert s["groups_source"].startswith("given train-split counts")


@pytest.mark.parametrize(("text", "message"), [
    ('{"REGULAR_VEHICLE": -1}', "expected a count"),
    ('{"CAR": 3}', "expected an AV2 category, got 'CAR'"),
    ("[1, 2]", "expected a JSON object"),
    ("{", "malformed JSON"),
])
def test_bad_train_counts(tmp_path: Path, text: str, message: str) -> None:
    from lt3d.metrics.av2.run import load_train_counts

    path = tmp_path / "counts.json"
    path.write_text(text)
    with pytest.raises(InputError, match=message) as e:
        load_train_counts(path)
    assert e.value.file == str(path) and e.value.field == "--train-counts"


def test_two_split_dataset_gives_groups_from_its_train_logs(tmp_path: Path) -> None:
    """``ingest av2 --split train --split val``: evaluating val groups by the train logs' counts."""
    import pyarrow.feather as feather

    from lt3d.io.av2.ingest import ingest_av2
    from lt3d.io.store import Store

    logs = sorted((TESTS / "fixtures" / "av2" / "val").iterdir())
    root = tmp_path / "av2"
    for split, log in (("train", logs[0]), ("val", logs[1])):
        (root / split).mkdir(parents=True)
        (root / split / log.name).symlink_to(log, target_is_directory=True)
    st = tmp_path / "store"
    res = ingest_av2(root, ["val", "train"], st)
    assert res.name == "av2-train-val" and res.logs == [logs[0].name, logs[1].name]
    scenes = Store(st).open_dataset(res.name).read("scenes").to_pydict()
    assert dict(zip(scenes["scene_token"], scenes["splits"], strict=True)) == {
        logs[0].name: ["train"], logs[1].name: ["val"]}
    train = feather.read_table(logs[0] / "annotations.feather").column("category").to_pylist()
    want = {c: train.count(c) for c in set(train)}
    from lt3d.metrics.av2.hierarchy import av2_groups

    dts = read_av2_boxes(GOLDEN / "dts.feather", "dts")
    val_only = dts.filter(pc.equal(dts.column("log_id"), logs[1].name))
    path = write_av2_boxes(val_only, tmp_path / "val.feather")
    _r, s = run_evaluate_av2(path, "av2-lt3d", None, dataset=res.name, split="val", store=st)
    assert s["inputs"]["num_ground_truth"] == feather.read_table(
        logs[1] / "annotations.feather").num_rows
    assert s["group_of"] == {c: g for c, g in av2_groups(want).items() if c in s["group_of"]}
    assert s["groups_source"].startswith(f"train-split GT box counts of dataset {res.name}")
