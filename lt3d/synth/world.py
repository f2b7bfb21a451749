"""Scene layout: a road, the ego trajectory, and tracked objects with their motion.

A scene is built around one road: a gently curving centreline with ``n`` lanes each way, a parking
strip, sidewalks, open lots and buildings on both sides. Positions on it are curvilinear
``(s, d)``: ``s`` along the centreline, ``d`` to its left. Every object moves with a constant-speed
(or braking) motion in ``(s, d)``, so its global trajectory is smooth and its velocity consistent
with its positions. Objects never overlap in bird's-eye view at any keyframe (the ego included);
the only deliberate overlap is a bicycle rack and the bicycles parked inside it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np

from lt3d.synth.catalog import (
    COMPANION_ADULT,
    RACK_BICYCLE,
    RGB,
    Behaviour,
    Catalog,
    Category,
)
from lt3d.typing import NDArrayBool, NDArrayF64

logger = logging.getLogger(__name__)

EGO_SIZE_WLH_M = (1.9, 4.8, 1.6)
EGO_CENTRE_AHEAD_M = 1.4  # box centre ahead of the ego origin (rear axle)
CLEARANCE_M = 0.12  # every footprint is grown by this much in collision checks
PARKING_WIDTH_M = 2.5
BRAKING_PROBABILITY = 0.2


@dataclass(frozen=True)
class Road:
    """Centreline samples and the cross-section of the road.

    Attributes:
        s_m: (G,) arc length of the centreline samples.
        x_m: (G,) global x of the samples.
        y_m: (G,) global y of the samples.
        heading_rad: (G,) centreline heading.
        lanes_per_direction: lanes each way.
        lane_width_m: lane width.
        sidewalk_width_m: sidewalk width.
        drive_side: +1 when traffic moving towards +s keeps to d > 0 (left-hand traffic).
    """

    s_m: NDArrayF64
    x_m: NDArrayF64
    y_m: NDArrayF64
    heading_rad: NDArrayF64
    lanes_per_direction: int
    lane_width_m: float
    sidewalk_width_m: float
    drive_side: int

    @property
    def lanes_half_width_m(self) -> float:
        """Half width of the driving lanes (centre line to the parking strip)."""
        return self.lanes_per_direction * self.lane_width_m

    @property
    def half_width_m(self) -> float:
        """Half width of the paved road, parking strip included."""
        return self.lanes_half_width_m + PARKING_WIDTH_M

    def to_global(self, s_m: NDArrayF64, d_m: NDArrayF64) -> tuple[NDArrayF64, NDArrayF64]:
        """Global positions and road headings of curvilinear points.

        Args:
            s_m: (N,) arc lengths.
            d_m: (N,) left offsets.

        Returns:
            (N, 2) global xy and (N,) road heading at ``s``.
        """
        heading = np.interp(s_m, self.s_m, self.heading_rad)
        x = np.interp(s_m, self.s_m, self.x_m) - d_m * np.sin(heading)
        y = np.interp(s_m, self.s_m, self.y_m) + d_m * np.cos(heading)
        return np.stack([x, y], axis=-1), heading


@dataclass(frozen=True)
class EgoTrack:
    """The ego's progress along its lane.

    Attributes:
        t_s: (F,) fine time grid from the scene start.
        s_m: (F,) arc length at those times.
        d_m: lane offset.
        profile: speed profile name.
    """

    t_s: NDArrayF64
    s_m: NDArrayF64
    d_m: float
    profile: str

    def s_at(self, t_s: NDArrayF64) -> NDArrayF64:
        """Arc length at times (linear interpolation on the fine grid)."""
        return np.interp(t_s, self.t_s, self.s_m)


@dataclass(frozen=True)
class Motion:
    """Motion in road coordinates: start point, speed, braking, direction and body yaw.

    Attributes:
        s0_m: arc length at t = 0.
        d0_m: left offset at t = 0.
        speed0_mps: speed at t = 0.
        accel_mps2: constant acceleration (negative values brake to a standstill).
        direction_rad: direction of travel relative to the road (0 = +s, pi/2 = +d).
        yaw_offset_rad: body yaw relative to the direction of travel.
    """

    s0_m: float
    d0_m: float
    speed0_mps: float
    accel_mps2: float
    direction_rad: float
    yaw_offset_rad: float

    def travel_m(self, t_s: NDArrayF64) -> NDArrayF64:
        """Distance travelled since t = 0."""
        v0, a = self.speed0_mps, self.accel_mps2
        if a < 0.0:
            t_stop = v0 / -a
            tc = np.minimum(t_s, t_stop)
            return v0 * tc + 0.5 * a * tc * tc
        return v0 * t_s + 0.5 * a * t_s * t_s

    def speed_mps(self, t_s: NDArrayF64) -> NDArrayF64:
        """Speed at times."""
        return np.maximum(self.speed0_mps + self.accel_mps2 * t_s, 0.0)


@dataclass(frozen=True)
class WorldObject:
    """A tracked object (or a building) with its states at the scene's keyframes.

    Attributes:
        oid: index in the scene's object list.
        category: raw nuScenes category, None for buildings (never annotated).
        size_wlh_m: (w, l, h).
        shape: shape name.
        part_rgb: colour of each part.
        reflectivity: mean LiDAR intensity.
        attribute: attribute while moving (or always), None if the class has none.
        stopped_attribute: attribute while stationary.
        motion: the motion.
        xy_m: (T, 2) centre at each keyframe.
        yaw_rad: (T,) heading at each keyframe.
        speed_mps: (T,) speed at each keyframe.
        annotated: (T,) keyframes at which the object is annotated (one contiguous run).
    """

    oid: int
    category: str | None
    size_wlh_m: tuple[float, float, float]
    shape: str
    part_rgb: tuple[RGB, ...]
    reflectivity: float
    attribute: str | None
    stopped_attribute: str | None
    motion: Motion
    xy_m: NDArrayF64
    yaw_rad: NDArrayF64
    speed_mps: NDArrayF64
    annotated: NDArrayBool


@dataclass(frozen=True)
class SceneWorld:
    """One scene: road, ego, objects and keyframe times.

    Attributes:
        road: the road.
        ego: the ego track.
        objects: tracked objects then buildings; ``objects[i].oid == i``.
        sample_times_s: (T,) keyframe (LiDAR) times from the scene start.
        sun_dir: (3,) unit vector towards the sun, global frame.
        description: scene description.
    """

    road: Road
    ego: EgoTrack
    objects: tuple[WorldObject, ...]
    sample_times_s: NDArrayF64
    sun_dir: NDArrayF64
    description: str

    def ego_pose(self, t_s: NDArrayF64) -> tuple[NDArrayF64, NDArrayF64]:
        """Ego origin xy (N, 2) and yaw (N,) at times from the scene start."""
        s = self.ego.s_at(t_s)
        return self.road.to_global(s, np.full_like(s, self.ego.d_m))


def _footprints(xy: NDArrayF64, yaw: NDArrayF64, half_l: float, half_w: float) -> NDArrayF64:
    """(T, 4, 2) footprint corners, in loop order."""
    local = np.array([[half_l, half_w], [-half_l, half_w], [-half_l, -half_w], [half_l, -half_w]])
    c, s = np.cos(yaw), np.sin(yaw)
    rx = local[None, :, 0] * c[:, None] - local[None, :, 1] * s[:, None]
    ry = local[None, :, 0] * s[:, None] + local[None, :, 1] * c[:, None]
    return np.stack([rx, ry], axis=-1) + xy[:, None, :]


def obb_overlap_2d(a: NDArrayF64, b: NDArrayF64) -> NDArrayBool:
    """Separating-axis test of pairs of rectangles.

    Args:
        a: (K, 4, 2) corners in loop order.
        b: (K, 4, 2) corners in loop order.

    Returns:
        (K,) True where the rectangles overlap (touching counts as overlap).
    """
    axes = np.concatenate([a[:, 1:3] - a[:, 0:2], b[:, 1:3] - b[:, 0:2]], axis=1)  # (K, 4, 2)
    pa = np.einsum("kcj,kaj->kac", a, axes)
    pb = np.einsum("kcj,kaj->kac", b, axes)
    separated = (pa.max(axis=2) < pb.min(axis=2)) | (pb.max(axis=2) < pa.min(axis=2))
    overlap: NDArrayBool = ~separated.any(axis=1)
    return overlap


class _Occupancy:
    """Footprints of everything placed so far, over all keyframes."""

    def __init__(self, n_times: int) -> None:
        self._corners = np.zeros((64, n_times, 4, 2))
        self._radius = np.zeros(64)
        self._n = 0

    def _centres(self) -> NDArrayF64:
        centres: NDArrayF64 = self._corners[: self._n].mean(axis=2)
        return centres

    def is_free(self, corners: NDArrayF64) -> bool:
        """Whether (T, 4, 2) footprints overlap nothing placed so far."""
        if self._n == 0:
            return True
        centre = corners.mean(axis=1)  # (T, 2)
        radius = float(np.max(np.linalg.norm(corners - centre[:, None, :], axis=2)))
        dist = np.linalg.norm(self._centres() - centre[None], axis=2)  # (E, T)
        near = dist < (self._radius[: self._n, None] + radius)
        if not near.any():
            return True
        e_idx, t_idx = np.nonzero(near)
        hits = obb_overlap_2d(corners[t_idx], self._corners[e_idx, t_idx])
        return not bool(hits.any())

    def add(self, corners: NDArrayF64) -> None:
        """Register (T, 4, 2) footprints."""
        if self._n == len(self._radius):
            self._corners = np.concatenate([self._corners, np.zeros_like(self._corners)])
            self._radius = np.concatenate([self._radius, np.zeros_like(self._radius)])
        centre = corners.mean(axis=1)
        self._corners[self._n] = corners
        self._radius[self._n] = float(np.max(np.linalg.norm(corners - centre[:, None, :], axis=2)))
        self._n += 1


@dataclass
class _Candidate:
    """An object about to be placed."""

    category: Category
    behaviour: Behaviour
    size_wlh_m: tuple[float, float, float]
    shape: str
    motion: Motion


def _make_road(rng: np.random.Generator, catalog: Catalog, drive_side: int) -> Road:
    world = catalog.world
    s = np.arange(-400.0, 600.0 + 1e-9, 0.5)
    if rng.random() < 0.3:
        kappa = np.zeros_like(s)
    else:
        amp = rng.uniform(0.2, 1.0) * world.max_curvature_per_m
        wavelength = rng.uniform(150.0, 400.0)
        kappa = amp * np.sin(2.0 * np.pi * s / wavelength + rng.uniform(0.0, 2.0 * np.pi))
    heading0 = rng.uniform(-np.pi, np.pi)
    ds = np.diff(s)
    heading = heading0 + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    # Put s = 0 at a map-like global position (nuScenes maps span a few km, positive coordinates).
    heading -= np.interp(0.0, s, heading) - heading0
    cx, cy = np.cos(heading), np.sin(heading)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (cx[1:] + cx[:-1]) * ds)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (cy[1:] + cy[:-1]) * ds)])
    x += rng.uniform(400.0, 2400.0) - np.interp(0.0, s, x)
    y += rng.uniform(400.0, 2400.0) - np.interp(0.0, s, y)
    lo, hi = world.lanes_per_direction
    return Road(
        s_m=s,
        x_m=x,
        y_m=y,
        heading_rad=heading,
        lanes_per_direction=int(rng.integers(lo, hi + 1)),
        lane_width_m=world.lane_width_m,
        sidewalk_width_m=float(rng.uniform(*world.sidewalk_width_m)),
        drive_side=drive_side,
    )


def _make_ego(
    rng: np.random.Generator, catalog: Catalog, road: Road, duration_s: float
) -> EgoTrack:
    world = catalog.world
    names = list(world.ego_speed_profiles)
    probs = np.array([world.ego_speed_profiles[n] for n in names])
    profile = names[int(rng.choice(len(names), p=probs / probs.sum()))]
    t = np.arange(0.0, duration_s + 2.0, 0.01)
    v_cruise = rng.uniform(*world.ego_cruise_speed_mps)
    if profile == "cruise":
        accel = rng.uniform(-0.3, 0.3)
        wobble = rng.uniform(0.0, 0.6) * np.sin(2.0 * np.pi * t / rng.uniform(6.0, 14.0))
        v = np.clip(v_cruise + accel * t + wobble, 1.0, 14.0)
    elif profile == "stop":
        t_brake = rng.uniform(0.2, 0.6) * duration_s
        v = np.clip(v_cruise - rng.uniform(1.2, 2.5) * np.maximum(t - t_brake, 0.0), 0.0, None)
    elif profile == "start":
        t_go = rng.uniform(0.2, 0.6) * duration_s
        v = np.clip(rng.uniform(1.0, 2.0) * np.maximum(t - t_go, 0.0), 0.0, v_cruise)
    else:
        v = np.zeros_like(t)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    lane = int(rng.integers(road.lanes_per_direction))
    d = road.drive_side * road.lane_width_m * (lane + 0.5)
    return EgoTrack(t_s=t, s_m=s, d_m=d, profile=profile)


class _Placer:
    """Places objects one unit (single, row, rack, pair) at a time, collision-free."""

    def __init__(
        self,
        rng: np.random.Generator,
        catalog: Catalog,
        road: Road,
        ego: EgoTrack,
        times_s: NDArrayF64,
    ) -> None:
        self.rng = rng
        self.catalog = catalog
        self.world = catalog.world
        self.road = road
        self.ego = ego
        self.times_s = times_s
        self.occupancy = _Occupancy(len(times_s))
        self.objects: list[WorldObject] = []
        total = sum(c.weight for c in catalog.categories.values())
        self.share = {name: c.weight / total for name, c in catalog.categories.items()}
        # The ego occupies its lane too.
        s = ego.s_at(times_s)
        xy, heading = road.to_global(s, np.full_like(s, ego.d_m))
        centre = xy + EGO_CENTRE_AHEAD_M * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
        width, length, _ = EGO_SIZE_WLH_M
        self.occupancy.add(_footprints(centre, heading, length / 2 + 0.4, width / 2 + 0.3))
        self.ego_xy = xy
        self.buildings = self._buildings(float(s[0]) - 110.0, float(s[-1]) + 110.0)
        for b in self.buildings:
            self.occupancy.add(
                _footprints(b.xy_m, b.yaw_rad, b.size_wlh_m[1] / 2, b.size_wlh_m[0] / 2)
            )

    # ---- sampling helpers -------------------------------------------------------------------

    def _sign(self) -> int:
        return 1 if self.rng.random() < 0.5 else -1

    def _size(self, cat: Category, beh: Behaviour) -> tuple[float, float, float]:
        mean = np.array(cat.size_wlh_mean_m)
        std = np.array(cat.size_wlh_std_m)
        size = np.clip(mean + std * self.rng.standard_normal(3), 0.7 * mean, 1.3 * mean)
        size[2] *= beh.height_scale
        return float(size[0]), float(size[1]), float(size[2])

    def _colours(self, cat: Category | None, shape: str) -> tuple[RGB, ...]:
        picks: dict[str, RGB] = {}
        out = []
        for part in self.catalog.shapes[shape].parts:
            if part.colour not in picks:
                options = self.catalog.colour(cat, part.colour)
                base = np.array(options[int(self.rng.integers(len(options)))], dtype=np.float64)
                jitter = 1.0 + self.rng.uniform(-0.06, 0.06)
                rgb = np.clip(np.round(base * jitter), 0, 255).astype(int)
                picks[part.colour] = (int(rgb[0]), int(rgb[1]), int(rgb[2]))
            out.append(picks[part.colour])
        return tuple(out)

    def _behaviour(self, cat: Category) -> Behaviour:
        weights = np.array([b.weight for b in cat.behaviours])
        return cat.behaviours[int(self.rng.choice(len(weights), p=weights / weights.sum()))]

    @staticmethod
    def _lateral_half(size: tuple[float, float, float], rel_yaw: float) -> float:
        width, length, _ = size
        return 0.5 * (abs(math.sin(rel_yaw)) * length + abs(math.cos(rel_yaw)) * width)

    @staticmethod
    def _along_half(size: tuple[float, float, float], rel_yaw: float) -> float:
        width, length, _ = size
        return 0.5 * (abs(math.cos(rel_yaw)) * length + abs(math.sin(rel_yaw)) * width)

    def _motion_through(
        self, s_star: float, d_star: float, t_star: float, motion: Motion
    ) -> Motion:
        """The same motion, shifted so that it passes (s*, d*) at t*."""
        dist = float(motion.travel_m(np.array([t_star]))[0])
        return Motion(
            s0_m=s_star - dist * math.cos(motion.direction_rad),
            d0_m=d_star - dist * math.sin(motion.direction_rad),
            speed0_mps=motion.speed0_mps,
            accel_mps2=motion.accel_mps2,
            direction_rad=motion.direction_rad,
            yaw_offset_rad=motion.yaw_offset_rad,
        )

    def _pose_in_zone(
        self, cat: Category, beh: Behaviour, size: tuple[float, float, float], rare: bool
    ) -> Motion:
        """Draw where (at a random keyframe time) and how a new object moves."""
        rng, road, world = self.rng, self.road, self.world
        t_star = float(rng.uniform(self.times_s[0], self.times_s[-1]))
        ahead = world.rare_placement_ahead_m if rare else world.placement_ahead_m
        if cat.placement_ahead_m is not None:
            ahead = min(ahead, cat.placement_ahead_m)
        s_star = float(self.ego.s_at(np.array([t_star]))[0] + rng.uniform(-ahead, ahead))
        speed = float(rng.uniform(*beh.speed_mps))
        moving = speed > 0.0
        accel = 0.0
        yaw_off = cat.yaw_offset_rad
        lanes, rw, sw = road.lanes_half_width_m, road.half_width_m, road.sidewalk_width_m
        side = self._sign()
        along_road = cat.group in ("row", "rack") or yaw_off != 0.0
        zone = beh.zone
        if zone == "lane":
            dir_sign = self._sign()
            direction = 0.0 if dir_sign > 0 else math.pi
            if size[0] < 1.0:  # two-wheelers keep to the outer edge of the lanes
                d_abs = lanes - 0.9 + rng.normal(0.0, 0.1)
            else:
                lane = int(rng.integers(road.lanes_per_direction))
                d_abs = road.lane_width_m * (lane + 0.5) + rng.normal(0.0, 0.12)
            d_star = road.drive_side * dir_sign * d_abs
            if moving:
                if rng.random() < BRAKING_PROBABILITY:
                    accel = -rng.uniform(0.8, 2.5)
                else:
                    accel = rng.uniform(-0.3, 0.3)
        elif zone == "curb":
            direction = 0.0 if side * road.drive_side > 0 else math.pi
            d_star = side * (rw - 0.5 * size[0] - rng.uniform(0.1, 0.35))
        elif zone == "crossing":
            direction = side * math.pi / 2
            d_star = rng.uniform(-rw + 0.5, rw - 0.5)
        else:
            if moving:
                direction = (
                    rng.uniform(-math.pi, math.pi)
                    if zone == "lot"
                    else (0.0 if self._sign() > 0 else math.pi)
                )
            elif along_road:
                direction = 0.0 if self._sign() > 0 else math.pi
            elif cat.name == RACK_BICYCLE:  # parked across the sidewalk
                direction = side * math.pi / 2 + rng.normal(0.0, 0.12)
            elif zone == "lot" and size[1] > 3.0:  # parked vehicles in rows
                quarter = float(rng.choice([0.0, 0.5, 1.0, -0.5]))
                direction = quarter * math.pi + rng.normal(0.0, 0.04)
            else:
                direction = rng.uniform(-math.pi, math.pi)
            ext = self._lateral_half(size, direction + yaw_off)
            if zone == "sidewalk":
                lo, hi = rw + 0.3 + ext, rw + sw - 0.3 - ext
                d_abs = rng.uniform(lo, hi) if hi > lo else rw + 0.5 * sw
            elif zone == "lot":
                lo, hi = rw + sw + 1.0 + ext, world.lot_max_offset_m - ext
                d_abs = rng.uniform(lo, hi)
            else:  # shoulder: the parking strip at the road edge
                d_abs = rw - ext - rng.uniform(0.05, 0.6)
            d_star = side * d_abs
        base = Motion(0.0, 0.0, speed, accel, float(direction), yaw_off)
        return self._motion_through(s_star, float(d_star), t_star, base)

    # ---- tracks and commits -----------------------------------------------------------------

    def _track(self, motion: Motion) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64]:
        dist = motion.travel_m(self.times_s)
        s = motion.s0_m + dist * math.cos(motion.direction_rad)
        d = motion.d0_m + dist * math.sin(motion.direction_rad)
        xy, heading = self.road.to_global(s, d)
        yaw = heading + motion.direction_rad + motion.yaw_offset_rad
        yaw = (yaw + np.pi) % (2.0 * np.pi) - np.pi
        return xy, yaw, motion.speed_mps(self.times_s)

    def _commit(self, cands: list[_Candidate], *, check: list[bool] | None = None) -> bool:
        """Place all candidates if none of them collides with what is there (all or nothing)."""
        tracks = [self._track(c.motion) for c in cands]
        prints = []
        for c, (xy, yaw, _) in zip(cands, tracks, strict=True):
            width, length, _ = c.size_wlh_m
            half_l, half_w = length / 2 + CLEARANCE_M, width / 2 + CLEARANCE_M
            prints.append(_footprints(xy, yaw, half_l, half_w))
        for i, fp in enumerate(prints):
            if (check is None or check[i]) and not self.occupancy.is_free(fp):
                return False
        for c, (xy, yaw, speed), fp in zip(cands, tracks, prints, strict=True):
            self.occupancy.add(fp)
            self.objects.append(
                WorldObject(
                    oid=len(self.objects),
                    category=c.category.name,
                    size_wlh_m=c.size_wlh_m,
                    shape=c.shape,
                    part_rgb=self._colours(c.category, c.shape),
                    reflectivity=c.category.reflectivity,
                    attribute=c.behaviour.attribute,
                    stopped_attribute=c.behaviour.stopped_attribute,
                    motion=c.motion,
                    xy_m=xy,
                    yaw_rad=yaw,
                    speed_mps=speed,
                    annotated=self._annotation_run(xy),
                )
            )
        return True

    def _annotation_run(self, xy: NDArrayF64) -> NDArrayBool:
        """Keyframes from the first to the last at which the centre is within the radius."""
        near = np.linalg.norm(xy - self.ego_xy, axis=1) <= self.world.annotation_radius_m
        run = np.zeros(len(near), dtype=bool)
        if near.any():
            idx = np.nonzero(near)[0]
            run[idx[0] : idx[-1] + 1] = True
        return run

    def _single(self, cat: Category, rare: bool) -> list[_Candidate]:
        beh = self._behaviour(cat)
        size = self._size(cat, beh)
        motion = self._pose_in_zone(cat, beh, size, rare)
        return [_Candidate(cat, beh, size, beh.shape or cat.shape, motion)]

    def _companion(self, cat: Category, rare: bool) -> list[_Candidate]:
        (primary,) = self._single(cat, rare)
        adult_cat = self.catalog.categories[COMPANION_ADULT]
        moving = primary.behaviour.speed_mps[1] > 0.0
        adult_beh = next(
            b
            for b in adult_cat.behaviours
            if (b.speed_mps[1] > 0.0) == moving and b.zone == "sidewalk"
        )
        adult_size = self._size(adult_cat, adult_beh)
        m = primary.motion
        if cat.companion == "behind":
            along = -(0.5 * primary.size_wlh_m[1] + 0.5 * adult_size[1] + 0.15)
            lateral = 0.0
        else:
            along = self.rng.uniform(-0.2, 0.2)
            lateral = self._sign() * (0.5 * primary.size_wlh_m[0] + 0.5 * adult_size[0] + 0.25)
        heading = m.direction_rad + m.yaw_offset_rad
        ds = along * math.cos(heading) - lateral * math.sin(heading)
        dd = along * math.sin(heading) + lateral * math.cos(heading)
        adult_motion = Motion(
            m.s0_m + ds, m.d0_m + dd, m.speed0_mps, m.accel_mps2, m.direction_rad, m.yaw_offset_rad
        )
        return [
            primary,
            _Candidate(adult_cat, adult_beh, adult_size, adult_cat.shape, adult_motion),
        ]

    def _row(self, cat: Category, n: int, rare: bool) -> list[_Candidate]:
        beh = self._behaviour(cat)
        sizes = [self._size(cat, beh) for _ in range(n)]
        first = self._pose_in_zone(cat, beh, sizes[0], rare)
        rel_yaw = first.direction_rad + first.yaw_offset_rad
        out = []
        offset = 0.0
        for i, size in enumerate(sizes):
            if i > 0:
                gap = self.rng.uniform(*cat.row_gap_m)
                offset += self._along_half(sizes[i - 1], rel_yaw) + gap
                offset += self._along_half(size, rel_yaw)
            m = Motion(
                first.s0_m + offset, first.d0_m, 0.0, 0.0, first.direction_rad, first.yaw_offset_rad
            )
            out.append(_Candidate(cat, beh, size, beh.shape or cat.shape, m))
        return out

    def _rack(self, cat: Category, rare: bool) -> list[_Candidate]:
        beh = self._behaviour(cat)
        bike_cat = self.catalog.categories[RACK_BICYCLE]
        bike_beh = next(b for b in bike_cat.behaviours if b.attribute == "cycle.without_rider")
        n_bikes = int(self.rng.integers(cat.rack_bikes[0], cat.rack_bikes[1] + 1))
        bikes = []
        for _ in range(n_bikes):
            width, length, height = self._size(bike_cat, bike_beh)
            bikes.append((min(width, 0.62), min(length, 1.78), min(height, 1.12)))
        pitch = 0.74
        rack_size = (1.78 + 0.62, n_bikes * pitch + 0.5, cat.size_wlh_mean_m[2])
        rack_motion = self._pose_in_zone(cat, beh, rack_size, rare)
        out = [_Candidate(cat, beh, rack_size, cat.shape, rack_motion)]
        heading = rack_motion.direction_rad + rack_motion.yaw_offset_rad
        for i, size in enumerate(bikes):
            along = (i - 0.5 * (n_bikes - 1)) * pitch
            m = Motion(
                rack_motion.s0_m + along * math.cos(heading),
                rack_motion.d0_m + along * math.sin(heading),
                0.0,
                0.0,
                rack_motion.direction_rad + self._sign() * math.pi / 2,
                0.0,
            )
            out.append(_Candidate(bike_cat, bike_beh, size, bike_beh.shape or bike_cat.shape, m))
        return out

    def place(self, name: str, count: int, guaranteed: int) -> int:
        """Place ``count`` instances of a category (more tries for the first ``guaranteed``).

        Returns:
            How many instances of the category were placed (rack bicycles and companions not
            included).
        """
        cat = self.catalog.categories[name]
        rare = self.share[name] < 0.01
        placed = attempted = 0
        while attempted < count:
            n = 1
            if cat.group == "row":
                n = int(self.rng.integers(cat.row_size[0], cat.row_size[1] + 1))
                n = min(n, count - attempted)
            tries = 80 if (rare or attempted < guaranteed) else 12
            for _ in range(tries):
                if cat.group == "row":
                    cands = self._row(cat, n, rare)
                elif cat.group == "rack":
                    cands = self._rack(cat, rare)
                elif cat.group == "companion":
                    cands = self._companion(cat, rare)
                else:
                    cands = self._single(cat, rare)
                # Bicycles parked in a rack overlap the rack by design: check the rack only.
                check = [True] + [False] * (len(cands) - 1) if cat.group == "rack" else None
                if self._commit(cands, check=check):
                    placed += n
                    break
            attempted += n
        if placed < count:
            logger.debug("placed %d of %d %s instances (no room left)", placed, count, name)
        return placed

    def _buildings(self, s_lo: float, s_hi: float) -> list[WorldObject]:
        """Building blocks along both sides of the road (static, never annotated)."""
        out: list[WorldObject] = []
        lo, hi = self.world.building_offset_m
        rgb_options = self.world.building_rgb
        n_times = len(self.times_s)
        for side in (-1, 1):
            s = s_lo + self.rng.uniform(0.0, 20.0)
            while s < s_hi:
                length = float(self.rng.uniform(12.0, 40.0))
                if self.rng.random() < 0.8:
                    depth = float(self.rng.uniform(10.0, 20.0))
                    d_c = side * (float(self.rng.uniform(lo, hi)) + depth / 2)
                    s_c = s + length / 2
                    xy, heading = self.road.to_global(np.array([s_c]), np.array([d_c]))
                    rgb = rgb_options[int(self.rng.integers(len(rgb_options)))]
                    out.append(
                        WorldObject(
                            oid=-1,
                            category=None,
                            size_wlh_m=(depth, length, float(self.rng.uniform(6.0, 24.0))),
                            shape="building",
                            part_rgb=(rgb,),
                            reflectivity=float(self.rng.uniform(20.0, 60.0)),
                            attribute=None,
                            stopped_attribute=None,
                            motion=Motion(s_c, d_c, 0.0, 0.0, 0.0, 0.0),
                            xy_m=np.repeat(xy, n_times, axis=0),
                            yaw_rad=np.repeat(heading, n_times),
                            speed_mps=np.zeros(n_times),
                            annotated=np.zeros(n_times, dtype=bool),
                        )
                    )
                s += length + float(self.rng.uniform(3.0, 15.0))
        return out


def build_scene(
    rng: np.random.Generator,
    catalog: Catalog,
    placements: dict[str, tuple[int, int]],
    sample_times_s: NDArrayF64,
    location: str,
) -> SceneWorld:
    """Lay out one scene.

    Args:
        rng: the scene's random generator.
        catalog: world parameters.
        placements: category -> (instances to place, of which guaranteed) for this scene.
        sample_times_s: (T,) keyframe times from the scene start, increasing.
        location: nuScenes map location; Singapore drives on the left, Boston on the right.

    Returns:
        The scene; objects that are never within the annotation radius stay in the world as
        unannotated scenery.
    """
    drive_side = 1 if location.startswith("singapore") else -1
    road = _make_road(rng, catalog, drive_side)
    duration = float(sample_times_s[-1])
    ego = _make_ego(rng, catalog, road, duration)
    placer = _Placer(rng, catalog, road, ego, sample_times_s)
    # Rarest first, so that the guaranteed instances find room close to the ego.
    order = sorted(placements, key=lambda n: (placer.share[n], n))
    for name in order:
        count, guaranteed = placements[name]
        placer.place(name, count, guaranteed)
    tracked = placer.objects
    objects = tracked + [replace(b, oid=len(tracked) + i) for i, b in enumerate(placer.buildings)]
    sun_az = rng.uniform(-np.pi, np.pi)
    sun_el = rng.uniform(np.radians(35.0), np.radians(70.0))
    sun = np.array(
        [np.cos(sun_el) * np.cos(sun_az), np.cos(sun_el) * np.sin(sun_az), np.sin(sun_el)]
    )
    return SceneWorld(
        road=road,
        ego=ego,
        objects=tuple(objects),
        sample_times_s=sample_times_s,
        sun_dir=sun,
        description=_describe(road, ego, tracked, location),
    )


def _describe(road: Road, ego: EgoTrack, objects: list[WorldObject], location: str) -> str:
    counts: dict[str, int] = {}
    for obj in objects:
        if obj.category is not None and obj.annotated.any():
            counts[obj.category] = counts.get(obj.category, 0) + 1
    bits = [
        f"Simulated, {location}",
        {
            "cruise": "ego driving",
            "stop": "ego braking to a stop",
            "start": "ego pulling away",
            "stationary": "ego waiting",
        }.get(ego.profile, ego.profile),
        f"{road.lanes_per_direction} lane(s) each way",
    ]
    if counts.get("movable_object.barrier", 0) + counts.get("movable_object.trafficcone", 0) > 4:
        bits.append("barriers and cones")
    if counts.get("static_object.bicycle_rack", 0):
        bits.append("bicycle rack")
    if counts.get("vehicle.construction", 0) or counts.get(
        "human.pedestrian.construction_worker", 0
    ):
        bits.append("construction site")
    peds = sum(v for k, v in counts.items() if k.startswith("human."))
    if peds:
        bits.append(f"{peds} pedestrians")
    bits.append(f"{counts.get('vehicle.car', 0)} cars")
    return ", ".join(bits)
