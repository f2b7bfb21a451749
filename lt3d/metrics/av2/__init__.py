"""Argoverse 2 detection evaluation.

* :mod:`lt3d.metrics.av2.config`: the AV2 presets (``presets/av2.toml``, ``av2-lt3d.toml``);
* :mod:`lt3d.metrics.av2.official`: av2 0.3.6's ``evaluate``, exactly (vectorised);
* :mod:`lt3d.metrics.av2.roi`: the map's region-of-interest raster and the box-in-ROI test;
* :mod:`lt3d.metrics.av2.run`: ``lt3d evaluate --preset av2|av2-lt3d``.
"""
