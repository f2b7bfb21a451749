"""The synthetic world's parameters, read from ``lt3d/synth/data/categories.toml``.

Nothing about a category (size, frequency, motion, appearance) is decided in code: it is all in
that file, parsed and validated here into frozen dataclasses.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

RGB = tuple[int, int, int]
ZONES = ("lane", "curb", "sidewalk", "crossing", "lot", "shoulder")
GROUPS = ("single", "row", "rack", "companion")
COMPANION_ADULT = "human.pedestrian.adult"
RACK_BICYCLE = "vehicle.bicycle"


@dataclass(frozen=True)
class Part:
    """One solid sub-box of a shape, as fractions of the object box.

    Attributes:
        x: (lo, hi) along the length, in [-0.5, 0.5].
        y: (lo, hi) along the width, in [-0.5, 0.5].
        z: (lo, hi) along the height, in [0, 1].
        colour: colour slot name (category palette first, then the global colours).
    """

    x: tuple[float, float]
    y: tuple[float, float]
    z: tuple[float, float]
    colour: str


@dataclass(frozen=True)
class Shape:
    """A body made of non-overlapping axis-aligned parts.

    Attributes:
        name: shape name.
        parts: the parts.
        independent_parts: draw each part as its own object (open structures such as racks).
    """

    name: str
    parts: tuple[Part, ...]
    independent_parts: bool


@dataclass(frozen=True)
class Behaviour:
    """How an instance is placed and moves.

    Attributes:
        weight: relative probability among the category's behaviours.
        zone: placement zone, one of :data:`ZONES`.
        speed_mps: (lo, hi) range of the initial speed.
        attribute: nuScenes attribute while moving (or always), None for attribute-less classes.
        stopped_attribute: attribute once the speed drops below the moving threshold.
        shape: shape override, None for the category's.
        height_scale: factor on the sampled height.
    """

    weight: float
    zone: str
    speed_mps: tuple[float, float]
    attribute: str | None
    stopped_attribute: str | None
    shape: str | None
    height_scale: float


@dataclass(frozen=True)
class Category:
    """Per-category parameters; see the comments at the top of ``categories.toml``."""

    name: str
    index: int
    description: str
    weight: float
    min_per_split: int
    size_wlh_mean_m: tuple[float, float, float]
    size_wlh_std_m: tuple[float, float, float]
    shape: str
    group: str
    companion: str
    row_size: tuple[int, int]
    row_gap_m: tuple[float, float]
    rack_bikes: tuple[int, int]
    yaw_offset_rad: float
    placement_ahead_m: float | None
    reflectivity: float
    palette: dict[str, tuple[RGB, ...]]
    behaviours: tuple[Behaviour, ...]


@dataclass(frozen=True)
class WorldParams:
    """World-level parameters (the ``[world]`` table)."""

    instances_per_scene: int
    annotation_radius_m: float
    render_radius_m: float
    lidar_max_range_m: float
    lidar_elevation_deg: tuple[float, float]
    lidar_beams: int
    lidar_azimuth_steps: int
    lidar_range_noise_m: float
    surface_margin_m: float
    lane_width_m: float
    lanes_per_direction: tuple[int, int]
    sidewalk_width_m: tuple[float, float]
    lot_max_offset_m: float
    building_offset_m: tuple[float, float]
    max_curvature_per_m: float
    placement_ahead_m: float
    rare_placement_ahead_m: float
    moving_speed_mps: float
    keyframe_interval_us: int
    ego_speed_profiles: dict[str, float]
    ego_cruise_speed_mps: tuple[float, float]
    locations: dict[str, float]
    sky_rgb: RGB
    horizon_rgb: RGB
    ground_rgb: RGB
    road_rgb: RGB
    sidewalk_rgb: RGB
    marking_rgb: RGB
    building_rgb: tuple[RGB, ...]
    jpeg_quality: int


@dataclass(frozen=True)
class Catalog:
    """Everything in ``categories.toml``.

    Attributes:
        world: world parameters.
        colours: named colours.
        shapes: shapes by name.
        categories: categories by raw nuScenes name, in category-table order.
        attributes: attribute descriptions by name, in attribute-table order.
    """

    world: WorldParams
    colours: dict[str, RGB]
    shapes: dict[str, Shape]
    categories: dict[str, Category]
    attributes: dict[str, str]

    def colour(self, category: Category | None, slot: str) -> tuple[RGB, ...]:
        """The candidate colours of a slot for a category (palette first, then global)."""
        if category is not None and slot in category.palette:
            return category.palette[slot]
        if slot in self.colours:
            return (self.colours[slot],)
        owner = category.name if category is not None else "world"
        raise ValueError(f"colour slot {slot!r} of {owner}: expected a palette or colours entry")


def _pair(value: Any, what: str) -> tuple[float, float]:
    if not (isinstance(value, list) and len(value) == 2):
        raise ValueError(f"{what}: expected a [lo, hi] pair, got {value!r}")
    lo, hi = float(value[0]), float(value[1])
    if lo > hi:
        raise ValueError(f"{what}: expected lo <= hi, got {value!r}")
    return lo, hi


def _int_pair(value: Any, what: str) -> tuple[int, int]:
    lo, hi = _pair(value, what)
    return int(lo), int(hi)


def _triple(value: Any, what: str) -> tuple[float, float, float]:
    if not (isinstance(value, list) and len(value) == 3):
        raise ValueError(f"{what}: expected 3 numbers, got {value!r}")
    return float(value[0]), float(value[1]), float(value[2])


def _rgb(value: Any, what: str) -> RGB:
    if not (isinstance(value, list) and len(value) == 3 and all(0 <= int(c) <= 255 for c in value)):
        raise ValueError(f"{what}: expected [r, g, b] in 0..255, got {value!r}")
    return int(value[0]), int(value[1]), int(value[2])


def _parse_shape(name: str, raw: dict[str, Any]) -> Shape:
    parts = []
    for i, p in enumerate(raw["parts"]):
        what = f"shape.{name}.parts[{i}]"
        x, y, z = _pair(p["x"], what + ".x"), _pair(p["y"], what + ".y"), _pair(p["z"], what + ".z")
        if not (-0.5 <= x[0] and x[1] <= 0.5 and -0.5 <= y[0] and y[1] <= 0.5):
            raise ValueError(f"{what}: expected x, y within [-0.5, 0.5], got {x}, {y}")
        if not (0.0 <= z[0] and z[1] <= 1.0):
            raise ValueError(f"{what}: expected z within [0, 1], got {z}")
        parts.append(Part(x, y, z, str(p["colour"])))
    for i, a in enumerate(parts):
        for j in range(i + 1, len(parts)):
            b = parts[j]
            if all(
                lo_a < hi_b and lo_b < hi_a
                for (lo_a, hi_a), (lo_b, hi_b) in ((a.x, b.x), (a.y, b.y), (a.z, b.z))
            ):
                raise ValueError(
                    f"shape.{name}: expected disjoint parts, got {i} and {j} overlapping"
                )
    return Shape(name, tuple(parts), bool(raw.get("independent_parts", False)))


def _parse_behaviour(cat: str, i: int, raw: dict[str, Any]) -> Behaviour:
    what = f"category.{cat}.behaviours[{i}]"
    zone = str(raw["zone"])
    if zone not in ZONES:
        raise ValueError(f"{what}.zone: expected one of {ZONES}, got {zone!r}")
    attribute = raw.get("attribute")
    return Behaviour(
        weight=float(raw["weight"]),
        zone=zone,
        speed_mps=_pair(raw["speed_mps"], what + ".speed_mps"),
        attribute=None if attribute is None else str(attribute),
        stopped_attribute=str(raw.get("stopped_attribute", attribute))
        if attribute is not None
        else None,
        shape=None if raw.get("shape") is None else str(raw["shape"]),
        height_scale=float(raw.get("height_scale", 1.0)),
    )


def _parse_category(name: str, raw: dict[str, Any]) -> Category:
    what = f"category.{name}"
    group = str(raw.get("group", "single"))
    if group not in GROUPS:
        raise ValueError(f"{what}.group: expected one of {GROUPS}, got {group!r}")
    palette = {
        slot: tuple(_rgb(c, f"{what}.palette.{slot}") for c in colours)
        for slot, colours in raw.get("palette", {}).items()
    }
    behaviours = tuple(_parse_behaviour(name, i, b) for i, b in enumerate(raw["behaviours"]))
    if not behaviours:
        raise ValueError(f"{what}.behaviours: expected at least one, got none")
    return Category(
        name=name,
        index=int(raw["index"]),
        description=str(raw["description"]),
        weight=float(raw["weight"]),
        min_per_split=int(raw["min_per_split"]),
        size_wlh_mean_m=_triple(raw["size_wlh_mean_m"], what + ".size_wlh_mean_m"),
        size_wlh_std_m=_triple(raw["size_wlh_std_m"], what + ".size_wlh_std_m"),
        shape=str(raw["shape"]),
        group=group,
        companion=str(raw.get("companion", "beside")),
        row_size=_int_pair(raw.get("row_size", [1, 1]), what + ".row_size"),
        row_gap_m=_pair(raw.get("row_gap_m", [0.0, 0.0]), what + ".row_gap_m"),
        rack_bikes=_int_pair(raw.get("rack_bikes", [0, 0]), what + ".rack_bikes"),
        yaw_offset_rad=float(raw.get("yaw_offset_rad", 0.0)),
        placement_ahead_m=(
            None if raw.get("placement_ahead_m") is None else float(raw["placement_ahead_m"])
        ),
        reflectivity=float(raw["reflectivity"]),
        palette=palette,
        behaviours=behaviours,
    )


def _parse_world(raw: dict[str, Any]) -> WorldParams:
    w = raw
    return WorldParams(
        instances_per_scene=int(w["instances_per_scene"]),
        annotation_radius_m=float(w["annotation_radius_m"]),
        render_radius_m=float(w["render_radius_m"]),
        lidar_max_range_m=float(w["lidar_max_range_m"]),
        lidar_elevation_deg=_pair(w["lidar_elevation_deg"], "world.lidar_elevation_deg"),
        lidar_beams=int(w["lidar_beams"]),
        lidar_azimuth_steps=int(w["lidar_azimuth_steps"]),
        lidar_range_noise_m=float(w["lidar_range_noise_m"]),
        surface_margin_m=float(w["surface_margin_m"]),
        lane_width_m=float(w["lane_width_m"]),
        lanes_per_direction=_int_pair(w["lanes_per_direction"], "world.lanes_per_direction"),
        sidewalk_width_m=_pair(w["sidewalk_width_m"], "world.sidewalk_width_m"),
        lot_max_offset_m=float(w["lot_max_offset_m"]),
        building_offset_m=_pair(w["building_offset_m"], "world.building_offset_m"),
        max_curvature_per_m=float(w["max_curvature_per_m"]),
        placement_ahead_m=float(w["placement_ahead_m"]),
        rare_placement_ahead_m=float(w["rare_placement_ahead_m"]),
        moving_speed_mps=float(w["moving_speed_mps"]),
        keyframe_interval_us=int(w["keyframe_interval_us"]),
        ego_speed_profiles={str(k): float(v) for k, v in w["ego_speed_profiles"].items()},
        ego_cruise_speed_mps=_pair(w["ego_cruise_speed_mps"], "world.ego_cruise_speed_mps"),
        locations={str(k): float(v) for k, v in w["locations"].items()},
        sky_rgb=_rgb(w["sky_rgb"], "world.sky_rgb"),
        horizon_rgb=_rgb(w["horizon_rgb"], "world.horizon_rgb"),
        ground_rgb=_rgb(w["ground_rgb"], "world.ground_rgb"),
        road_rgb=_rgb(w["road_rgb"], "world.road_rgb"),
        sidewalk_rgb=_rgb(w["sidewalk_rgb"], "world.sidewalk_rgb"),
        marking_rgb=_rgb(w["marking_rgb"], "world.marking_rgb"),
        building_rgb=tuple(_rgb(c, "world.building_rgb") for c in w["building_rgb"]),
        jpeg_quality=int(w["jpeg_quality"]),
    )


def parse_catalog(raw: dict[str, Any]) -> Catalog:
    """Validate a parsed ``categories.toml``.

    Args:
        raw: the TOML document as returned by :func:`tomllib.loads`.

    Returns:
        The catalog.

    Raises:
        ValueError: a missing or malformed entry, or a reference to an unknown shape, colour or
            attribute.
    """
    shapes = {name: _parse_shape(name, s) for name, s in raw["shape"].items()}
    colours = {name: _rgb(c, f"colours.{name}") for name, c in raw["colours"].items()}
    categories = {name: _parse_category(name, c) for name, c in raw["category"].items()}
    attributes = {str(k): str(v) for k, v in raw["attribute"].items()}
    catalog = Catalog(_parse_world(raw["world"]), colours, shapes, categories, attributes)
    for cat in categories.values():
        shape_names = [cat.shape] + [b.shape for b in cat.behaviours if b.shape is not None]
        for shape_name in shape_names:
            if shape_name not in shapes:
                raise ValueError(f"category.{cat.name}: expected a known shape, got {shape_name!r}")
            for part in shapes[shape_name].parts:
                catalog.colour(cat, part.colour)
        for b in cat.behaviours:
            for attr in (b.attribute, b.stopped_attribute):
                if attr is not None and attr not in attributes:
                    raise ValueError(
                        f"category.{cat.name}: expected a known attribute, got {attr!r}"
                    )
    for required in (COMPANION_ADULT, RACK_BICYCLE):
        if required not in categories:
            raise ValueError(f"categories: expected {required!r}, got no such category")
    return catalog


@cache
def load_catalog() -> Catalog:
    """The packaged catalog (``lt3d/synth/data/categories.toml``)."""
    text = resources.files("lt3d.synth").joinpath("data/categories.toml").read_text("utf-8")
    return parse_catalog(tomllib.loads(text))
