"""Commands ``calibrate`` and ``ablate`` (a Typer app; the main CLI mounts its commands)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Annotated, Any

import typer

from lt3d.cliutil import JsonStrictOpt, StoreOpt, console, json_text
from lt3d.cliutil import fail as _fail
from lt3d.errors import LT3DError

app = typer.Typer(help="Fusion calibration and ablation.", no_args_is_help=True,
                  pretty_exceptions_enable=False)


def _check_inputs(store: Path | None, dataset: str, split: str, keys: dict[str, str]) -> None:
    """Refuse input entries of another dataset or split (option -> key), before any work."""
    from lt3d.detections.cache import DetectionCache
    from lt3d.fusion.run import check_entry_matches

    cache = DetectionCache(store)
    ds = cache.store.open_dataset(dataset)
    for option, key in keys.items():
        check_entry_matches(cache.get(key), ds, split, option)


def _grid(path: Path | None) -> dict[str, Any] | None:
    if path is None:
        return None
    try:
        return tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise LT3DError(f"{path}: cannot read the grid: {exc}") from None


@app.command()
def calibrate(
    method: Annotated[str, typer.Argument(help="mmlf, agreement-only or mmlf-reference.")],
    dataset: Annotated[str, typer.Option(help="Dataset name in the store.")],
    split: Annotated[str, typer.Option(help="The split tuned on (and evaluated).")],
    lidar: Annotated[str, typer.Option(help="Cache key of the LiDAR 3D detections.")],
    camera: Annotated[str, typer.Option(help="Cache key of the 2D detections.")],
    train_split: Annotated[
        str, typer.Option(help="Split whose annotation counts order the classes.")
    ] = "mini_train",
    grid: Annotated[
        Path | None, typer.Option(help="TOML grid (keys as lt3d/fusion/data/calibration.toml).")
    ] = None,
    store: StoreOpt = None,
    key_out: Annotated[Path | None, typer.Option(help="Write the artifact's key here.")] = None,
    force: Annotated[bool, typer.Option(
        "--force", help="Recompute even when the result is stored.")] = False,
) -> None:
    """Tune a late-fusion method's per-class parameters greedily on a split."""
    from lt3d.fusion.calibrate import calibrate as run_calibrate

    try:
        _check_inputs(store, dataset, split, {"lidar": lidar, "camera": camera})
        res = run_calibrate(method, dataset, split, lidar, camera, store, grid=_grid(grid),
                            train_split=train_split, force=force)
    except (LT3DError, ValueError) as exc:
        raise _fail(exc) from None
    a = res.artifact
    console.print(f"calibration {res.key}: {res.status} ({a['candidates']} candidates, "
                  f"{a['runtime_s']:.1f} s), {'accepted' if a['accepted'] else 'rejected'}")
    before, after = res.before, res.after
    for g in (g for g in ("All", "Many", "Medium", "Few") if g in before and g in after):
        console.print(f"  {g:<6} mAP {100 * before[g]:.2f} -> {100 * after[g]:.2f}")
    console.print(json.dumps(res.params, sort_keys=True), soft_wrap=True, highlight=False)
    console.print(f"artifact {res.path}", soft_wrap=True, highlight=False)
    if key_out is not None:
        key_out.parent.mkdir(parents=True, exist_ok=True)
        key_out.write_text(res.key + "\n")


@app.command()
def ablate(
    dataset: Annotated[str, typer.Option(help="Dataset name in the store.")],
    split: Annotated[str, typer.Option(help="The split evaluated (and tuned on).")],
    lidar: Annotated[str, typer.Option(help="Cache key of the LiDAR 3D detections.")],
    camera_2d: Annotated[str, typer.Option(help="Cache key of the 2D detections.")],
    camera_3d: Annotated[str, typer.Option(help="Cache key of the camera 3D detections.")],
    train_split: Annotated[
        str, typer.Option(help="Split whose annotation counts order the classes.")
    ] = "mini_train",
    grid: Annotated[
        Path | None, typer.Option(help="TOML grid of the mmlf calibration (temperature keys).")
    ] = None,
    store: StoreOpt = None,
    out: Annotated[Path | None, typer.Option(help="Write the rows as JSON here.")] = None,
    json_strict: JsonStrictOpt = False,
) -> None:
    """The ablation of each fusion step, then the camera detector x matching grid.

    First table: LiDAR, MMF, MMLF, calibration, probabilistic fusion. Second: 2D or 3D camera
    detector, matched on the image plane or in 3D.
    """
    from lt3d.fusion.ablate import ablate as run_ablate
    from lt3d.fusion.ablate import format_grid, format_table, matching_grid

    try:
        _check_inputs(store, dataset, split,
                      {"lidar": lidar, "camera-2d": camera_2d, "camera-3d": camera_3d})
        rows = run_ablate(dataset, split, lidar, camera_2d, camera_3d, store,
                          train_split=train_split, grid=_grid(grid))
        cells = matching_grid(dataset, split, lidar, camera_2d, camera_3d, store)
    except (LT3DError, ValueError) as exc:
        raise _fail(exc) from None
    console.print(format_table(rows), soft_wrap=True, highlight=False)
    console.print("")
    console.print(format_grid(cells), soft_wrap=True, highlight=False)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json_text([r.as_dict() for r in rows], strict=json_strict, indent=2)
                       + "\n")
