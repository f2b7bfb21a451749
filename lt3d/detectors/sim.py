"""Simulated detectors (``sim-lidar``, ``sim-camera-2d``, ``sim-camera-3d``): SIMULATED outputs.

Each is a pure function of one scene's GT, a profile (``data/sim.toml``, overridable) and a seed,
vectorised over the scene's boxes. See ``data/sim.toml`` for what each profile reproduces.

Profiles are per taxonomy: the top-level tables of ``sim.toml`` are those of ``nuscenes-lt3d``
(:data:`TAXONOMY`); ``[taxonomies.<name>.<detector>]`` are the whole profiles of another
taxonomy (``av2-lt3d``), which name it in their ``taxonomy`` key. A detector reads the classes of
its profile's taxonomy from the annotations' ``class_<taxonomy>`` column, else from
``class_nuscenes_lt3d``, the LT3D class column every stage reads (an AV2 dataset keeps its
``av2-lt3d`` classes there: its manifest's ``class_columns``).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from functools import cache
from importlib import resources
from typing import Any

import numpy as np
import pyarrow as pa

from lt3d.detectors.scene import SceneInputs, scene_seed
from lt3d.errors import InputError, UnknownName
from lt3d.geometry.boxes import Boxes3D
from lt3d.geometry.camera import CameraBatch, candidate_pairs, project_box_pairs
from lt3d.geometry.se3 import quat_from_yaw, yaw_from_quat
from lt3d.io.store import Dataset
from lt3d.taxonomy import load_taxonomy
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

TAXONOMY = "nuscenes-lt3d"
#: The LT3D class column of the annotations (any taxonomy's, unless it has its own column).
LT3D_CLASS_COLUMN = "class_nuscenes_lt3d"
_TAXONOMIES_KEY = "taxonomies"
#: Profile keys that are not parameters (never overridden).
_RESERVED = ("version", "taxonomy")


@cache
def _profile_doc() -> dict[str, Any]:
    text = resources.files("lt3d.detectors").joinpath("data", "sim.toml").read_text()
    return tomllib.loads(text)


def profile_taxonomies() -> tuple[str, ...]:
    """The taxonomies with shipped profiles (:data:`TAXONOMY` first)."""
    return (TAXONOMY, *sorted(_profile_doc().get(_TAXONOMIES_KEY, {})))


@cache
def profiles(taxonomy: str = TAXONOMY) -> dict[str, dict[str, Any]]:
    """The shipped error profiles of ``taxonomy``, by detector name.

    Raises:
        UnknownName: a taxonomy without shipped profiles.
    """
    doc = _profile_doc()
    if taxonomy == TAXONOMY:
        return {k: v for k, v in doc.items() if k != _TAXONOMIES_KEY}
    per = doc.get(_TAXONOMIES_KEY, {})
    if taxonomy not in per:
        raise UnknownName(f"no simulated-detector profiles for taxonomy {taxonomy!r}; expected "
                          f"one of {list(profile_taxonomies())}")
    return {str(k): dict(v) for k, v in per[taxonomy].items()}


def profile_taxonomy(p: dict[str, Any]) -> str:
    """The taxonomy a profile is for (its ``taxonomy`` key; :data:`TAXONOMY` without one)."""
    return str(p.get("taxonomy", TAXONOMY))


def dataset_taxonomy(manifest: dict[str, Any]) -> str:
    """The taxonomy the simulated detectors use on a dataset (from its manifest).

    The first of the manifest's ``taxonomies`` (an AV2 ingest writes ``["av2-lt3d"]``) that has
    shipped profiles; :data:`TAXONOMY` for a manifest without (every nuScenes-format dataset).
    """
    for name in manifest.get("taxonomies") or ():
        if isinstance(name, str) and name in profile_taxonomies():
            return name
    return TAXONOMY


def detector_params(reg: Any, overrides: dict[str, Any] | None, taxonomy: str, *,
                    label: str = "params") -> tuple[dict[str, Any], str]:
    """A registered detector's params and profile version on a dataset of ``taxonomy``.

    For :data:`TAXONOMY`, and for a detector configured otherwise than by a ``sim.toml``
    profile (``reg.configure``: the learned ones), exactly ``reg.params(overrides)`` and
    ``reg.version`` (nuScenes keys unchanged); for another taxonomy the detector's shipped
    profile there (:func:`profiles`).
    """
    if taxonomy == TAXONOMY or getattr(reg, "configure", None) is not None:
        return reg.params(overrides, label=label), str(reg.version)
    params = profile(reg.name, overrides, label=label, taxonomy=taxonomy)
    return params, str(params["version"])


def taxonomy_of_dataset(dataset: Dataset) -> str:
    """:func:`dataset_taxonomy` of a dataset in the store."""
    return dataset_taxonomy(dataset.manifest)


class ParameterError(InputError, ValueError):
    """A bad detector parameter override (an :class:`InputError`, and a ``ValueError``)."""


# Bounds of the numeric parameters, by parameter name: (low, high, low excluded). They apply to
# every number of the parameter (each of a list's, each of a table's). Parameters not named here
# are finite and >= 0 (sigmas, counts, rates, ranges, pixel sizes).
_UNIT = (0.0, 1.0, False)
_BOUNDS: dict[str, tuple[float | None, float | None, bool]] = {
    # probabilities, fractions and multipliers of a probability
    "recall": _UNIT,
    "few_points_factor": _UNIT,
    "quality": _UNIT,
    "class_accuracy": _UNIT,
    "recall_by_visibility": _UNIT,
    "recall_quality": _UNIT,
    "confusion": _UNIT,
    "rare_fp": _UNIT,
    # divisors and Beta-distribution parameters: strictly positive
    "recall_range_m": (0.0, None, True),
    "score_tp": (0.0, None, True),
    "score_fp": (0.0, None, True),
    "rare_fp_score": (0.0, None, True),
    "upscale": (0.0, None, True),
    "win_stride": (0.0, None, True),
    # HOG: the pyramid's scale step must grow; the SVM threshold is any margin
    "scale": (1.0, None, True),
    "hit_threshold": (None, None, False),
}


def _bounds_text(lo: float | None, hi: float | None, open_lo: bool) -> str:
    if lo is None and hi is None:
        return "a finite number"
    if hi is None:
        return f"a number {'>' if open_lo else '>='} {lo:g}"
    return f"a number in {'(' if open_lo else '['}{lo:g}, {hi:g}]"


def _check_value(value: Any, default: Any, top: str, path: str,
                 fail: Callable[[str, str, Any], ParameterError],
                 taxonomy: str = TAXONOMY) -> None:
    """Check ``value`` against the shape and type of the profile's ``default`` (recursively)."""
    classes = load_taxonomy(taxonomy).classes
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise fail(path, "true or false", value)
    elif isinstance(default, int | float):
        lo, hi, open_lo = _BOUNDS.get(top, (0.0, None, False))
        what = _bounds_text(lo, hi, open_lo)
        if isinstance(default, int):
            what = what.replace("a number", "an integer")
            ok_type = isinstance(value, int) and not isinstance(value, bool)
        else:
            ok_type = isinstance(value, int | float) and not isinstance(value, bool)
        if not ok_type or not math.isfinite(value):
            raise fail(path, what, value)
        if (lo is not None and (value < lo or (open_lo and value == lo))) or (
            hi is not None and value > hi
        ):
            raise fail(path, what, value)
    elif isinstance(default, str):
        if default in classes:
            if not isinstance(value, str) or value not in classes:
                raise fail(path, f"a class of {taxonomy} ({', '.join(classes)})", value)
        elif not isinstance(value, str):
            raise fail(path, "a string", value)
    elif isinstance(default, list):
        if default and all(isinstance(d, str) for d in default):  # a selection, e.g. channels
            if (not isinstance(value, list) or not value
                    or any(not isinstance(v, str) or v not in default for v in value)):
                raise fail(path, f"a non-empty list of some of {default}", value)
        elif default and all(isinstance(d, list) for d in default):  # a list of entries
            if not isinstance(value, list):
                raise fail(path, f"a list of entries like {default[0]}", value)
            for i, v in enumerate(value):
                _check_value(v, default[0], top, f"{path}[{i}]", fail, taxonomy)
        else:  # a fixed-length vector
            if not isinstance(value, list) or len(value) != len(default):
                raise fail(path, f"a list of {len(default)} values like {default}", value)
            for i, (v, d) in enumerate(zip(value, default, strict=True)):
                _check_value(v, d, top, f"{path}[{i}]", fail, taxonomy)
    elif isinstance(default, dict):
        if not isinstance(value, dict):
            raise fail(path, f"a table like {default}", value)
        class_keys = all(k in classes for k in default)
        first = next(iter(default.values()))
        for k, v in value.items():
            if class_keys and k not in classes:
                raise fail(f"{path}.{k}", f"a class of {taxonomy} as the key", k)
            if not class_keys and k not in default:
                raise fail(f"{path}.{k}", f"a key in {sorted(default)}", k)
            _check_value(v, default.get(k, first), top, f"{path}.{k}", fail, taxonomy)


def check_overrides(name: str, overrides: dict[str, Any] | None, *,
                    label: str = "params", taxonomy: str = TAXONOMY) -> None:
    """Check parameter overrides of detector ``name`` against its profile, before any work.

    Each value must have the type and shape of the profile's value (a number, an integer, a
    boolean, a class name, a vector of the same length, a table of the same kind of entries)
    and lie in the parameter's range (probabilities in [0, 1], divisors and Beta parameters
    > 0, other numbers finite and >= 0).

    Args:
        name: the detector (a key of :func:`profiles`).
        overrides: parameter name -> value.
        label: how the overrides were given, naming the field: ``--set`` gives
            ``--set recall``, ``params`` gives ``params.recall``.
        taxonomy: whose profile (:func:`profiles`); class names are that taxonomy's.

    Raises:
        ParameterError: an unknown parameter or a bad value, naming the detector (record) and
            the field.
    """
    base = profiles(taxonomy).get(name)
    if base is None:
        raise UnknownName(f"detector {name!r} has no profile for taxonomy {taxonomy!r}; "
                          f"expected one of {sorted(profiles(taxonomy))}")

    def field(path: str) -> str:
        return f"{label} {path}" if label.startswith("-") else f"{label}.{path}"

    def fail(path: str, what: str, got: Any) -> ParameterError:
        return ParameterError(f"expected {what}, got {got!r:.80}", record=name, field=field(path))

    for k, v in (overrides or {}).items():
        if k not in base or k in _RESERVED:
            known = sorted(p for p in base if p not in _RESERVED)
            raise ParameterError(f"unknown parameter {k!r}; expected one of {known}",
                                 record=name, field=field(str(k)))
        _check_value(v, base[k], k, k, fail, taxonomy)


def profile(name: str, overrides: dict[str, Any] | None = None, *,
            label: str = "params", taxonomy: str = TAXONOMY) -> dict[str, Any]:
    """A detector's profile of ``taxonomy`` with ``overrides`` applied (checked first)."""
    check_overrides(name, overrides, label=label, taxonomy=taxonomy)
    base = dict(profiles(taxonomy)[name])
    base.update(overrides or {})
    return base


def _logit(p: NDArrayF64) -> NDArrayF64:
    q = np.clip(p, 1e-6, 1 - 1e-6)
    return np.asarray(np.log(q / (1 - q)), dtype=np.float64)


def _beta(rng: np.random.Generator, ab: list[float], n: int) -> NDArrayF64:
    return np.asarray(rng.beta(ab[0], ab[1], n), dtype=np.float64)


def _gt(scene: SceneInputs, taxonomy: str = TAXONOMY) -> tuple[Any, NDArrayI64, NDArrayBool]:
    """GT rows with a class of ``taxonomy``, their class codes and whether they exist at all."""
    tax = load_taxonomy(taxonomy)
    ann = scene.annotations
    own = "class_" + taxonomy.replace("-", "_")
    column = own if own in ann.column_names else LT3D_CLASS_COLUMN
    names = ann.column(column).to_pylist()
    index = {c: i for i, c in enumerate(tax.classes)}
    unknown = sorted({c for c in names if c is not None and c not in index})
    if unknown:
        raise InputError(f"expected classes of {taxonomy} (the detector profile's), got "
                         f"{unknown[:5]}", file="annotations", field=column)
    codes = np.array([index[c] if c is not None else -1 for c in names], dtype=np.int64)
    return ann, codes, codes >= 0


def _detections_3d(
    scene: SceneInputs, sample: NDArrayI64, cls: NDArrayI64, score: NDArrayF64,
    center: NDArrayF64, lwh: NDArrayF64, yaw: NDArrayF64, vel: NDArrayF64,
    *, taxonomy: str = TAXONOMY,
) -> pa.Table:
    tax = load_taxonomy(taxonomy)
    order = np.lexsort((-score, sample))  # per sample, by descending score
    sample, cls, score = sample[order], cls[order], score[order]
    center, lwh, yaw, vel = center[order], lwh[order], yaw[order], vel[order]
    first = np.searchsorted(sample, sample, side="left")
    q = quat_from_yaw(yaw) if len(yaw) else np.zeros((0, 4))
    tokens = np.array(scene.samples.column("sample_token").to_pylist(), dtype=object)
    n = len(sample)
    return pa.table({
        "sample_token": pa.array(list(tokens[sample]) if n else [], pa.string()),
        "scene_token": pa.array([scene.scene_token] * n, pa.string()),
        "detection_index": pa.array((np.arange(n) - first).astype(np.int32)),
        "class_name": pa.array([tax.classes[c] for c in cls], pa.string()),
        "score": pa.array(score),
        "tx_m": center[:, 0], "ty_m": center[:, 1], "tz_m": center[:, 2],
        "length_m": lwh[:, 0], "width_m": lwh[:, 1], "height_m": lwh[:, 2],
        "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
        "vx_m_per_s": vel[:, 0], "vy_m_per_s": vel[:, 1],
        "attribute_name": pa.array([None] * n, pa.string()),
        "logit": pa.array(_logit(score)),
    })


def _columns(ann: Any, names: tuple[str, ...]) -> NDArrayF64:
    return np.column_stack([np.asarray(ann.column(c).to_numpy(), dtype=np.float64)
                            for c in names]).reshape(ann.num_rows, len(names))


def _background(
    rng: np.random.Generator, scene: SceneInputs, per_sample: float, max_range_m: float,
    freq: NDArrayF64,
) -> tuple[NDArrayI64, NDArrayI64, NDArrayF64]:
    """Random false positives: sample rows, classes (by GT frequency), BEV positions."""
    n_s = scene.samples.num_rows
    counts = rng.poisson(per_sample, n_s)
    sample = np.repeat(np.arange(n_s), counts)
    k = len(sample)
    cls = rng.choice(len(freq), size=k, p=freq)
    r = max_range_m * np.sqrt(rng.uniform(0.02, 1.0, k))
    a = rng.uniform(-math.pi, math.pi, k)
    ego = _columns(scene.samples, ("ego_tx_m", "ego_ty_m", "ego_tz_m"))
    xy = ego[sample, :2] + np.column_stack([r * np.cos(a), r * np.sin(a)])
    return sample, cls, np.column_stack([xy, ego[sample, 2] + 0.8])


def _class_freq(codes: NDArrayI64, taxonomy: str = TAXONOMY) -> NDArrayF64:
    n = len(load_taxonomy(taxonomy).classes)
    f = np.bincount(codes[codes >= 0], minlength=n).astype(np.float64) + 0.5
    return np.asarray(f / f.sum(), dtype=np.float64)


@cache
def _class_sizes(taxonomy: str = TAXONOMY) -> NDArrayF64:
    """A typical (l, w, h) per class, in taxonomy order, for background false positives.

    The synthetic world's mean box size of each raw category the class maps
    (``size_wlh_mean_m`` of ``lt3d/synth/data/categories.toml``, near the nuScenes class means),
    averaged with the categories' sampling weights (bus: bendy and rigid; emergency_vehicle:
    ambulance and police). For ``av2-lt3d``: of the AV2 world's object kinds labelled with the
    class (``lt3d/synth/data/av2_categories.toml``). Read-only, the same every call.
    """
    tax = load_taxonomy(taxonomy)
    if tax.dataset == "av2":
        from lt3d.synth.av2 import load_av2_catalog

        av2 = load_av2_catalog()
        cats = av2.catalog.categories
        mapping = dict(av2.av2_category)
    else:
        from lt3d.synth.catalog import load_catalog

        cats = load_catalog().categories
        mapping = dict(tax.mapping)
    sizes = np.empty((len(tax.classes), 3), dtype=np.float64)
    for i, cls in enumerate(tax.classes):
        raws = [r for r, c in mapping.items() if c == cls]
        wlh = np.array([cats[r].size_wlh_mean_m for r in raws], dtype=np.float64)
        weight = np.array([cats[r].weight for r in raws], dtype=np.float64)
        w, length, h = ((weight / weight.sum())[:, None] * wlh).sum(axis=0)
        sizes[i] = (length, w, h)
    sizes.setflags(write=False)
    return sizes


def sim_lidar(scene: SceneInputs, seed: int, p: dict[str, Any]) -> pa.Table:
    """SIMULATED CenterPoint-like 3D detections of one scene."""
    taxonomy = profile_taxonomy(p)
    tax = load_taxonomy(taxonomy)
    rng = scene_seed(seed, scene.scene_token)
    ann, codes, has = _gt(scene, taxonomy)
    dist = ann.column("ego_dist_m").to_numpy()
    pts = ann.column("num_lidar_pts").to_numpy()
    recall = p["recall"] * np.exp(-dist / p["recall_range_m"])
    recall = np.where(pts < p["few_points"], recall * p["few_points_factor"], recall)
    det = has & (pts >= p["min_lidar_pts"]) & (dist < p["max_range_m"])
    det &= rng.random(len(codes)) < recall
    idx = np.nonzero(det)[0]
    k = len(idx)
    center = _columns(ann, ("tx_m", "ty_m", "tz_m"))[idx]
    sigma = p["trans_sigma_m"] + p["trans_sigma_per_m"] * dist[idx]
    center[:, :2] += rng.normal(0, 1, (k, 2)) * sigma[:, None]
    lwh = _columns(ann, ("length_m", "width_m", "height_m"))[idx]
    lwh *= np.exp(rng.normal(0, p["size_sigma_rel"], (k, 3)))
    yaw = yaw_from_quat(_columns(ann, ("qw", "qx", "qy", "qz"))[idx]) if k else np.zeros(0)
    yaw = yaw + rng.normal(0, p["yaw_sigma_rad"], k)
    vel = np.nan_to_num(_columns(ann, ("vx_m_per_s", "vy_m_per_s"))[idx])
    vel += rng.normal(0, p["vel_sigma_m_per_s"], (k, 2))
    cls = codes[idx].copy()
    for src, (dst, prob) in p["confusion"].items():
        m = (cls == tax.classes.index(src)) & (rng.random(k) < prob)
        cls[m] = tax.classes.index(dst)
    score = _beta(rng, p["score_tp"], k)
    sample = ann.column("_sample").to_numpy(zero_copy_only=False).astype(np.int64)[idx]
    parts = [(sample, cls, score, center, lwh, yaw, vel)]
    # High-scoring false positives on rare classes, on objects of their dominant sibling.
    for src, targets in p["rare_fp"].items():
        on = np.nonzero(cls == tax.classes.index(src))[0]
        for dst, prob in targets:
            pick = on[rng.random(len(on)) < prob]
            j = len(pick)
            c2 = center[pick] + np.column_stack([rng.normal(0, 0.2, (j, 2)), np.zeros(j)])
            parts.append((sample[pick], np.full(j, tax.classes.index(dst)),
                          _beta(rng, p["rare_fp_score"], j), c2, lwh[pick], yaw[pick], vel[pick]))
    # Background false positives.
    bs, bc, bxyz = _background(rng, scene, p["background_fp_per_sample"], p["max_range_m"],
                               _class_freq(codes, taxonomy))
    j = len(bs)
    parts.append((bs, bc, _beta(rng, p["score_fp"], j), bxyz, _class_sizes(taxonomy)[bc],
                  rng.uniform(-math.pi, math.pi, j), np.zeros((j, 2))))
    cat = [np.concatenate([part[i] for part in parts]) for i in range(7)]
    return _detections_3d(scene, *cat, taxonomy=taxonomy)


def sim_camera_3d(scene: SceneInputs, seed: int, p: dict[str, Any]) -> pa.Table:
    """SIMULATED FCOS3D-like monocular 3D detections: good classes, poor depth."""
    taxonomy = profile_taxonomy(p)
    tax = load_taxonomy(taxonomy)
    rng = scene_seed(seed + 3_000_003, scene.scene_token)
    ann, codes, has = _gt(scene, taxonomy)
    dist = ann.column("ego_dist_m").to_numpy()
    vis = np.array(ann.column("visibility_level").to_pylist(), dtype=object)
    ok = has & (dist < p["max_range_m"])
    if p["visible_only"]:
        ok &= vis != "v0-40"
    ok &= rng.random(len(codes)) < p["recall"] * np.exp(-dist / p["recall_range_m"])
    idx = np.nonzero(ok)[0]
    k = len(idx)
    sample = ann.column("_sample").to_numpy(zero_copy_only=False).astype(np.int64)[idx]
    ego = _columns(scene.samples, ("ego_tx_m", "ego_ty_m", "ego_tz_m"))[sample]
    center = _columns(ann, ("tx_m", "ty_m", "tz_m"))[idx]
    ray = center[:, :2] - ego[:, :2]
    d = np.linalg.norm(ray, axis=1, keepdims=True)
    unit = ray / np.maximum(d, 1e-6)
    depth_err = rng.normal(0, 1, (k, 1)) * (p["depth_sigma_rel"] * d + p["depth_sigma_per_m"] * d)
    lateral = rng.normal(0, p["lateral_sigma_m"], (k, 1)) * np.column_stack([-unit[:, 1],
                                                                            unit[:, 0]])
    center[:, :2] += unit * depth_err + lateral
    lwh = _columns(ann, ("length_m", "width_m", "height_m"))[idx]
    lwh *= np.exp(rng.normal(0, p["size_sigma_rel"], (k, 3)))
    yaw = yaw_from_quat(_columns(ann, ("qw", "qx", "qy", "qz"))[idx]) if k else np.zeros(0)
    yaw = yaw + rng.normal(0, p["yaw_sigma_rad"], k)
    cls = codes[idx].copy()
    wrong = rng.random(k) >= p["class_accuracy"]
    for i in np.nonzero(wrong)[0]:
        sib = tax.siblings(tax.classes[cls[i]])
        cls[i] = tax.classes.index(sib[int(rng.integers(len(sib)))])
    score = _beta(rng, p["score_tp"], k)
    bs, bc, bxyz = _background(rng, scene, p["background_fp_per_sample"], p["max_range_m"],
                               _class_freq(codes, taxonomy))
    j = len(bs)
    parts = [(sample, cls, score, center, lwh, yaw, np.zeros((k, 2))),
             (bs, bc, _beta(rng, p["score_fp"], j), bxyz, _class_sizes(taxonomy)[bc],
              rng.uniform(-math.pi, math.pi, j), np.zeros((j, 2)))]
    cat = [np.concatenate([part[i] for part in parts]) for i in range(7)]
    return _detections_3d(scene, *cat, taxonomy=taxonomy)


def _project_own_sample(
    boxes: Boxes3D, box_sample: NDArrayI64, cams: pa.Table, cam_sample: NDArrayI64
) -> tuple[NDArrayI64, NDArrayI64, NDArrayF64]:
    """The valid hull-cut 2D boxes of each box in its own sample's cameras.

    Returns ``(box, camera row, xyxy)`` by box, then camera row: the pairs, in that order, of
    ``project_boxes_to_cameras(boxes, all cameras, hull=True)`` that are valid and share the
    box's sample, with the same values. Only the box's own sample's cameras are paired, and
    :func:`~lt3d.geometry.camera.candidate_pairs` drops the pairs that cannot project (which
    have no valid box either way): a few pairs per box instead of one per camera of the scene.
    """
    order = np.argsort(cam_sample, kind="stable")  # camera rows by sample, in row order
    batch = CameraBatch.from_columns(cams.take(pa.array(order)))
    sorted_sample = cam_sample[order]
    start = np.searchsorted(sorted_sample, box_sample, side="left").astype(np.int64)
    count = np.searchsorted(sorted_sample, box_sample, side="right").astype(np.int64) - start
    radius = 0.5 * np.sqrt(np.sum(boxes.size_lwh_m**2, axis=1))
    cb, ci = candidate_pairs(batch, boxes.center_m, radius, start, count)
    proj = project_box_pairs(batch, boxes.corners(), cb, ci, hull=True)
    ok = proj.valid
    return cb[ok], order[ci[ok]].astype(np.int64), proj.xyxy[ok]


def sim_camera_2d(scene: SceneInputs, seed: int, p: dict[str, Any]) -> pa.Table:
    """SIMULATED DINO-like 2D detections in every camera image of one scene."""
    taxonomy = profile_taxonomy(p)
    tax = load_taxonomy(taxonomy)
    rng = scene_seed(seed + 2_000_003, scene.scene_token)
    ann, codes, has = _gt(scene, taxonomy)
    q = float(p["quality"])
    lo, hi = p["recall_quality"]
    acc_lo, acc_hi = p["class_accuracy"]
    recall_q = lo + (hi - lo) * q
    accuracy = acc_lo + (acc_hi - acc_lo) * q
    cams = scene.cameras
    ann_sample = ann.column("_sample").to_numpy(zero_copy_only=False).astype(np.int64)
    cam_sample = cams.column("_sample").to_numpy(zero_copy_only=False).astype(np.int64)
    dist = ann.column("ego_dist_m").to_numpy()
    vis = ann.column("visibility_level").to_pylist()
    no_vis = float(p.get("recall_without_visibility", 0.5))  # a dataset without levels (AV2)
    rv = np.array([p["recall_by_visibility"].get(v, 0.5) if v else no_vis for v in vis])
    keep = np.nonzero(has & (dist < p["max_range_m"]))[0]
    rows: dict[str, list[Any]] = {k: [] for k in ("sample", "cam", "cls", "score", "box")}
    if len(keep) and cams.num_rows:
        boxes = Boxes3D.from_columns(ann.take(pa.array(keep)))
        b_i, c_i, xyxy = _project_own_sample(boxes, ann_sample[keep], cams, cam_sample)
        h = xyxy[:, 3] - xyxy[:, 1]
        ok = np.nan_to_num(h) >= p["min_height_px"]
        b_i, c_i, xyxy = b_i[ok], c_i[ok], xyxy[ok]
        g = keep[b_i]
        pr = rv[g] * np.exp(-dist[g] / p["recall_range_m"]) * recall_q
        hit = rng.random(len(g)) < pr
        b_i, c_i, g = b_i[hit], c_i[hit], g[hit]
        box = xyxy[hit].copy()
        wh = np.column_stack([box[:, 2] - box[:, 0], box[:, 3] - box[:, 1]])
        jitter = rng.normal(0, 1, (len(g), 4)) * (p["box_sigma_rel"] * np.tile(wh, 2)
                                                  + p["box_sigma_px"])
        box += jitter
        cls = codes[g].copy()
        for i in np.nonzero(rng.random(len(g)) >= accuracy)[0]:
            sib = tax.siblings(tax.classes[cls[i]])
            cls[i] = tax.classes.index(sib[int(rng.integers(len(sib)))])
        rows["sample"].append(cam_sample[c_i])
        rows["cam"].append(c_i)
        rows["cls"].append(cls)
        rows["score"].append(_beta(rng, p["score_tp"], len(g)))
        rows["box"].append(box)
    # Background false positives per image.
    n_fp = rng.poisson(p["background_fp_per_image"], cams.num_rows)
    c_fp = np.repeat(np.arange(cams.num_rows), n_fp)
    k = len(c_fp)
    w = cams.column("width_px").to_numpy(zero_copy_only=False).astype(float)[c_fp]
    hgt = cams.column("height_px").to_numpy(zero_copy_only=False).astype(float)[c_fp]
    bw, bh = rng.uniform(15, 200, k), rng.uniform(15, 200, k)
    x1, y1 = rng.uniform(0, 1, k) * (w - bw), rng.uniform(0, 1, k) * (hgt - bh)
    rows["sample"].append(cam_sample[c_fp])
    rows["cam"].append(c_fp)
    rows["cls"].append(rng.choice(len(tax.classes), size=k, p=_class_freq(codes, taxonomy)))
    rows["score"].append(_beta(rng, p["score_fp"], k))
    rows["box"].append(np.column_stack([x1, y1, x1 + bw, y1 + bh]).reshape(k, 4))
    cam = np.concatenate(rows["cam"]).astype(np.int64)
    score = np.concatenate(rows["score"])
    box = np.concatenate(rows["box"]).reshape(-1, 4)
    cls_all = np.concatenate(rows["cls"]).astype(np.int64)
    # Clip to the image; keep boxes with area.
    wmax = cams.column("width_px").to_numpy(zero_copy_only=False).astype(float)[cam]
    hmax = cams.column("height_px").to_numpy(zero_copy_only=False).astype(float)[cam]
    box[:, [0, 2]] = np.clip(box[:, [0, 2]], 0, wmax[:, None])
    box[:, [1, 3]] = np.clip(box[:, [1, 3]], 0, hmax[:, None])
    good = (box[:, 2] > box[:, 0]) & (box[:, 3] > box[:, 1])
    cam, score, box, cls_all = cam[good], score[good], box[good], cls_all[good]
    order = np.lexsort((-score, cam))
    cam, score, box, cls_all = cam[order], score[order], box[order], cls_all[order]
    first = np.searchsorted(cam, cam, side="left")
    n = len(cam)
    cam_tokens = np.array(cams.column("sample_data_token").to_pylist(), dtype=object)
    cam_samples = np.array(cams.column("sample_token").to_pylist(), dtype=object)
    channels = np.array(cams.column("channel").to_pylist(), dtype=object)
    return pa.table({
        "sample_token": pa.array(list(cam_samples[cam]) if n else [], pa.string()),
        "scene_token": pa.array([scene.scene_token] * n, pa.string()),
        "sample_data_token": pa.array(list(cam_tokens[cam]) if n else [], pa.string()),
        "channel": pa.array(list(channels[cam]) if n else [], pa.string()),
        "detection_index": pa.array((np.arange(n) - first).astype(np.int32)),
        "class_name": pa.array([tax.classes[c] for c in cls_all], pa.string()),
        "score": pa.array(score),
        "x1_px": box[:, 0], "y1_px": box[:, 1], "x2_px": box[:, 2], "y2_px": box[:, 3],
        "logit": pa.array(_logit(score)),
    })
