"""Summaries of an ingested dataset: samples, scenes and class counts per group and split."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import duckdb

from lt3d.errors import UnknownName
from lt3d.io.store import Dataset
from lt3d.taxonomy import load_taxonomy


@dataclass(frozen=True)
class DatasetSummary:
    """Counts of one dataset.

    Attributes:
        name: dataset name.
        splits: split (or ``"(none)"``) -> {"scenes", "samples", "annotations"}.
        classes: rows (class, group, split, count) under the taxonomy, in taxonomy order.
        taxonomy: the taxonomy the classes are counted under.
        unmapped: raw category -> count of annotations with no class under the taxonomy.
        raw_taxonomy: how the raw categories were mapped at ingestion (``nuscenes``, ``lyft``);
            ``None`` for a dataset whose manifest does not record it.
    """

    name: str
    splits: dict[str, dict[str, int]]
    classes: list[tuple[str, str | None, str, int]]
    taxonomy: str
    unmapped: dict[str, int]
    raw_taxonomy: str | None = None

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        return {
            "name": self.name,
            "taxonomy": self.taxonomy,
            "raw_taxonomy": self.raw_taxonomy,
            "splits": self.splits,
            "classes": [
                {"class": c, "group": g, "split": s, "count": n} for c, g, s, n in self.classes
            ],
            "unmapped": self.unmapped,
        }


def summarize(dataset: Dataset, taxonomy: str | None = "nuscenes-lt3d") -> DatasetSummary:
    """Count scenes, samples and annotations per split, and annotations per class and split.

    ``taxonomy`` None: the dataset's first taxonomy (``av2-lt3d`` for an AV2 dataset).

    Raises:
        UnknownName: no such taxonomy, or the dataset has no class column of it.
    """
    known = dataset.manifest.get("taxonomies")
    if taxonomy is None:
        taxonomy = str(known[0]) if isinstance(known, list) and known else "nuscenes-lt3d"
    tax = load_taxonomy(taxonomy)
    if isinstance(known, list) and taxonomy not in known:
        raise UnknownName(
            f"dataset {dataset.name!r}: expected one of its taxonomies {known}, got {taxonomy!r}"
        )
    col = dataset.class_column(taxonomy)
    con = duckdb.connect()
    try:
        params = {
            "samples": str(dataset.table_path("samples")),
            "annotations": str(dataset.table_path("annotations")),
        }
        rows = con.execute(
            """
            with s as (select sample_token, scene_token, coalesce(split, '(none)') split
                       from read_parquet($samples)),
                 a as (select sample_token from read_parquet($annotations))
            select s.split, count(distinct s.scene_token), count(distinct s.sample_token),
                   count(a.sample_token)
            from s left join a using (sample_token)
            group by s.split order by s.split
            """,
            params,
        ).fetchall()
        splits = {
            str(r[0]): {"scenes": int(r[1]), "samples": int(r[2]), "annotations": int(r[3])}
            for r in rows
        }
        rows = con.execute(
            f"""
            select a.{col}, coalesce(s.split, '(none)'), count(*)
            from read_parquet($annotations) a join read_parquet($samples) s using (sample_token)
            where a.{col} is not null group by all
            """,
            params,
        ).fetchall()
        counts = {(str(c), str(s)): int(n) for c, s, n in rows}
        unmapped_rows = con.execute(
            f"select raw_category, count(*) from read_parquet($annotations) "
            f"where {col} is null group by all order by 1",
            {"annotations": params["annotations"]},
        ).fetchall()
    finally:
        con.close()
    classes = [(c, tax.group_of(c), s, counts.get((c, s), 0)) for c in tax.classes for s in splits]
    raw = dataset.manifest.get("raw_taxonomy")
    return DatasetSummary(
        dataset.name,
        splits,
        classes,
        taxonomy,
        {str(r): int(n) for r, n in unmapped_rows},
        str(raw) if raw is not None else None,
    )
