"""The solid parts of the objects present at one keyframe, shared by the LiDAR and the cameras.

Every object is a set of axis-aligned parts in its box frame (see ``[shape.*]`` in
``categories.toml``). Parts are inset by the surface margin wherever they touch the annotated box,
so every scanned point lies strictly inside the box it belongs to.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lt3d.synth.catalog import Catalog
from lt3d.synth.geometry import CORNER_SIGNS, FACE_NORMALS, yaw_to_matrix
from lt3d.synth.world import SceneWorld, WorldObject
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64


@dataclass(frozen=True)
class PartTemplate:
    """The parts of one object in its box frame.

    Attributes:
        offset_m: (p, 3) part centres (box frame, origin at the box centre).
        half_m: (p, 3) part half extents along x (length), y (width), z (height).
        rgb: (p, 3) part colours.
        independent: whether parts are drawn as separate objects.
    """

    offset_m: NDArrayF64
    half_m: NDArrayF64
    rgb: NDArrayF64
    independent: bool


def part_template(obj: WorldObject, catalog: Catalog, margin_m: float) -> PartTemplate:
    """Parts of an object, in metres, inset by ``margin_m`` from the faces of its box."""
    shape = catalog.shapes[obj.shape]
    w, length, h = obj.size_wlh_m
    offsets, halves = [], []
    for part in shape.parts:
        x0 = max(part.x[0] * length, -0.5 * length + margin_m)
        x1 = min(part.x[1] * length, 0.5 * length - margin_m)
        y0 = max(part.y[0] * w, -0.5 * w + margin_m)
        y1 = min(part.y[1] * w, 0.5 * w - margin_m)
        z0 = max(part.z[0] * h, margin_m) - 0.5 * h
        z1 = min(part.z[1] * h, h - margin_m) - 0.5 * h
        offsets.append([(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2])
        halves.append(
            [max((x1 - x0) / 2, 1e-3), max((y1 - y0) / 2, 1e-3), max((z1 - z0) / 2, 1e-3)]
        )
    return PartTemplate(
        offset_m=np.asarray(offsets, dtype=np.float64),
        half_m=np.asarray(halves, dtype=np.float64),
        rgb=np.asarray(obj.part_rgb, dtype=np.float64),
        independent=shape.independent_parts,
    )


@dataclass(frozen=True)
class Bodies:
    """Objects and their parts at one keyframe, in the global frame.

    Attributes:
        oid: (O,) object ids (index in the scene's object list).
        centre_m: (O, 3) box centres.
        rotation: (O, 3, 3) box-to-global rotations.
        half_m: (O, 3) box half extents (l/2, w/2, h/2).
        independent: (O,) objects whose parts are drawn separately.
        reflectivity: (O,) mean LiDAR intensity.
        part_obj: (P,) owning object (index into the O axis).
        part_offset_m: (P, 3) part centres in the box frame.
        part_half_m: (P, 3) part half extents.
        part_rgb: (P, 3) part colours.
    """

    oid: NDArrayI64
    centre_m: NDArrayF64
    rotation: NDArrayF64
    half_m: NDArrayF64
    independent: NDArrayBool
    reflectivity: NDArrayF64
    part_obj: NDArrayI64
    part_offset_m: NDArrayF64
    part_half_m: NDArrayF64
    part_rgb: NDArrayF64

    @property
    def part_centre_m(self) -> NDArrayF64:
        """(P, 3) part centres, global frame."""
        rot = self.rotation[self.part_obj]
        centres: NDArrayF64 = np.einsum("pij,pj->pi", rot, self.part_offset_m)
        return centres + self.centre_m[self.part_obj]

    @property
    def part_rotation(self) -> NDArrayF64:
        """(P, 3, 3) part-to-global rotations."""
        return self.rotation[self.part_obj]

    def part_corners(self) -> NDArrayF64:
        """(P, 8, 3) part corners, global frame, ordered as ``CORNER_SIGNS``."""
        local = CORNER_SIGNS[None] * self.part_half_m[:, None, :] + self.part_offset_m[:, None, :]
        rot = self.rotation[self.part_obj]
        corners: NDArrayF64 = np.einsum("pij,pkj->pki", rot, local)
        return corners + self.centre_m[self.part_obj][:, None, :]

    def face_shade(self, sun_dir: NDArrayF64) -> NDArrayF64:
        """(P, 6) brightness factor of each part face (faces ordered as ``FACE_NORMALS``)."""
        normals = np.einsum("pij,fj->pfi", self.rotation[self.part_obj], FACE_NORMALS)
        lambert = np.clip(normals @ sun_dir, 0.0, None)
        return np.asarray(0.52 + 0.48 * lambert, dtype=np.float64)


def make_bodies(
    scene: SceneWorld, templates: list[PartTemplate], k: int, oids: NDArrayI64
) -> Bodies:
    """The bodies of the given objects at keyframe ``k``."""
    objs = [scene.objects[int(i)] for i in oids]
    if not objs:
        empty3 = np.zeros((0, 3))
        return Bodies(
            oid=np.zeros(0, dtype=np.int64),
            centre_m=empty3,
            rotation=np.zeros((0, 3, 3)),
            half_m=empty3,
            independent=np.zeros(0, dtype=bool),
            reflectivity=np.zeros(0),
            part_obj=np.zeros(0, dtype=np.int64),
            part_offset_m=empty3,
            part_half_m=empty3,
            part_rgb=empty3,
        )
    centre = np.array([[o.xy_m[k, 0], o.xy_m[k, 1], 0.5 * o.size_wlh_m[2]] for o in objs])
    yaw = np.array([o.yaw_rad[k] for o in objs])
    half = np.array(
        [[0.5 * o.size_wlh_m[1], 0.5 * o.size_wlh_m[0], 0.5 * o.size_wlh_m[2]] for o in objs]
    )
    tmpl = [templates[int(i)] for i in oids]
    counts = np.array([len(t.offset_m) for t in tmpl])
    return Bodies(
        oid=np.asarray(oids, dtype=np.int64),
        centre_m=centre,
        rotation=yaw_to_matrix(yaw),
        half_m=half,
        independent=np.array([t.independent for t in tmpl], dtype=bool),
        reflectivity=np.array([o.reflectivity for o in objs]),
        part_obj=np.repeat(np.arange(len(objs)), counts).astype(np.int64),
        part_offset_m=np.concatenate([t.offset_m for t in tmpl]),
        part_half_m=np.concatenate([t.half_m for t in tmpl]),
        part_rgb=np.concatenate([t.rgb for t in tmpl]),
    )
