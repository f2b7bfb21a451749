"""Calibration of the late-fusion parameters: greedy, class by class, on a split's LCA0 AP.

The paper (lt3d_reference.md section 8) tunes the per-class temperature tau_c and prior p(c)
"greedily on val, class by class in order of cardinality, maximising that class's AP", and
grid-searches w; the reference code (section 4b) hill-climbs a per-class linear factor with step
0.1. :func:`calibrate` does both, by the preset's ``calibration`` rule:

- ``temperature`` (``mmlf``, ``agreement-only``): for each class, most train-split annotations
  first, ``tau_2d[c]`` over its grid, then ``prior[c]`` over its grid (each keeping the value that
  maximises the class's LCA0 AP, the current value winning ties); then the global ``w`` over its
  grid, maximising the mean LCA0 AP over all classes.
- ``linear`` (``mmlf-reference``): for each class in the same order, the reference tuning's 1-D
  hill-climb on ``factor[c]`` from the preset's value: +step while the AP improves, else -step
  while it improves. Unlike the reference, every candidate is fused from the unchanged inputs
  (the reference fuses each iteration on top of the previous one's scores), with the other
  classes' factors at their current values and the multi-camera maximum kept.

Grids are data (``data/calibration.toml``) and may be overridden. The inputs (LiDAR and camera
cache entries, the sensors, the split's GT) are read once and never modified; each candidate is
fused in memory from them. Projection and matching depend on none of the tuned parameters
(tau, p, factor, w), so they are done once per split (:func:`lt3d.fusion.api.prepare_late`) and
a candidate only re-applies the library's score rules (:func:`lt3d.fusion.api.fuse_late`) to the
stored matches; other candidates go through :func:`lt3d.fusion.fuse`. A per-class step
re-scores only the LiDAR boxes of that class or matched to a 2D detection of it (a fused box
takes the LiDAR or a matched 2D class, so the class's fused boxes are among those) and scores
only that class against that class's GT, at LCA0 (the tests check these shortcuts against a
full fusion and evaluation). A final check
compares the All mAP (LCA0) of the calibrated and uncalibrated parameters on the split:
calibration that would lower it (tuning one class can move another class's boxes, through the
best-camera choice) is rejected: the artifact says so and its ``params`` are empty.

The result is a versioned JSON artifact ``<store>/calibration/<key>.json`` (written atomically;
the key hashes the method and its preset, the input keys, the dataset fingerprint, the splits,
the grids and the evaluation preset). A second call with the same inputs reads it (``cached``).
Its ``params`` are overrides for :func:`lt3d.fusion.fuse` or ``run_fuse(..., calibration=KEY)``.

On an Argoverse 2 dataset (a method of the ``av2-lt3d`` taxonomy, ``mmlf-av2``) the same
searches score with av2's own metric instead (:mod:`lt3d.fusion.calibration_av2`): a class's AP
is ``evaluate_av2``'s AP of that category under the ``av2-lt3d`` preset (50 m, ROI), ``w``
maximises av2's average AP, the classes are ordered by the train logs' box counts, and
``before``/``after`` hold av2's average AP (``All``) and the means of the train-count groups
that are not empty. The evaluation preset is part of the key, so the two never share one.

The code is split by responsibility: :mod:`lt3d.fusion.calibration_artifact` (the key, the
grids, the artifact's reading and writing), :mod:`lt3d.fusion.calibration_inputs` (the inputs
read once, the class order) and :mod:`lt3d.fusion.calibration_search` (scoring candidates, the
greedy searches); this module runs them. Their public names are importable from here too.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pyarrow as pa

import lt3d
from lt3d.errors import InputError
from lt3d.fusion import api
from lt3d.fusion.calibration_artifact import (
    CALIBRATION_VERSION,
    SCHEMA,
    CalibrationResult,
    cached_artifact,
    calibration_dir,
    calibration_key,
    check_grid,
    default_grid,
    load_calibration,
)
from lt3d.fusion.calibration_av2 import (
    Av2FusionInputs,
    Av2Scorer,
    av2_class_order,
    av2_group_maps,
    av2_groups_of,
    load_av2_inputs,
)
from lt3d.fusion.calibration_inputs import (
    FusionInputs,
    class_order,
    group_maps,
    load_inputs,
    open_entries,
    split_class_counts,
)
from lt3d.fusion.calibration_search import (
    CandidateScorer,
    Scorer,
    copy_params,
    tune_linear,
    tune_temperature,
)
from lt3d.fusion.params import resolve_params
from lt3d.io.store import Store, write_json_atomic
from lt3d.metrics.av2.config import Av2Preset, load_av2_preset
from lt3d.metrics.presets import EvalPreset, preset_kind
from lt3d.metrics.presets import load_preset as load_eval_preset

__all__ = [
    "CALIBRATION_VERSION",
    "SCHEMA",
    "CalibrationResult",
    "FusionInputs",
    "calibrate",
    "calibration_key",
    "class_order",
    "default_grid",
    "group_maps",
    "load_calibration",
    "load_inputs",
]

log = logging.getLogger(__name__)

#: The earlier private names (kept for callers that import them from here).
_Scorer = Scorer
_split_class_counts = split_class_counts


def default_eval_preset(taxonomy: str) -> str:
    """The preset a calibration of a fusion taxonomy scores with: ``av2-lt3d`` or ``lt3d``."""
    from lt3d.fusion.calibration_av2 import DEFAULT_PRESET

    return DEFAULT_PRESET if load_av2_preset(DEFAULT_PRESET).taxonomy == taxonomy else "lt3d"


def calibrate(
    method: str,
    dataset: str,
    split: str,
    lidar_key: str,
    camera_key: str,
    store: Store | str | Path | None = None,
    *,
    grid: Mapping[str, Any] | None = None,
    train_split: str = "mini_train",
    inputs: FusionInputs | Av2FusionInputs | None = None,
    params: Mapping[str, Any] | None = None,
    force: bool = False,
    eval_preset: str | None = None,
) -> CalibrationResult:
    """Calibrate a late-fusion method's per-class parameters on ``split`` (module docstring).

    Args:
        method: a late-fusion preset (``mmlf``, ``agreement-only``: temperature calibration;
            ``mmlf-reference``: linear factors).
        dataset: the dataset.
        split: the tuned (and evaluated) split.
        lidar_key: cache key of the LiDAR 3D detections of ``split``.
        camera_key: cache key of the 2D detections of ``split``.
        store: the store.
        grid: the search grid (default: ``data/calibration.toml`` for the preset's rule).
        train_split: the split whose annotation counts order the classes.
        inputs: the inputs already loaded by :func:`load_inputs` (must match the other args).
        params: fixed overrides of the preset (e.g. ``{"w": 0.5}``) the tuning starts from and
            keeps; they are part of the key and of the artifact's ``params``.
        force: recompute even when the artifact is stored.
        eval_preset: the evaluation preset the candidates are scored with (part of the key);
            default ``lt3d``, or ``av2-lt3d`` for a method of the ``av2-lt3d`` taxonomy. An AV2
            preset scores with av2's per-category AP on an ``lt3d ingest av2`` dataset
            (:mod:`lt3d.fusion.calibration_av2`); ``before``/``after`` then hold av2's average
            AP (``All``) and the train-split groups' means that are not empty.

    Returns:
        The artifact: ``params`` (overrides of the preset), ``steps`` (every value tried and its
        AP), ``order`` and ``counts``, ``before``/``after`` (All/Many/Medium/Few mAP at LCA0 on
        ``split``), ``accepted``, ``runtime_s``, ``candidates`` (parameter sets scored) and the
        keyed facts.

    Raises:
        InputError: not a late-fusion method, a bad grid, a missing camera entry.
        UnknownName: an unknown method, dataset or key.
    """
    t0 = time.perf_counter()
    overrides = copy_params(params or {})
    base = resolve_params(method, overrides)
    if base.method != "late":
        raise InputError(f"expected a late-fusion method to calibrate, got {method!r}",
                         field="method")
    g = check_grid(base.calibration, grid if grid is not None else default_grid(
        base.calibration))
    st = store if isinstance(store, Store) else Store(store)
    preset_name = eval_preset or (inputs.preset.name if inputs is not None
                                  else default_eval_preset(base.taxonomy))
    av2 = preset_kind(preset_name) == "av2"
    preset: EvalPreset | Av2Preset
    if inputs is not None:
        ds, lidar_entry, cam_entry = inputs.dataset, inputs.lidar_entry, inputs.camera_entry
        preset = inputs.preset
        if av2 != isinstance(inputs, Av2FusionInputs) or preset.name != preset_name:
            raise InputError(f"expected inputs loaded for the preset {preset_name!r}, got "
                             f"{preset.name!r}", field="inputs")
    else:  # the manifests only, until the key is known not to be cached
        ds, _, lidar_entry, cam_entry = open_entries(st, dataset, lidar_key, camera_key)
        preset = load_av2_preset(preset_name) if av2 else load_eval_preset(preset_name)
    if cam_entry is None or cam_entry.table != "detections_2d":
        raise InputError("expected a 2D detections entry to calibrate with", record=camera_key,
                         field="camera")
    if preset.taxonomy != base.taxonomy:
        raise InputError(f"expected the fusion taxonomy {base.taxonomy} to be evaluated",
                         field="taxonomy")
    key, facts = calibration_key(method, ds, split, lidar_entry, cam_entry, preset,
                                 train_split, g, overrides)
    path = calibration_dir(st) / f"{key}.json"
    found = None if force else cached_artifact(path, st)
    if found is not None:
        return found
    with st.lock("calibration", key):  # one writer per key; a waiter then finds it cached
        found = None if force else cached_artifact(path, st)
        if found is not None:
            return found
        if inputs is None:
            inputs = (load_av2_inputs(dataset, split, lidar_key, camera_key, st, preset_name)
                      if av2 else load_inputs(dataset, split, lidar_key, camera_key, st,
                                              preset_name))
        # The full fusion first: it validates the inputs (``fuse``'s errors) before any shortcut.
        prepared: tuple[pa.Table, api.LateData] | None = None
        if inputs.camera is not None:
            # What ``inputs.fuse`` does, keeping the matches for the search and the final fusion.
            lidar = api._conform(inputs.lidar, "detections_3d", "lidar")
            api._finite(lidar, ("score",), "lidar")
            camera = api._conform(inputs.camera, "detections_2d", "camera_2d")
            prepared = (lidar, api.prepare_late(lidar, camera, inputs.sensors, base))
            fused = api.fuse_prepared(prepared[0], prepared[1], base).detections
        else:
            fused = inputs.fuse(method, overrides or None)
        scorer: CandidateScorer
        if isinstance(inputs, Av2FusionInputs):
            groups = av2_groups_of(inputs, train_split)
            av2_inputs = inputs

            def maps(detections: pa.Table) -> dict[str, float]:
                return av2_group_maps(av2_inputs.evaluate(detections), groups)

            order, counts, counted = av2_class_order(inputs, train_split)
            scorer = Av2Scorer(method, inputs, overrides, prepared)
        else:
            nus_inputs = inputs

            def maps(detections: pa.Table) -> dict[str, float]:
                return group_maps(nus_inputs.evaluate(detections).summary)

            order, counts, counted = class_order(inputs, train_split)
            scorer = Scorer(method, inputs, overrides, prepared)
        before = maps(fused)
        if base.calibration == "temperature":
            tuned, steps = tune_temperature(scorer, base, order, g, overrides)
        else:
            tuned, steps = tune_linear(scorer, base, order, g, overrides)
        if prepared is not None:  # the tuned parameters change no match
            fused = api.fuse_prepared(prepared[0], prepared[1], resolve_params(method, tuned))
            after = maps(fused.detections)
        else:
            after = maps(inputs.fuse(method, tuned))
        accepted = not after["All"] < before["All"]
        doc = {
            "schema": SCHEMA,
            "version": CALIBRATION_VERSION,
            "key": key,
            **facts,
            "order": order,
            "counts": dict(zip(order, counts, strict=True)),
            "counted_split": counted,
            "tuned_params": tuned,
            "params": tuned if accepted else overrides,
            "fused_config_hash": resolve_params(method, tuned if accepted else overrides or None
                                                ).config_hash(),
            "accepted": accepted,
            "before": before,
            "after": after,
            "steps": steps,
            "candidates": scorer.candidates,
            "runtime_s": time.perf_counter() - t0,
            "lt3d_version": lt3d.__version__,
            "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        if isinstance(inputs, Av2FusionInputs):  # what the AV2 scores were (module docstring)
            doc["metric"] = (f"av2 per-category AP of preset {preset_name} (evaluate_av2); "
                             "All: av2's average AP over the categories")
            doc["groups"] = groups
        write_json_atomic(path, doc)
        log.info("%s: computed (All mAP %.4f -> %.4f, %d candidates, %.1f s)", key, before["All"],
                 after["All"], scorer.candidates, doc["runtime_s"])
        return CalibrationResult(key, path, "computed", doc)

