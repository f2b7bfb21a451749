"""Import and export of detection files, one module per format.

* :mod:`~lt3d.detections.formats.nusc`: nuScenes submission JSON (3D): import through the one
  reader of the format (:mod:`lt3d.io.submission`, shared with ``lt3d evaluate``), export.
* :mod:`~lt3d.detections.formats.av2`: AV2 box tables (``.feather``, ego frame; 3D): import,
  export.
* :mod:`~lt3d.detections.formats.coco`: COCO results JSON (2D): import, export.
* :mod:`~lt3d.detections.formats.txt`: the reference code's per-image text files (2D): import.
* :mod:`~lt3d.detections.formats.images`: what the 2D formats share (camera images, image and
  category lists); :mod:`~lt3d.detections.formats.common`: what all share (JSON loading and
  text, split checks, output files, the canonical row order).

Imports validate against the dataset and the taxonomy, and raise
:class:`~lt3d.errors.InputError` naming the file, the record and the field; nothing is returned
on error. Exports are written atomically; the same table gives the same bytes; import -> export
-> import gives the same table.
"""

from lt3d.detections.formats.av2 import read_av2, write_av2
from lt3d.detections.formats.coco import coco_bytes, read_coco, write_coco
from lt3d.detections.formats.common import canonical_order, check_output_file
from lt3d.detections.formats.images import default_categories, load_categories, load_image_list
from lt3d.detections.formats.nusc import (
    META_FLAGS,
    NuscFile,
    default_meta,
    nusc_bytes,
    read_nusc,
    read_nusc_file,
    write_nusc,
)
from lt3d.detections.formats.txt import read_txt

#: The formats ``lt3d detections import`` reads.
FORMATS = ("nusc", "coco", "txt", "av2")

__all__ = [
    "FORMATS",
    "META_FLAGS",
    "NuscFile",
    "canonical_order",
    "check_output_file",
    "coco_bytes",
    "default_categories",
    "default_meta",
    "load_categories",
    "load_image_list",
    "nusc_bytes",
    "read_av2",
    "read_coco",
    "read_nusc",
    "read_nusc_file",
    "read_txt",
    "write_av2",
    "write_coco",
    "write_nusc",
]
