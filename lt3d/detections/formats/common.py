"""What the detection formats share: JSON loading, split checks, JSON text, output files."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.detections.lookup import dataset_samples
from lt3d.detections.tables import Detections2D, Detections3D, DetectionValueError
from lt3d.errors import InputError
from lt3d.io.store import Dataset
from lt3d.typing import NDArrayF64, NDArrayI64


def is_number(v: Any) -> TypeGuard[int | float]:
    """A JSON number as Python's json gives it (an int or a float, not a bool)."""
    return isinstance(v, int | float) and not isinstance(v, bool)


class _DuplicateKey(Exception):
    def __init__(self, key: str) -> None:
        self.key = key


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


def load_json(path: Path, what: str) -> Any:
    """A small JSON file (COCO results, category and image lists), refusing repeated keys.

    Raises:
        InputError: the file cannot be read, is not JSON, or repeats a key in an object.
    """
    try:
        return json.loads(path.read_bytes(), object_pairs_hook=_no_duplicates)
    except OSError as exc:
        raise InputError(f"cannot read {what}: {exc.strerror}", file=str(path)) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(
            f"expected a JSON {what}, got malformed JSON ({exc})", file=str(path)
        ) from None
    except _DuplicateKey as exc:
        raise InputError(
            f"expected unique keys, got {exc.key!r} twice", file=str(path), record=exc.key
        ) from None


def check_output_file(path: str | Path) -> Path:
    """Refuse an export target that is a folder (the export writes one file, atomically).

    Raises:
        InputError: ``path`` is an existing directory.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError("expected a file to write the export to, got a directory",
                         file=str(path), field="--out")
    return path


def first(mask: Any) -> int | None:
    """The first true position of a boolean array (None if none)."""
    hits = np.nonzero(np.asarray(mask))[0]
    return int(hits[0]) if len(hits) else None


def remap(
    exc: DetectionValueError, origin: str, fields: Mapping[str, str], record: str
) -> InputError:
    """A container's value error as an error of the file: its record and its field name."""
    return InputError(
        exc.reason, file=origin, record=record, field=fields.get(exc.field or "", exc.field)
    )


def split_sample_positions(dataset: Dataset, split: str, tokens: Any) -> tuple[Any, Any, Any]:
    """Per token: its samples-table row (null if unknown), its scene, whether it is in the split."""
    samples = dataset_samples(dataset, split)
    pos = pc.index_in(tokens, value_set=samples.column("sample_token"))
    in_split = samples.column("in_split").combine_chunks().take(pos)
    return pos, samples.take(pc.fill_null(pos, 0)).column("scene_token"), in_split


def not_in_split(dataset: Dataset, sample_token: str) -> str:
    """What a sample of the dataset is, said when it is not one of the split asked for.

    ``got a sample of another split ('mini_train')``, or, for a sample of a scene in no split
    (ingestion tolerates those), ``got sample <token> of scene '<name>' (<scene token>), which is
    in no split``.
    """
    t = dataset.read("samples", columns=["sample_token", "scene_token", "scene_name", "splits"])
    row = first(pc.equal(t.column("sample_token"), sample_token).to_numpy(zero_copy_only=False))
    if row is None:  # pragma: no cover - the callers pass samples of the dataset
        return "got a sample of no split"
    rec = t.slice(row, 1).to_pylist()[0]
    if not rec["splits"]:
        return (
            f"got sample {sample_token} of scene {rec['scene_name']!r} ({rec['scene_token']}), "
            "which is in no split"
        )
    return f"got a sample of another split ({', '.join(repr(s) for s in rec['splits'])})"


def canonical_order(dets: Detections3D | Detections2D, samples: pa.Table) -> NDArrayI64:
    """Row order by sample (``samples`` order), then channel (2D), then ``detection_index``.

    Samples not in ``samples`` come last.
    """
    pos = pc.index_in(dets.sample_token, value_set=samples.column("sample_token"))
    pos_np = np.asarray(pos.fill_null(len(samples)).to_numpy(zero_copy_only=False), dtype=np.int64)
    keys: list[Any] = [dets.detection_index]
    if isinstance(dets, Detections2D):
        chan = dets.channel
        keys.append(
            np.asarray(
                pc.rank(chan, sort_keys="ascending", tiebreaker="dense").to_numpy(
                    zero_copy_only=False
                ),
                dtype=np.int64,
            )
        )
    keys.append(pos_np)
    return np.lexsort(tuple(keys)).astype(np.int64)


# -- JSON text, built column-wise ----------------------------------------------------------------
def json_numbers(values: NDArrayF64) -> Any:
    """(N,) floats as JSON number text: shortest round-trip form, NaN as ``NaN``."""
    s = pc.cast(pa.array(np.ascontiguousarray(values, dtype=np.float64)), pa.large_string())
    integral = pc.match_substring_regex(s, r"^-?[0-9]+$")
    s = pc.if_else(integral, pc.binary_join_element_wise(s, text(".0"), text("")), s)
    for arrow_text, json_text in (("nan", "NaN"), ("inf", "Infinity"), ("-inf", "-Infinity")):
        s = pc.if_else(pc.equal(s, arrow_text), text(json_text), s)
    return s


def text(value: str) -> Any:
    """A large-string scalar (to join with text columns)."""
    return pa.scalar(value, pa.large_string())


def json_strings(values: Any, null: str = "null") -> Any:
    """(N,) Arrow strings as JSON string literals (escaped once per distinct value)."""
    enc = values.dictionary_encode()
    texts = [json.dumps(v) if v is not None else null for v in enc.dictionary.to_pylist()]
    lit = pa.array(texts, pa.large_string()).take(enc.indices)
    if values.null_count:
        lit = pc.fill_null(lit, text(null))
    return lit


def concat_text(*parts: Any) -> Any:
    """Row-wise concatenation of text columns and literal strings."""
    return pc.binary_join_element_wise(
        *(text(p) if isinstance(p, str) else p for p in parts), text("")
    )
