"""Class maps: a model's integer labels -> the classes of an lt3d taxonomy (TOML, data).

A class map file::

    taxonomy = "nuscenes-lt3d"          # the taxonomy the classes belong to
    source = "..."                      # provenance (free text)
    [labels]                            # model label (an integer, as a TOML key) -> class
    0 = { name = "person", class = "adult" }
    2 = { name = "car", class = "car" }
    4 = { name = "airplane" }           # no class: the label is dropped (documented as such)

Labels the map does not list, and listed labels without a ``class``, are dropped. Unknown
classes, taxonomies, keys, and labels that are not integers are refused with an
:class:`~lt3d.errors.InputError` naming the file and the field (``labels.7.class``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lt3d.detectors.adapters.contract import read_toml
from lt3d.errors import InputError, UnknownName
from lt3d.taxonomy import load_taxonomy
from lt3d.typing import NDArrayI64

_TOP = {"taxonomy", "source", "labels"}
_ENTRY = {"name", "class"}


@dataclass(frozen=True)
class ClassMap:
    """A loaded class map.

    Attributes:
        path: the file.
        taxonomy: the taxonomy's name.
        classes: the taxonomy's classes (the codes' order).
        labels: model label -> class code in ``classes`` (mapped labels only).
        names: model label -> the model's name for it (where given).
    """

    path: Path
    taxonomy: str
    classes: tuple[str, ...]
    labels: dict[int, int]
    names: dict[int, str]

    def codes(self, labels: NDArrayI64) -> NDArrayI64:
        """Class code of each model label; -1 where the map drops it (vectorised)."""
        lab = np.asarray(labels, dtype=np.int64)
        if not self.labels:
            return np.full(lab.shape, -1, dtype=np.int64)
        keys = np.array(sorted(self.labels), dtype=np.int64)
        vals = np.array([self.labels[k] for k in keys], dtype=np.int64)
        pos = np.clip(np.searchsorted(keys, lab), 0, len(keys) - 1)
        return np.where(keys[pos] == lab, vals[pos], -1).astype(np.int64)

    def as_dict(self) -> dict[str, Any]:
        """The mapping as plain data (for the cache key)."""
        return {"taxonomy": self.taxonomy,
                "labels": {str(k): self.classes[v] for k, v in sorted(self.labels.items())}}


def load_class_map(path: str | Path) -> ClassMap:
    """Read and check a class map file (module docstring)."""
    p = Path(path)
    file = str(p)
    data = read_toml(p)
    unknown = sorted(set(data) - _TOP)
    if unknown:
        raise InputError(f"unknown key; expected one of {sorted(_TOP)}", file=file,
                         field=unknown[0])
    name = data.get("taxonomy")
    if not isinstance(name, str):
        raise InputError(f"expected a taxonomy name, got {name!r}", file=file, field="taxonomy")
    try:
        tax = load_taxonomy(name)
    except (UnknownName, InputError, FileNotFoundError) as exc:
        raise InputError(f"unknown taxonomy {name!r}: {exc}", file=file,
                         field="taxonomy") from None
    table = data.get("labels")
    if not isinstance(table, dict):
        raise InputError("expected a [labels] table", file=file, field="labels")
    labels: dict[int, int] = {}
    names: dict[int, str] = {}
    for key, entry in table.items():
        where = f"labels.{key}"
        try:
            label = int(key)
        except ValueError:
            raise InputError(f"expected an integer label as the key, got {key!r}", file=file,
                             field=where) from None
        if str(label) != key.strip():
            raise InputError(f"expected an integer label as the key, got {key!r}", file=file,
                             field=where)
        if not isinstance(entry, dict):
            raise InputError(f"expected a table {{ name = ..., class = ... }}, got {entry!r}",
                             file=file, field=where)
        bad = sorted(set(entry) - _ENTRY)
        if bad:
            raise InputError(f"unknown key; expected one of {sorted(_ENTRY)}", file=file,
                             field=f"{where}.{bad[0]}")
        if "name" in entry:
            if not isinstance(entry["name"], str):
                raise InputError(f"expected a string, got {entry['name']!r}", file=file,
                                 field=f"{where}.name")
            names[label] = entry["name"]
        if "class" in entry:
            cls = entry["class"]
            if not isinstance(cls, str) or cls not in tax.classes:
                raise InputError(f"unknown class {cls!r}; expected one of {list(tax.classes)}",
                                 file=file, field=f"{where}.class")
            labels[label] = tax.classes.index(cls)
    return ClassMap(p, name, tax.classes, labels, names)
