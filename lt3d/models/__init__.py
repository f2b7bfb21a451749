"""lt3d's own learned models (torch): the LT3D CenterPoint and the shared training machinery.

This package and the learned detectors' adapters are the only places that import torch (an
import-linter contract), and they do so inside functions or in modules the CLI imports only
when a command runs (``lt3d --help`` loads no torch).

* :mod:`lt3d.models.config`: TOML model configs as frozen dataclasses (no torch).
* :mod:`lt3d.models.checkpoint`: safetensors weights + JSON card; validated loading.
* :mod:`lt3d.models.training`: the deterministic AdamW + one-cycle loop, resumable.
* :mod:`lt3d.models.centerpoint`: the pillar CenterPoint with the grouped / grouping-free heads.
"""
