"""generate(): determinism, arguments, the data root, scene names and instance allocation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lt3d.synth import SUMMARY_FILE, generate
from lt3d.synth.catalog import load_catalog
from lt3d.synth.generate import Tokens, _load_splits, allocate_instances, choose_scenes


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_same_seed_same_bytes_other_seed_differs(tmp_path: Path) -> None:
    a = generate(tmp_path / "a", scenes=1, samples_per_scene=2, seed=7)
    b = generate(tmp_path / "b", scenes=1, samples_per_scene=2, seed=7)
    c = generate(tmp_path / "c", scenes=1, samples_per_scene=2, seed=8)
    files_a, files_b, files_c = (_files(tmp_path / n) for n in "abc")
    assert a == b
    assert files_a.keys() == files_b.keys()
    for name, data in files_a.items():
        assert data == files_b[name], name
    assert a["seed"] == 7 and c["seed"] == 8
    table = f"{a['version']}/sample_annotation.json"
    assert files_a[table] != files_c[table]


def test_regenerate_into_the_same_root(tmp_path: Path) -> None:
    root = tmp_path / "world"
    generate(root, scenes=1, samples_per_scene=2, seed=3)
    first = _files(root)
    (root / "samples" / "stale.txt").write_text("left over")
    generate(root, scenes=1, samples_per_scene=2, seed=3)
    assert _files(root) == first


def test_refuses_a_foreign_root(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("not a synthetic world")
    with pytest.raises(FileExistsError, match="expected an empty folder"):
        generate(tmp_path, scenes=1, samples_per_scene=2)
    (tmp_path / SUMMARY_FILE).write_text(json.dumps({"simulated": False}))
    with pytest.raises(FileExistsError):
        generate(tmp_path, scenes=1, samples_per_scene=2)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"scenes": 0}, "scenes: expected >= 1, got 0"),
        ({"samples_per_scene": 0}, "samples_per_scene: expected >= 1, got 0"),
        ({"seed": -1}, "seed: expected >= 0, got -1"),
        ({"scenes": 10_000}, "scenes: expected 1..850, got 10000"),
    ],
    ids=["no-scenes", "no-samples", "negative-seed", "too-many-scenes"],
)
def test_bad_arguments(tmp_path: Path, kwargs: dict[str, int], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        generate(tmp_path / "w", **kwargs)
    assert not (tmp_path / "w").exists()


@pytest.mark.parametrize(
    ("n", "version", "n_train", "n_val"),
    [
        (1, "v1.0-mini", 1, 0),
        (2, "v1.0-mini", 1, 1),
        (10, "v1.0-mini", 8, 2),
        (11, "v1.0-trainval", 9, 2),
        (40, "v1.0-trainval", 34, 6),
    ],
)
def test_scene_names_come_from_the_official_splits(
    n: int, version: str, n_train: int, n_val: int
) -> None:
    splits = _load_splits()
    got_version, chosen = choose_scenes(np.random.default_rng(0), n, splits)
    assert got_version == version
    names = [name for name, _ in chosen]
    assert names == sorted(names) and len(set(names)) == n
    train_key, val_key = ("mini_train", "mini_val") if n <= 10 else ("train", "val")
    train = [name for name, s in chosen if s == train_key]
    val = [name for name, s in chosen if s == val_key]
    assert (len(train), len(val)) == (n_train, n_val)
    assert set(train) <= set(splits[train_key]) and set(val) <= set(splits[val_key])
    if n == 10:
        assert set(train) == set(splits["mini_train"]) and set(val) == set(splits["mini_val"])


def test_allocation_is_long_tailed_with_minimums() -> None:
    catalog = load_catalog()
    splits = ["train"] * 8 + ["val"] * 2
    alloc = allocate_instances(np.random.default_rng(1), catalog, splits)
    for split in ("train", "val"):
        members = [a for a, s in zip(alloc, splits, strict=True) if s == split]
        for name, cat in catalog.categories.items():
            total = sum(a.get(name, (0, 0))[0] for a in members)
            guaranteed = sum(a.get(name, (0, 0))[1] for a in members)
            assert total >= cat.min_per_split and guaranteed == cat.min_per_split, (split, name)
    totals = {name: sum(a.get(name, (0, 0))[0] for a in alloc) for name in catalog.categories}
    assert max(totals, key=totals.__getitem__) == "vehicle.car"
    share = totals["vehicle.car"] / sum(totals.values())
    assert 0.3 < share < 0.5


def test_tokens_are_seeded_32_hex() -> None:
    a, b = Tokens(0), Tokens(1)
    assert a("sample", 0, 1) == a("sample", 0, 1)
    assert a("sample", 0, 1) != a("sample", 0, 2) != b("sample", 0, 2)
    assert len(a("scene", 3)) == 32 and int(a("scene", 3), 16) >= 0
