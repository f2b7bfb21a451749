"""Data files shipped with lt3d (split lists, ...), each with its provenance inside."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

from lt3d.errors import UnknownName


@dataclass(frozen=True)
class SplitLists:
    """Named scene-name split lists of a dataset family.

    Attributes:
        name: dataset family.
        provenance: where the lists come from.
        splits: split name -> scene names.
        versions: dataset version -> its primary splits, in priority order.
    """

    name: str
    provenance: str
    splits: dict[str, tuple[str, ...]]
    versions: dict[str, tuple[str, ...]]

    def splits_of(self, scene_name: str) -> tuple[str, ...]:
        """Every split containing the scene, in file order."""
        return tuple(s for s, names in self.splits.items() if scene_name in set(names))

    @staticmethod
    def from_doc(doc: dict[str, Any]) -> SplitLists:
        """Build from a JSON document ``{"name", "provenance", "splits", "versions"?}``."""
        return SplitLists(
            name=str(doc.get("name", "custom")),
            provenance=str(doc.get("provenance", "user-supplied")),
            splits={str(k): tuple(map(str, v)) for k, v in doc["splits"].items()},
            versions={str(k): tuple(map(str, v)) for k, v in doc.get("versions", {}).items()},
        )


@cache
def load_splits(name: str) -> SplitLists:
    """Load a shipped split-list file by dataset family name (``nuscenes``)."""
    res = resources.files("lt3d.data").joinpath("splits", f"{name}.json")
    if not res.is_file():
        raise UnknownName(f"no split lists for {name!r}")
    return SplitLists.from_doc(json.loads(res.read_text()))
