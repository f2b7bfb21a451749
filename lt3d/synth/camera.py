"""Camera images by the painter's algorithm, and per-object visible / unoccluded pixel counts.

Each camera draws, on a precomputed sky/ground background, the road surface and markings, then the
objects far to near (nearest-point distance from the camera), each object's parts in
separating-plane order, each part's front faces with ``cv2.fillPoly`` and a per-face shade.
Parts entirely outside a wide frustum are culled and polygons are clipped against the near plane
before projection, so boxes behind or beside the camera are handled. An id buffer drawn the same
way tells, per object, how many of its projected pixels are visible.

``render(..., image=False)`` (``lt3d synth --metadata-only``) draws the id buffer and the
per-object masks only: the same pixel counts (so the same visibility levels), no image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cmp_to_key

import cv2
import numpy as np

from lt3d.synth.bodies import Bodies
from lt3d.synth.catalog import RGB, WorldParams
from lt3d.synth.geometry import FACE_CORNERS, SE3, clip_polygon
from lt3d.synth.rig import Sensor
from lt3d.synth.world import Road
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

NEAR_M = 0.3
SHIFT = 3  # fractional bits of the polygon vertices given to OpenCV
_SCALE = float(1 << SHIFT)
HAZE_M = 350.0
#: The faces whose bits are set in a 6-bit code (bit f: face f of FACE_CORNERS faces the camera).
_FRONT_FACES = tuple(tuple(f for f in range(6) if code >> f & 1) for code in range(64))


@dataclass(frozen=True)
class CameraView:
    """A camera of the rig, ready to render.

    Attributes:
        sensor: the calibrated sensor.
        planes_cam: (5, 4) half-spaces in the camera frame: the near plane (polygons are clipped
            against it) and a wide frustum (parts entirely outside one of them are culled).
        background_bgr: (H, W, 3) sky / ground background for a level ego; None for a view
            that renders no image (``make_view(..., image=False)``).
        haze_rgb: (3,) colour distant surfaces fade to.
    """

    sensor: Sensor
    planes_cam: NDArrayF64
    background_bgr: np.ndarray | None
    haze_rgb: NDArrayF64


def _bgr(rgb: NDArrayF64 | RGB) -> tuple[int, int, int]:
    r, g, b = (round(float(c)) for c in rgb)
    return min(max(b, 0), 255), min(max(g, 0), 255), min(max(r, 0), 255)


def make_view(sensor: Sensor, world: WorldParams, *, image: bool = True) -> CameraView:
    """Clip planes and background of a camera (the ego is level in the synthetic world).

    ``image=False``: no background (the view only counts pixels, see :func:`render`).
    """
    k = sensor.intrinsic
    w, h = sensor.width_px, sensor.height_px
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    # Keep u in [-W, 2W] and v in [-H, 2H]: x/z >= (-W - cx)/fx  <=>  x - a z >= 0, and so on.
    planes = np.array(
        [
            [0.0, 0.0, 1.0, -NEAR_M],
            [1.0, 0.0, (w + cx) / fx, 0.0],
            [-1.0, 0.0, (2 * w - cx) / fx, 0.0],
            [0.0, 1.0, (h + cy) / fy, 0.0],
            [0.0, -1.0, (2 * h - cy) / fy, 0.0],
        ]
    )
    ego_SE3_cam = sensor.ego_SE3_sensor
    horizon = np.array(world.horizon_rgb, dtype=np.float64)
    if not image:
        return CameraView(sensor=sensor, planes_cam=planes, background_bgr=None, haze_rgb=horizon)
    # The background is smooth: compute it at 1/4 resolution and upsample.
    scale = 4
    u, v = np.meshgrid(
        np.arange(w // scale) * scale + scale / 2, np.arange(h // scale) * scale + scale / 2
    )
    rays_cam = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)
    rays_ego = rays_cam @ ego_SE3_cam.rotation.T
    norm = np.linalg.norm(rays_ego, axis=-1)
    elevation = np.arcsin(rays_ego[..., 2] / norm)
    sky, ground = (np.array(c, dtype=np.float64) for c in (world.sky_rgb, world.ground_rgb))
    frac = np.clip(elevation / 0.45, 0.0, 1.0)[..., None] ** 0.6
    sky_img = horizon * (1.0 - frac) + sky * frac
    with np.errstate(divide="ignore"):
        dist = np.where(elevation < 0, ego_SE3_cam.translation[2] / np.tan(-elevation), np.inf)
    haze = np.clip(dist / HAZE_M, 0.0, 0.85)[..., None]
    ground_img = ground * (1.0 - haze) + horizon * haze
    img = np.where((elevation >= 0)[..., None], sky_img, ground_img)
    small = np.clip(np.round(img[..., ::-1]), 0, 255).astype(np.uint8)
    background = np.ascontiguousarray(cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR))
    return CameraView(sensor=sensor, planes_cam=planes, background_bgr=background, haze_rgb=horizon)


@dataclass(frozen=True)
class GroundLayer:
    """Flat polygons on the ground plane (z = 0), global frame, drawn before the objects.

    Attributes:
        polygons: (K_i, 3) vertex loops.
        rgb: colour of each polygon.
    """

    polygons: list[NDArrayF64]
    rgb: list[RGB]


def ground_layer(road: Road, s_centre_m: float, world: WorldParams, location: str) -> GroundLayer:
    """Road surface, sidewalks and lane markings within 110 m (along the road) of ``s_centre_m``."""
    s = np.arange(s_centre_m - 110.0, s_centre_m + 110.0 + 1e-9, 2.0)
    polys: list[NDArrayF64] = []
    rgbs: list[RGB] = []

    def strip(d_lo: float, d_hi: float, rgb: RGB, s_vals: NDArrayF64 = s) -> None:
        left, _ = road.to_global(s_vals, np.full_like(s_vals, d_hi))
        right, _ = road.to_global(s_vals[::-1], np.full_like(s_vals, d_lo))
        xy = np.concatenate([left, right])
        polys.append(np.concatenate([xy, np.zeros((len(xy), 1))], axis=1))
        rgbs.append(rgb)

    rw, sw = road.half_width_m, road.sidewalk_width_m
    strip(-rw, rw, world.road_rgb)
    strip(rw, rw + sw, world.sidewalk_rgb)
    strip(-rw - sw, -rw, world.sidewalk_rgb)
    white = world.marking_rgb
    centre_rgb: RGB = (230, 190, 40) if location.startswith("boston") else white
    strip(-0.08, 0.08, centre_rgb)
    lanes = road.lanes_half_width_m
    strip(lanes - 0.07, lanes + 0.07, white)
    strip(-lanes - 0.07, -lanes + 0.07, white)
    for k in range(1, road.lanes_per_direction):
        d = k * road.lane_width_m
        start = math.floor((s_centre_m - 110.0) / 9.0) * 9.0
        for s0 in np.arange(start, s_centre_m + 110.0, 9.0):
            dash = np.array([s0, s0 + 3.0])
            strip(d - 0.07, d + 0.07, white, dash)
            strip(-d - 0.07, -d + 0.07, white, dash)
    return GroundLayer(polys, rgbs)


def _project(view: CameraView, poly_cam: NDArrayF64) -> np.ndarray:
    k = view.sensor.intrinsic
    uvw = poly_cam @ k.T
    uv = uvw[:, :2] / uvw[:, 2:3]
    return np.round(uv * _SCALE).astype(np.int32)


def _part_order(cam_local: NDArrayF64, offsets: NDArrayF64, halves: NDArrayF64) -> list[int]:
    """Far-to-near order of an object's parts by separating planes (parts are disjoint boxes)."""
    lo, hi = offsets - halves, offsets + halves

    def cmp(a: int, b: int) -> int:
        for axis in range(3):
            if hi[a, axis] <= lo[b, axis] + 1e-9:  # a below b on this axis
                plane = 0.5 * (hi[a, axis] + lo[b, axis])
                return -1 if cam_local[axis] > plane else 1
            if hi[b, axis] <= lo[a, axis] + 1e-9:
                plane = 0.5 * (hi[b, axis] + lo[a, axis])
                return 1 if cam_local[axis] > plane else -1
        return 0

    return sorted(range(len(offsets)), key=cmp_to_key(cmp))


@dataclass(frozen=True)
class Render:
    """One camera image and the per-object pixel counts.

    Attributes:
        image_bgr: (H, W, 3) image; None when rendered without one (``image=False``).
        visible_px: (O,) visible pixels per object of the bodies.
        unoccluded_px: (O,) pixels the object would cover alone (inside the image).
    """

    image_bgr: np.ndarray | None
    visible_px: NDArrayI64
    unoccluded_px: NDArrayI64


@dataclass(frozen=True)
class Scenery:
    """What every camera of one keyframe draws: ground polygons and object parts.

    Attributes:
        bodies: the objects.
        corners_m: (P, 8, 3) part corners, global frame.
        face_rgb: (P, 6, 3) shaded face colours (before distance haze); None without an image.
        parts_of: part indices of each object.
        need_visibility: (O,) objects whose visible / unoccluded pixels are counted.
        ground: ground polygons; None for a scenery that is only counted, not drawn.
    """

    bodies: Bodies
    corners_m: NDArrayF64
    face_rgb: NDArrayF64 | None
    parts_of: list[NDArrayI64]
    need_visibility: NDArrayBool
    ground: GroundLayer | None


def make_scenery(
    bodies: Bodies, sun_dir: NDArrayF64, need_visibility: NDArrayBool, ground: GroundLayer | None
) -> Scenery:
    """Precompute the per-keyframe drawing data shared by the six cameras.

    ``ground`` None: a scenery without colours, whose :func:`render` draws no image (only the
    pixel counts, which do not depend on the colours or the ground).
    """
    order = np.argsort(bodies.part_obj, kind="stable")
    bounds = np.searchsorted(bodies.part_obj[order], np.arange(len(bodies.oid) + 1))
    parts_of = [order[bounds[o] : bounds[o + 1]].astype(np.int64) for o in range(len(bodies.oid))]
    return Scenery(
        bodies=bodies,
        corners_m=bodies.part_corners(),
        face_rgb=None if ground is None else (
            bodies.part_rgb[:, None, :] * bodies.face_shade(sun_dir)[:, :, None]),
        parts_of=parts_of,
        need_visibility=need_visibility,
        ground=ground,
    )


def _crop(polys: list[np.ndarray], width: int, height: int) -> tuple[int, int, int, int] | None:
    """The pixel rectangle ``(x0, y0, x1, y1)`` an object's mask is counted in (None: empty)."""
    allpts = np.concatenate(polys) >> SHIFT
    x0, y0 = np.maximum(allpts.min(axis=0), 0)
    x1, y1 = np.minimum(allpts.max(axis=0) + 2, [width, height])
    if x1 <= x0 or y1 <= y0:
        return None
    return int(x0), int(y0), int(x1), int(y1)


def _faces_touching(faces: list[tuple[int, np.ndarray]],
                    crops: dict[int, tuple[int, int, int, int]]) -> list[bool]:
    """Per face: whether it may fill a pixel of one of the rectangles ``(x0, y0, x1, y1)``.

    A face's pixels lie within its vertices' pixel range; two pixels of margin keep this
    conservative (a face wrongly kept costs time, never a wrong count).
    """
    if not crops or not faces:
        return [False] * len(faces)
    sizes = np.array([len(pts) for _o, pts in faces])
    vertices = np.concatenate([pts for _o, pts in faces]) >> SHIFT
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    lo = np.minimum.reduceat(vertices, starts, axis=0) - 2
    hi = np.maximum.reduceat(vertices, starts, axis=0) + 3  # [lo, hi) in pixels
    rect = np.array(list(crops.values()), dtype=np.int64)  # (K, 4)
    hit = ((lo[:, None, 0] < rect[None, :, 2]) & (hi[:, None, 0] > rect[None, :, 0])
           & (lo[:, None, 1] < rect[None, :, 3]) & (hi[:, None, 1] > rect[None, :, 1]))
    touching: NDArrayBool = np.any(hit, axis=1)
    return [bool(t) for t in touching]


def render(view: CameraView, global_SE3_cam: SE3, scenery: Scenery) -> Render:
    """Draw one camera image.

    Args:
        view: the camera.
        global_SE3_cam: camera pose at the capture time.
        scenery: the keyframe's ground polygons and objects.

    Returns:
        The image and, per object of ``scenery.bodies``, visible and unoccluded pixel counts
        (zero for objects not in ``scenery.need_visibility``). Without an image (a view made
        with ``image=False`` or a scenery without ground) only the id buffer and the masks are
        drawn: the same counts, ``image_bgr`` None.
    """
    sensor = view.sensor
    width, height = sensor.width_px, sensor.height_px
    cam_SE3_global = global_SE3_cam.inverse()
    planes = view.planes_cam
    near = planes[:1]
    img: np.ndarray | None = None
    if (view.background_bgr is not None and scenery.ground is not None
            and scenery.face_rgb is not None):
        img = view.background_bgr.copy()
        for poly, rgb in zip(scenery.ground.polygons, scenery.ground.rgb, strict=True):
            clipped = clip_polygon(cam_SE3_global.transform_points(poly), near)
            if len(clipped) >= 3:
                cv2.fillPoly(img, [_project(view, clipped)], _bgr(rgb), cv2.LINE_AA, SHIFT)

    bodies = scenery.bodies
    n_obj = len(bodies.oid)
    visible = np.zeros(n_obj, dtype=np.int64)
    unoccluded = np.zeros(n_obj, dtype=np.int64)
    if n_obj == 0:
        return Render(img, visible, unoccluded)
    ids = np.zeros((height, width), dtype=np.uint16)

    corners_cam = cam_SE3_global.transform_points(scenery.corners_m.reshape(-1, 3)).reshape(
        -1, 8, 3
    )
    vals = corners_cam @ planes[:, :3].T + planes[:, 3]  # (P, 8, 5)
    inside: NDArrayBool = vals >= 0.0
    all_in: NDArrayBool = np.all(inside[:, :, 0], axis=1)  # in front of the near plane: no clip
    culled: NDArrayBool = np.any(np.all(~inside, axis=1), axis=1)  # outside one frustum plane
    uvw = corners_cam @ sensor.intrinsic.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv_all = np.where(
            all_in[:, None, None], np.round(uvw[..., :2] / uvw[..., 2:3] * _SCALE), 0.0
        ).astype(np.int32)

    cam_local = np.einsum(
        "oi,oij->oj", global_SE3_cam.translation[None, :] - bodies.centre_m, bodies.rotation
    )
    obj_dist = np.linalg.norm(np.maximum(np.abs(cam_local) - bodies.half_m, 0.0), axis=1)
    part_local = cam_local[bodies.part_obj] - bodies.part_offset_m  # camera in each part's frame
    part_dist = np.linalg.norm(np.maximum(np.abs(part_local) - bodies.part_half_m, 0.0), axis=1)
    hp = bodies.part_half_m
    front = np.stack(
        [
            part_local[:, 0] < -hp[:, 0],
            part_local[:, 0] > hp[:, 0],
            part_local[:, 1] < -hp[:, 1],
            part_local[:, 1] > hp[:, 1],
            part_local[:, 2] < -hp[:, 2],
            part_local[:, 2] > hp[:, 2],
        ],
        axis=1,
    )
    face_bgr: list[list[list[int]]] = []
    if img is not None and scenery.face_rgb is not None:
        haze = np.minimum(obj_dist / HAZE_M, 0.6)
        face_rgb = scenery.face_rgb * (1.0 - haze[bodies.part_obj])[:, None, None] + (
            view.haze_rgb[None, None, :] * haze[bodies.part_obj][:, None, None]
        )
        face_bgr = np.clip(np.round(face_rgb[..., ::-1]), 0, 255).astype(np.int64).tolist()

    # Drawing units: an object, or each part of an object with independent parts.
    units: list[tuple[float, int, list[int]]] = []
    is_culled = culled.tolist()
    for o in range(n_obj):
        parts = [p for p in scenery.parts_of[o].tolist() if not is_culled[p]]
        if not parts:
            continue
        if bodies.independent[o]:
            units.extend((float(part_dist[p]), o, [p]) for p in parts)
        else:
            units.append((float(obj_dist[o]), o, parts))
    units.sort(key=lambda u: (-u[0], u[1], u[2][0]))

    # The faces to draw, in drawing order: (object, polygon in 1/2**SHIFT pixels).
    faces: list[tuple[int, np.ndarray]] = []
    obj_polys: dict[int, list[np.ndarray]] = {}
    uv_faces = np.ascontiguousarray(uv_all[:, FACE_CORNERS])  # (P, 6, 4, 2): face f of part p
    front_code = (front.astype(np.int64) @ (1 << np.arange(6))).tolist()  # bit f: face f
    in_front = all_in.tolist()
    for _dist, o, parts in units:
        if len(parts) > 1:
            idx = np.array(parts)
            order = _part_order(cam_local[o], bodies.part_offset_m[idx], bodies.part_half_m[idx])
            parts = [parts[i] for i in order]
        keep = bool(scenery.need_visibility[o])
        for p in parts:
            for f in _FRONT_FACES[front_code[p]]:
                if in_front[p]:
                    pts = uv_faces[p, f]
                else:
                    poly = clip_polygon(corners_cam[p, FACE_CORNERS[f]], near)
                    if len(poly) < 3:
                        continue
                    pts = _project(view, poly)
                if img is not None:
                    cv2.fillPoly(img, [pts], face_bgr[p][f], cv2.LINE_AA, SHIFT)
                faces.append((o, pts))
                if keep:
                    obj_polys.setdefault(o, []).append(pts)

    crops = {o: c for o, polys in obj_polys.items()
             if (c := _crop(polys, width, height)) is not None}
    # Only the crops of the counted objects are read from the id buffer: without an image, a
    # face that touches none of them is not drawn (the counts are the same).
    drawn = _faces_touching(faces, crops) if img is None else [True] * len(faces)
    for (o, pts), draw in zip(faces, drawn, strict=True):
        if draw:
            cv2.fillPoly(ids, [pts], int(bodies.oid[o]) + 1, cv2.LINE_8, SHIFT)

    for o, (x0, y0, x1, y1) in crops.items():
        polys = obj_polys[o]
        mask = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
        offset = np.array([x0, y0], dtype=np.int32) << SHIFT
        cv2.fillPoly(mask, [pp - offset for pp in polys], 1, cv2.LINE_8, SHIFT)
        unoccluded[o] = int(np.count_nonzero(mask))
        crop = ids[y0:y1, x0:x1]
        visible[o] = int(np.count_nonzero((crop == int(bodies.oid[o]) + 1) & (mask > 0)))
    return Render(img, visible, unoccluded)
