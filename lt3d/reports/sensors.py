"""Whether a dataset comes with its sensor files (light: the report stage asks before drawing).

A metadata-only dataset (``lt3d synth --metadata-only``, a nuScenes metadata download) has the
tables without the sensor files: the report's gallery draws its examples in BEV only.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

#: The note of an example without its camera image in a dataset without sensor files.
NO_IMAGES = "no images in a metadata-only dataset"
#: Camera rows :func:`has_images` looks for on disk.
_PROBE_ROWS = 16


def has_images(dataroot: Path, sensors: pa.Table | Callable[[], pa.Table]) -> bool:
    """Whether the dataset root holds camera images (False for a metadata-only dataset).

    A synthetic world says so in its ``lt3d_synth.json`` (``parameters.metadata_only``); for
    another dataset, whether any of the first camera rows' files exists (a metadata-only
    download has none; a dataset with some files missing still has images). ``sensors``: the
    dataset's ``sensors`` rows (``file_path``, ``camera_intrinsic``), or what reads them.
    """
    summary = Path(dataroot) / "lt3d_synth.json"
    if summary.is_file():
        try:
            params = json.loads(summary.read_text()).get("parameters") or {}
        except (OSError, ValueError, AttributeError):
            params = {}
        return not bool(params.get("metadata_only", False))
    if callable(sensors):
        sensors = sensors()
    cams = sensors.filter(pc.field("camera_intrinsic").is_valid())
    paths = cams.slice(0, _PROBE_ROWS).column("file_path").to_pylist()
    return not paths or any((Path(dataroot) / str(p)).is_file() for p in paths)
