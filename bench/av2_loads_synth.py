"""Check that lt3d's AV2-format synthetic world loads in av2's own readers (av2 0.3.6).

Runs in the project venv: writes the world with ``lt3d synth DATAROOT --format av2`` into a
temporary folder (or takes ``--dataroot`` of an existing one), then runs this same file in the av2
venv (``bench/.venv-av2-0.3.6``, made by ``bash bench/av2env.sh 0.3.6``) with ``--av2-side``,
which checks, for every log of every split:

- ``AV2SensorDataLoader``: the LiDAR sweep timestamps are the annotated ones; every ring camera
  has a frame (``get_closest_img_fpath``) for every sweep; ``get_city_SE3_ego`` finds the pose of
  every sweep and camera frame; ``get_log_pinhole_camera`` gives the intrinsics and size;
- ``read_lidar_sweep`` reads every sweep, and av2's ``Cuboid.compute_interior_points`` counts, for
  every box, the ``num_interior_pts`` the world wrote;
- ``ArgoverseStaticMap.from_map_dir(build_raster=True)``: the map loads with its rasters, the
  ego positions are inside the ROI and the ground height there is 0.

Prints one OK/FAIL line per check and exits non-zero on any FAIL.

    .venv/bin/python bench/av2_loads_synth.py [--logs 2 --sweeps 3 --seed 0]
    .venv/bin/python bench/av2_loads_synth.py --dataroot DIR
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
AV2_PY = HERE / ".venv-av2-0.3.6" / "bin" / "python"
LT3D_BIN = REPO / ".venv" / "bin" / "lt3d"
RING = ("ring_front_center", "ring_front_left", "ring_front_right", "ring_rear_left",
        "ring_rear_right", "ring_side_left", "ring_side_right")


def av2_side(root: Path) -> int:  # pragma: no cover - runs in the av2 venv
    """The checks, in the av2 venv; the number of failures."""
    import numpy as np
    from av2.datasets.sensor.av2_sensor_dataloader import (  # type: ignore[import-not-found]
        AV2SensorDataLoader,
    )
    from av2.map.map_api import (  # type: ignore[import-not-found]
        ArgoverseStaticMap,
        RasterLayerType,
    )
    from av2.utils.io import read_feather, read_lidar_sweep  # type: ignore[import-not-found]

    failures = 0

    def check(ok: bool, what: str) -> None:
        nonlocal failures
        print(("OK   " if ok else "FAIL ") + what)
        failures += 0 if ok else 1

    for split_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        loader = AV2SensorDataLoader(split_dir, split_dir)
        for log in sorted(loader.get_log_ids()):
            tag = f"{split_dir.name}/{log}"
            ann = read_feather(split_dir / log / "annotations.feather")
            sweeps = loader.get_ordered_log_lidar_timestamps(log)
            check(sorted(set(ann["timestamp_ns"].tolist())) == list(sweeps),
                  f"{tag}: LiDAR sweeps are the annotated timestamps ({len(sweeps)})")
            frames = [loader.get_closest_img_fpath(log, cam, int(ts))
                      for cam in RING for ts in sweeps]
            check(all(f is not None and f.is_file() for f in frames),
                  f"{tag}: a frame of every ring camera for every sweep ({len(frames)})")
            stamps = [int(ts) for ts in sweeps] + [int(f.stem) for f in frames if f is not None]
            try:
                for t in stamps:
                    loader.get_city_SE3_ego(log, t)
                check(True, f"{tag}: a pose at every sweep and frame ({len(stamps)})")
            except (KeyError, IndexError, ValueError) as exc:
                check(False, f"{tag}: pose lookup failed: {exc!r}")
            cam = loader.get_log_pinhole_camera(log, "ring_front_center")
            check((cam.width_px, cam.height_px) == (1550, 2048),
                  f"{tag}: ring_front_center {cam.width_px}x{cam.height_px}")
            bad = 0
            n = 0
            for ts in sweeps:
                sweep = read_lidar_sweep(loader.get_lidar_fpath_at_lidar_timestamp(log, ts),
                                         attrib_spec="xyz")
                cuboids = loader.get_labels_at_lidar_timestamp(log, int(ts))
                rows = ann[ann["timestamp_ns"] == ts]
                for cuboid, want in zip(cuboids, rows["num_interior_pts"].tolist(), strict=True):
                    _, mask = cuboid.compute_interior_points(sweep.astype(np.float64))
                    bad += int(int(mask.sum()) != int(want))
                    n += 1
            check(bad == 0, f"{tag}: av2's interior points equal num_interior_pts ({n} boxes, "
                            f"{bad} differ)")
            amap = ArgoverseStaticMap.from_map_dir(split_dir / log / "map", build_raster=True)
            poses = read_feather(split_dir / log / "city_SE3_egovehicle.feather")
            xyz = poses[["tx_m", "ty_m", "tz_m"]].to_numpy()
            roi = amap.get_raster_layer_points_boolean(xyz, RasterLayerType.ROI)
            check(bool(roi.all()), f"{tag}: every ego position is in the ROI ({len(xyz)})")
            heights = amap.raster_ground_height_layer.get_ground_height_at_xy(xyz[:, :2])
            check(bool(np.all(heights == 0)), f"{tag}: ground height 0 under the ego")
    return failures


def main() -> None:
    """Write (or take) a world and run the checks in the av2 venv."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataroot", type=Path)
    parser.add_argument("--logs", type=int, default=2)
    parser.add_argument("--sweeps", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--av2-side", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.av2_side:
        sys.exit(1 if av2_side(args.dataroot) else 0)
    if not AV2_PY.is_file():
        sys.exit(f"{AV2_PY} missing: run bash bench/av2env.sh 0.3.6 first")
    with tempfile.TemporaryDirectory(prefix="lt3d-av2-synth-") as tmp:
        root = args.dataroot
        if root is None:
            root = Path(tmp) / "world"
            subprocess.run([str(LT3D_BIN), "synth", str(root), "--format", "av2", "--scenes",
                            str(args.logs), "--samples-per-scene", str(args.sweeps), "--seed",
                            str(args.seed)], check=True)
        done = subprocess.run([str(AV2_PY), __file__, "--av2-side", "--dataroot", str(root)],
                              check=False)
    sys.exit(done.returncode)


if __name__ == "__main__":
    main()
