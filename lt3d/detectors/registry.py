"""One registry of the detectors lt3d runs: name -> spec (modality, version, profile)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from lt3d.detectors import hog, sim
from lt3d.detectors.learned import learned3d_detectors
from lt3d.detectors.learned2d import learned2d_detectors
from lt3d.detectors.scene import SceneInputs
from lt3d.errors import UnknownName


@dataclass(frozen=True)
class RegisteredDetector:
    """A detector lt3d can run.

    Attributes:
        name: registry name.
        modality: ``lidar`` (3D), ``camera-2d`` or ``camera-3d``.
        table: the detections table it fills (``detections_3d`` or ``detections_2d``).
        simulated: whether its output is simulated from the GT (always labelled so).
        description: one line for reports.
        run: ``(scene, dataroot, seed, params) -> Arrow table`` for one scene.
        configure: for a detector without a ``sim.toml`` profile (the learned ones):
            ``(overrides, label) -> params``, checking the overrides before any work.
        identity: ``params -> (weights file, key params)``: what goes into the cache key
            instead of the raw params (the weights' SHA-256 and the model config, not paths);
            it loads and validates the model's files, before anything is written.
        model_version: the version of a detector with ``configure`` (in its cache key).
    """

    name: str
    modality: str
    table: str
    simulated: bool
    description: str
    run: Callable[[SceneInputs, Path, int, dict[str, Any]], pa.Table]
    configure: Callable[[dict[str, Any] | None, str], dict[str, Any]] | None = None
    identity: Callable[[dict[str, Any]], tuple[Path | None, dict[str, Any]]] | None = None
    model_version: int = 1

    @property
    def version(self) -> int:
        """Version of the detector's profile (part of its cache key)."""
        if self.configure is not None:
            return self.model_version
        return int(sim.profiles()[self.name]["version"])

    def params(
        self, overrides: dict[str, Any] | None = None, *, label: str = "params",
        taxonomy: str = sim.TAXONOMY,
    ) -> dict[str, Any]:
        """The detector's parameters (its profile for ``taxonomy``) with ``overrides`` applied.

        Raises:
            lt3d.detectors.sim.ParameterError: an unknown parameter, or a value of the wrong
                type or out of range (:func:`lt3d.detectors.sim.check_overrides`); ``label``
                names how the overrides were given (``--set`` on the command line).
        """
        if self.configure is not None:
            return self.configure(overrides, label)
        return sim.profile(self.name, overrides, label=label, taxonomy=taxonomy)


DETECTORS: dict[str, RegisteredDetector] = {
    "sim-lidar": RegisteredDetector(
        "sim-lidar", "lidar", "detections_3d", True,
        "SIMULATED CenterPoint-like LiDAR detector",
        lambda scene, root, seed, p: sim.sim_lidar(scene, seed, p),
    ),
    "sim-camera-2d": RegisteredDetector(
        "sim-camera-2d", "camera-2d", "detections_2d", True,
        "SIMULATED DINO-like 2D camera detector",
        lambda scene, root, seed, p: sim.sim_camera_2d(scene, seed, p),
    ),
    "sim-camera-3d": RegisteredDetector(
        "sim-camera-3d", "camera-3d", "detections_3d", True,
        "SIMULATED FCOS3D-like monocular 3D detector",
        lambda scene, root, seed, p: sim.sim_camera_3d(scene, seed, p),
    ),
    "hog-people": RegisteredDetector(
        "hog-people", "camera-2d", "detections_2d", False,
        "OpenCV HOG people detector (real, on the camera images)",
        lambda scene, root, seed, p: hog.hog_people(scene, root, p),
    ),
}
DETECTORS.update(learned2d_detectors(RegisteredDetector))
DETECTORS.update(learned3d_detectors(RegisteredDetector))


def get_detector(name: str) -> RegisteredDetector:
    """A registered detector by name."""
    try:
        return DETECTORS[name]
    except KeyError:
        raise UnknownName(
            f"unknown detector {name!r}; expected one of {sorted(DETECTORS)}"
        ) from None
