"""A table's rows grouped by a key column, read once and sliced per key.

A stage that computes many scenes from one table (a dataset's annotations, an entry's
detections) filtering the whole table for each scene costs scenes x rows; grouping once costs
one sort, and each scene is then a zero-copy slice holding exactly the rows (in the same order)
that the filter would give.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc


@dataclass(frozen=True)
class RowGroups:
    """``table`` sorted (stably) by key; ``runs[key] = (start, count)``.

    Attributes:
        table: the rows, grouped by key; within a key, in their original order.
        runs: where each key's rows are.
    """

    table: pa.Table
    runs: dict[str, tuple[int, int]]

    def rows(self, key: str) -> pa.Table:
        """The rows of ``key`` (none for an unknown key), in their original order."""
        start, n = self.runs.get(key, (0, 0))
        return self.table.slice(start, n)


def group_rows(table: pa.Table, keys: pa.ChunkedArray | pa.Array) -> RowGroups:
    """Group ``table`` by ``keys`` (one string per row; rows with a null key are left out)."""
    arr = keys.combine_chunks() if isinstance(keys, pa.ChunkedArray) else keys
    enc = pc.dictionary_encode(arr)
    n_keys = len(enc.dictionary)
    valid = np.asarray(enc.indices.is_valid().to_numpy(zero_copy_only=False), dtype=bool)
    codes = np.where(valid, enc.indices.fill_null(0).to_numpy(zero_copy_only=False),
                     n_keys).astype(np.int64)
    order = np.argsort(codes, kind="stable")
    counts = np.bincount(codes, minlength=n_keys + 1)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    runs = {str(k): (int(starts[i]), int(counts[i]))
            for i, k in enumerate(enc.dictionary.to_pylist())}
    return RowGroups(table.take(pa.array(order)), runs)


def group_by_sample_scene(table: pa.Table, samples: pa.Table) -> RowGroups:
    """Group rows keyed by ``sample_token`` by their sample's scene.

    ``samples``: the dataset's ``sample_token`` and ``scene_token``; rows of unknown samples
    are left out.
    """
    at = pc.index_in(table.column("sample_token"), value_set=samples.column("sample_token"))
    return group_rows(table, pc.take(samples.column("scene_token"), at))
