"""Regenerate ``lt3d/data/splits/nuscenes.json`` from the official nuScenes devkit.

The scene-name split lists are facts of the nuScenes dataset, published in nuscenes-devkit 1.2.0
(``nuscenes/utils/splits.py``). Two ways to run this script, both give the same file:

* inside the devkit's virtual environment (``bench/refenv.sh devkit``)::

      bench/.venv-devkit/bin/python scripts/gen_nuscenes_splits.py

  which calls ``nuscenes.utils.splits.create_splits_scenes()``;
* with the path of ``splits.py`` from the devkit wheel (``pip download --no-deps
  nuscenes-devkit==1.2.0`` and unzip it)::

      python scripts/gen_nuscenes_splits.py --splits-py PATH/nuscenes/utils/splits.py

  which reads the list literals with :mod:`ast` (nothing of the file is executed).
"""

from __future__ import annotations

import argparse
import ast
import json
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "lt3d" / "data" / "splits" / "nuscenes.json"
SPLITS = ("train", "val", "test", "mini_train", "mini_val", "train_detect", "train_track")


def _from_ast(path: Path) -> dict[str, list[str]]:
    tree = ast.parse(path.read_text())
    lists: dict[str, list[str]] = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1:
            target = node.targets[0]
            if isinstance(target, ast.Name) and isinstance(node.value, ast.List):
                lists[target.id] = [ast.literal_eval(e) for e in node.value.elts]
    # ``train`` is defined as sorted(set(train_detect + train_track)) in the devkit.
    lists["train"] = sorted(set(lists["train_detect"] + lists["train_track"]))
    return {k: lists[k] for k in SPLITS}


def _from_devkit() -> dict[str, list[str]]:
    from nuscenes.utils.splits import create_splits_scenes  # type: ignore[import-not-found]

    splits = create_splits_scenes()
    return {k: list(splits[k]) for k in SPLITS}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--splits-py", type=Path, default=None)
    args = parser.parse_args()
    splits = _from_ast(args.splits_py) if args.splits_py else _from_devkit()
    if len(set(splits["train"] + splits["val"] + splits["test"])) != 1000:
        raise SystemExit("expected 1000 distinct scenes in train + val + test")
    doc = {
        "name": "nuscenes",
        "provenance": "nuscenes-devkit 1.2.0, nuscenes/utils/splits.py create_splits_scenes(); "
        "regenerate with scripts/gen_nuscenes_splits.py",
        "splits": splits,
        "versions": {
            "v1.0-mini": ["mini_train", "mini_val"],
            "v1.0-trainval": ["train", "val"],
            "v1.0-test": ["test"],
        },
        "versions_provenance": "the splits the devkit evaluates on for each nuScenes version "
        "(nuscenes/eval/detection/utils.py and evaluate.py split checks)",
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(doc, indent=1) + "\n")
    print({k: len(v) for k, v in splits.items()})


if __name__ == "__main__":
    main()
