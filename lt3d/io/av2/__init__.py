"""Argoverse 2 (sensor dataset): ingestion into the store and its AV2 side tables.

* :mod:`lt3d.io.av2.ingest`: ``lt3d ingest av2`` (the layout, the tables, the side tables, the
  ``sample_token`` rule :func:`lt3d.io.av2.ingest.sample_token`);
* :mod:`lt3d.io.av2.feather`: reading and validating AV2's feather tables (columns, dtypes,
  nulls, NaN), errors naming the file, the row and the field;
* :mod:`lt3d.io.av2.sweeps`: the points of a LiDAR sweep file (ego frame);
* :mod:`lt3d.io.av2.cli`: the ``lt3d ingest av2`` command.
"""
