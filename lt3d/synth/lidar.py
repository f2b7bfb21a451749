"""A spinning 32-beam LiDAR: vectorised ray casting against oriented boxes and the ground plane.

Rays are laid out on a (azimuth column, beam) grid in the LiDAR frame, ray ``r = col * B + beam``,
which is also the order points are written in (as the real nuScenes sweeps: by firing, then ring).
A box can only be hit by the columns its corners span in azimuth, so each box is tested against
those rays only; the nearest hit (box or ground) wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lt3d.synth.bodies import Bodies
from lt3d.synth.catalog import WorldParams
from lt3d.synth.geometry import SE3, box_corners, ray_box_entry
from lt3d.typing import NDArrayBool, NDArrayF32, NDArrayF64, NDArrayI64

GROUND_EXCLUSION_M = 0.1  # ground returns this close to an object's footprint are dropped
_PAIR_CHUNK = 400_000


@dataclass(frozen=True)
class ScanPattern:
    """Ray directions of one sweep.

    Attributes:
        n_beams: beams (rings), ring 0 the lowest.
        n_columns: azimuth steps per revolution.
        dirs_lidar: (n_columns * n_beams, 3) unit directions, LiDAR frame, ray = col * B + beam.
        elevation_rad: (n_beams,) beam elevations, increasing.
    """

    n_beams: int
    n_columns: int
    dirs_lidar: NDArrayF64
    elevation_rad: NDArrayF64

    @property
    def step_rad(self) -> float:
        """Azimuth step."""
        return 2.0 * np.pi / self.n_columns


def make_scan_pattern(world: WorldParams) -> ScanPattern:
    """The scan pattern of the ``[world]`` LiDAR parameters."""
    lo, hi = np.radians(world.lidar_elevation_deg)
    elevation = np.linspace(lo, hi, world.lidar_beams)
    azimuth = np.arange(world.lidar_azimuth_steps) * (2.0 * np.pi / world.lidar_azimuth_steps)
    az, el = np.meshgrid(azimuth, elevation, indexing="ij")  # (C, B)
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    return ScanPattern(world.lidar_beams, world.lidar_azimuth_steps, dirs.reshape(-1, 3), elevation)


@dataclass(frozen=True)
class Sweep:
    """One sweep in the LiDAR frame, in ray order.

    Attributes:
        points_lidar: (N, 3) float32 points, as written.
        intensity: (N,) float32 intensity in 0..255.
        ring: (N,) beam index.
        column: (N,) azimuth column (non-decreasing).
    """

    points_lidar: NDArrayF32
    intensity: NDArrayF32
    ring: NDArrayI64
    column: NDArrayI64

    def to_bytes(self) -> bytes:
        """The nuScenes ``.pcd.bin`` encoding: float32 (x, y, z, intensity, ring) per point."""
        table = np.empty((len(self.ring), 5), dtype=np.float32)
        table[:, :3] = self.points_lidar
        table[:, 3] = self.intensity
        table[:, 4] = self.ring
        return table.tobytes()


def box_columns(
    corners_lidar: NDArrayF64, pattern: ScanPattern, pad: int = 1
) -> tuple[NDArrayI64, NDArrayI64]:
    """Azimuth columns spanned by boxes, seen from the LiDAR origin.

    Args:
        corners_lidar: (N, 8, 3) box corners in the LiDAR frame.
        pattern: the scan pattern.
        pad: extra columns on each side.

    Returns:
        (N,) first column (mod n_columns) and (N,) number of columns (at most n_columns).
    """
    az = np.arctan2(corners_lidar[..., 1], corners_lidar[..., 0])
    centre = np.arctan2(corners_lidar[..., 1].mean(axis=1), corners_lidar[..., 0].mean(axis=1))
    rel = (az - centre[:, None] + np.pi) % (2.0 * np.pi) - np.pi
    lo = centre + rel.min(axis=1)
    hi = centre + rel.max(axis=1)
    first = np.floor(lo / pattern.step_rad).astype(np.int64) - pad
    last = np.ceil(hi / pattern.step_rad).astype(np.int64) + pad
    count = np.minimum(last - first + 1, pattern.n_columns)
    # A box around the LiDAR's vertical axis spans every column.
    xy_range = np.linalg.norm(corners_lidar[..., :2].mean(axis=1), axis=1)
    radius = np.linalg.norm(
        corners_lidar[..., :2] - corners_lidar[..., :2].mean(axis=1)[:, None], axis=2
    )
    around = xy_range <= radius.max(axis=1)
    count = np.where(around, pattern.n_columns, count)
    return first % pattern.n_columns, count


def box_beams(corners_lidar: NDArrayF64, pattern: ScanPattern) -> tuple[NDArrayI64, NDArrayI64]:
    """Beams that can hit boxes: a conservative elevation range from z and xy-distance bounds.

    Args:
        corners_lidar: (N, 8, 3) box corners in the LiDAR frame.
        pattern: the scan pattern.

    Returns:
        (N,) first beam and (N,) number of beams (0 when no beam can reach the box).
    """
    z_lo = corners_lidar[..., 2].min(axis=1)
    z_hi = corners_lidar[..., 2].max(axis=1)
    xy = corners_lidar[..., :2]
    centre = xy.mean(axis=1)
    reach = np.linalg.norm(xy - centre[:, None, :], axis=2).max(axis=1)
    r_centre = np.linalg.norm(centre, axis=1)
    r_lo = np.maximum(r_centre - reach, 1e-6)
    r_hi = r_centre + reach
    el_hi = np.where(z_hi >= 0.0, np.arctan2(z_hi, r_lo), np.arctan2(z_hi, r_hi))
    el_lo = np.where(z_lo <= 0.0, np.arctan2(z_lo, r_lo), np.arctan2(z_lo, r_hi))
    el = pattern.elevation_rad
    step = (el[-1] - el[0]) / max(len(el) - 1, 1)
    first = np.clip(np.floor((el_lo - el[0]) / step).astype(np.int64) - 1, 0, len(el))
    last = np.clip(np.ceil((el_hi - el[0]) / step).astype(np.int64) + 1, -1, len(el) - 1)
    return first, np.maximum(last - first + 1, 0)


def _ragged(
    col_first: NDArrayI64,
    col_count: NDArrayI64,
    beam_first: NDArrayI64,
    beam_count: NDArrayI64,
    pattern: ScanPattern,
) -> tuple[NDArrayI64, NDArrayI64]:
    """(box index, ray index) pairs of every ray in each box's column x beam window."""
    per_box = col_count * beam_count
    total = int(per_box.sum())
    box = np.repeat(np.arange(len(col_first)), per_box)
    start = np.repeat(np.cumsum(per_box) - per_box, per_box)
    local = np.arange(total) - start
    nb = beam_count[box]
    col = (col_first[box] + local // nb) % pattern.n_columns
    ray = col * pattern.n_beams + beam_first[box] + local % nb
    return box.astype(np.int64), ray.astype(np.int64)


def cast_sweep(
    pattern: ScanPattern,
    global_SE3_lidar: SE3,
    bodies: Bodies,
    world: WorldParams,
    rng: np.random.Generator,
    *,
    intensity: bool = True,
) -> Sweep:
    """Scan the bodies and the ground plane z = 0.

    Args:
        pattern: the scan pattern.
        global_SE3_lidar: LiDAR pose at the sweep time.
        bodies: the solid parts to scan (global frame).
        world: LiDAR range and noise parameters.
        rng: generator for range noise and intensities (a fixed number of draws per sweep).
        intensity: compute the intensities; without them (``lt3d synth --metadata-only``, where
            only the points are counted) they are 0 and the generator draws the range noise
            only, which comes first, so the points are the same.

    Returns:
        The sweep; only rays with a hit within the maximum range give a point. Ground returns
        within ``GROUND_EXCLUSION_M`` of an object's footprint are dropped, so that no point lies
        on the boundary of an annotated box.
    """
    n_rays = len(pattern.dirs_lidar)
    dirs = pattern.dirs_lidar @ global_SE3_lidar.rotation.T
    origin = global_SE3_lidar.translation
    lidar_SE3_global = global_SE3_lidar.inverse()
    range_noise = rng.standard_normal(n_rays)

    t_obj = np.full(n_rays, np.inf)
    hit_obj = np.full(n_rays, -1, dtype=np.int64)
    if len(bodies.part_obj):
        centres = bodies.part_centre_m
        rots = bodies.part_rotation
        corners = box_corners(centres, rots, bodies.part_half_m)
        corners_lidar = lidar_SE3_global.transform_points(corners.reshape(-1, 3)).reshape(-1, 8, 3)
        first, count = box_columns(corners_lidar, pattern)
        beam_first, beam_count = box_beams(corners_lidar, pattern)
        origin_box = np.einsum("pi,pij->pj", origin[None, :] - centres, rots)
        part_idx, ray_idx = _ragged(first, count, beam_first, beam_count, pattern)
        for lo in range(0, len(ray_idx), _PAIR_CHUNK):
            p = part_idx[lo : lo + _PAIR_CHUNK]
            r = ray_idx[lo : lo + _PAIR_CHUNK]
            d_box = np.einsum("kj,kji->ki", dirs[r], rots[p])
            t = ray_box_entry(origin_box[p], d_box, bodies.part_half_m[p])
            hit = np.isfinite(t)
            p, r, t = p[hit], r[hit], t[hit]
            np.minimum.at(t_obj, r, t)
            if intensity:
                win = t == t_obj[r]
                hit_obj[r[win]] = bodies.part_obj[p[win]]
    with np.errstate(divide="ignore"):
        t_ground = np.where(dirs[:, 2] < -1e-9, -origin[2] / dirs[:, 2], np.inf)
    is_obj = t_obj <= t_ground
    t_hit = np.where(is_obj, t_obj, t_ground)
    keep = t_hit <= world.lidar_max_range_m
    noise_obj = np.clip(
        range_noise * world.lidar_range_noise_m,
        -0.6 * world.surface_margin_m,
        0.6 * world.surface_margin_m,
    )
    noise_ground = np.clip(range_noise * 1.5 * world.lidar_range_noise_m, -0.05, 0.05)
    t_hit = t_hit + np.where(is_obj, noise_obj, noise_ground)
    values = np.zeros(n_rays)
    if intensity:
        gain = rng.uniform(0.75, 1.25, n_rays)
        ground_intensity = rng.gamma(2.0, 4.0, n_rays)
        refl = np.zeros(n_rays)
        has_obj = hit_obj >= 0
        refl[has_obj] = bodies.reflectivity[hit_obj[has_obj]]
        values = np.where(is_obj, refl * gain, ground_intensity)

    rays = np.nonzero(keep)[0]
    points = dirs[rays] * t_hit[rays, None] + origin
    ground = ~is_obj[rays]
    if len(bodies.oid) and ground.any():
        near = _near_footprints(points, rays // pattern.n_beams, bodies, lidar_SE3_global, pattern)
        rays, points = rays[~(near & ground)], points[~(near & ground)]
    points_lidar = pattern.dirs_lidar[rays] * t_hit[rays, None]
    return Sweep(
        points_lidar=points_lidar.astype(np.float32),
        intensity=np.clip(np.round(values[rays]), 0.0, 255.0).astype(np.float32),
        ring=(rays % pattern.n_beams).astype(np.int64),
        column=(rays // pattern.n_beams).astype(np.int64),
    )


def _column_slices(columns: NDArrayI64, first: int, count: int, n_columns: int) -> list[slice]:
    """Index ranges of sorted ``columns`` within ``count`` columns from ``first`` (wrapping)."""
    last = first + count - 1
    if last < n_columns:
        ranges = [(first, last)]
    else:
        ranges = [(first, n_columns - 1), (0, last - n_columns)]
    out = []
    for a, b in ranges:
        i0 = int(np.searchsorted(columns, a, side="left"))
        i1 = int(np.searchsorted(columns, b, side="right"))
        if i1 > i0:
            out.append(slice(i0, i1))
    return out


def _near_footprints(
    points_global: NDArrayF64,
    columns: NDArrayI64,
    bodies: Bodies,
    lidar_SE3_global: SE3,
    pattern: ScanPattern,
) -> NDArrayBool:
    """Mask of points whose xy lies within an object's footprint grown by GROUND_EXCLUSION_M."""
    near = np.zeros(len(points_global), dtype=bool)
    grown = bodies.half_m + np.array([GROUND_EXCLUSION_M, GROUND_EXCLUSION_M, 0.0])
    corners = box_corners(bodies.centre_m, bodies.rotation, grown)
    first, count = box_columns(
        lidar_SE3_global.transform_points(corners.reshape(-1, 3)).reshape(-1, 8, 3), pattern, pad=2
    )
    for i in range(len(bodies.oid)):
        for sl in _column_slices(columns, int(first[i]), int(count[i]), pattern.n_columns):
            local = np.abs((points_global[sl] - bodies.centre_m[i]) @ bodies.rotation[i])
            near[sl] |= (local[:, 0] <= grown[i, 0]) & (local[:, 1] <= grown[i, 1])
    return near


def count_points_in_boxes(
    sweep: Sweep,
    global_SE3_lidar: SE3,
    pattern: ScanPattern,
    centres: NDArrayF64,
    rotations: NDArrayF64,
    sizes_wlh_m: NDArrayF64,
) -> NDArrayI64:
    """Number of sweep points inside each box, counted from the float32 points as written.

    Args:
        sweep: the sweep.
        global_SE3_lidar: LiDAR pose of the sweep.
        pattern: its scan pattern.
        centres: (A, 3) box centres, global frame.
        rotations: (A, 3, 3) box-to-global rotations.
        sizes_wlh_m: (A, 3) box sizes (w, l, h).

    Returns:
        (A,) point counts (points on a face count as inside).
    """
    counts = np.zeros(len(centres), dtype=np.int64)
    if not len(centres) or not len(sweep.ring):
        return counts
    points = global_SE3_lidar.transform_points(sweep.points_lidar.astype(np.float64))
    half = 0.5 * sizes_wlh_m[:, [1, 0, 2]]
    corners = box_corners(centres, rotations, half)
    lidar_SE3_global = global_SE3_lidar.inverse()
    first, count = box_columns(
        lidar_SE3_global.transform_points(corners.reshape(-1, 3)).reshape(-1, 8, 3), pattern, pad=2
    )
    for i in range(len(centres)):
        for sl in _column_slices(sweep.column, int(first[i]), int(count[i]), pattern.n_columns):
            local = np.abs((points[sl] - centres[i]) @ rotations[i])
            hx, hy, hz = half[i]
            counts[i] += int(np.count_nonzero(
                (local[:, 0] <= hx) & (local[:, 1] <= hy) & (local[:, 2] <= hz)))
    return counts
