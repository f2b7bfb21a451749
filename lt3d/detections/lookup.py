"""Dataset facts the detection stage needs: the split's scenes and samples, the camera images."""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.errors import InputError, UnknownName
from lt3d.io.store import Dataset, in_split
from lt3d.taxonomy import load_taxonomy


def split_scenes(dataset: Dataset, split: str) -> list[str]:
    """Scene tokens of a split, in the scene table's order.

    Raises:
        InputError: no scene of the dataset is in the split.
    """
    scenes = dataset.read("scenes", columns=["scene_token", "splits"])
    tokens: list[str] = (
        scenes.filter(in_split(scenes.column("splits"), split)).column("scene_token").to_pylist()
    )
    if not tokens:
        raise InputError(
            f"expected a split of dataset {dataset.name!r}, got {split!r} (no scene in it)",
            file=str(dataset.table_path("scenes")),
            field="splits",
        )
    return tokens


def dataset_samples(dataset: Dataset, split: str | None = None) -> pa.Table:
    """Every sample of the dataset, in sample-table order.

    Returns:
        Columns ``sample_token``, ``scene_token``, ``sample_index`` (position in its scene) and
        ``in_split`` (whether the sample is in ``split``; all false without one).
    """
    t = dataset.read("samples", columns=["sample_token", "scene_token", "sample_index", "splits"])
    mask = (
        in_split(t.column("splits"), split)
        if split is not None
        else pa.array(np.zeros(t.num_rows, dtype=bool))
    )
    return t.select(["sample_token", "scene_token", "sample_index"]).append_column(
        "in_split", mask
    )


def camera_images(dataset: Dataset) -> pa.Table:
    """The key-frame camera images: ``sample_data_token, sample_token, channel, file_path``."""
    t = dataset.read(
        "sensors", columns=["sample_data_token", "sample_token", "channel", "modality", "file_path"]
    )
    t = t.filter(pc.equal(t.column("modality"), "camera"))
    return t.select(["sample_data_token", "sample_token", "channel", "file_path"])


def image_key(sample_token: Any, channel: Any) -> Any:
    """``<sample_token>@<channel>`` per row (the reference's per-image file stem)."""
    return pc.binary_join_element_wise(sample_token, channel, "@")


def check_taxonomy(dataset: Dataset, taxonomy: str) -> None:
    """Check that ``taxonomy`` exists and is one of the dataset's taxonomies.

    Raises:
        UnknownName: no such taxonomy, or the dataset's manifest lists its taxonomies and this is
            not one of them.
    """
    load_taxonomy(taxonomy)
    known = dataset.manifest.get("taxonomies")
    if isinstance(known, list) and taxonomy not in known:
        raise UnknownName(
            f"dataset {dataset.name!r}: expected one of its taxonomies {known}, got {taxonomy!r}"
        )
