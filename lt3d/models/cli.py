"""``lt3d train``: train lt3d's own models. Imports no torch until a command runs."""

from __future__ import annotations

import shlex
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from lt3d.cliutil import StoreOpt, console
from lt3d.cliutil import fail as _fail
from lt3d.errors import LT3DError

app = typer.Typer(help="Train lt3d's own models (checkpoints: safetensors + JSON card).",
                  no_args_is_help=True)

ConfigArg = Annotated[str, typer.Argument(
    help="A model config: a .toml path or a shipped name (centerpoint-lt3d).")]
DatasetOpt = Annotated[str, typer.Option(help="Dataset name in the store.")]
SplitOpt = Annotated[str, typer.Option(help="Training split.")]
OutOpt = Annotated[Path, typer.Option(help="Output folder (the checkpoint; last/ to resume).")]
ValOpt = Annotated[str | None, typer.Option(help="Validation split (mAP during training).")]
SeedOpt = Annotated[int, typer.Option(help="Seed: init, shuffling, augmentation.")]
EpochsOpt = Annotated[int | None, typer.Option(help="Override the config's train.epochs.")]
ResumeOpt = Annotated[bool, typer.Option("--resume", help="Continue from OUT/last/.")]
ThreadsOpt = Annotated[int | None, typer.Option(help="torch CPU threads (default: torch's).")]


def _command(*words: str, **options: object) -> str:
    """The command line of these arguments (``None`` and ``False`` options left out)."""
    out = ["lt3d", *words]
    for name, value in options.items():
        flag = "--" + name.replace("_", "-")
        if value is True:
            out.append(flag)
        elif value is not None and value is not False:
            out += [flag, str(value)]
    return shlex.join(out)


@app.command("lidar")
def train_lidar_cmd(
    config: ConfigArg,
    dataset: DatasetOpt,
    split: SplitOpt,
    out: OutOpt,
    val_split: ValOpt = None,
    seed: SeedOpt = 0,
    epochs: EpochsOpt = None,
    resume: ResumeOpt = False,
    threads: ThreadsOpt = None,
    store: StoreOpt = None,
) -> None:
    """Train the LiDAR CenterPoint (grouped / grouping-free head, hierarchy loss on / off)."""
    from lt3d.models.train_lidar import train_lidar

    t0 = time.perf_counter()
    try:
        card = train_lidar(config, dataset=dataset, split=split, out=out, store=store,
                           val_split=val_split, seed=seed, epochs=epochs, resume=resume,
                           command=_command("train", "lidar", config, dataset=dataset,
                                            split=split, val_split=val_split, seed=seed,
                                            epochs=epochs, threads=threads, out=out,
                                            store=store),
                           threads=threads)
    except (LT3DError, ValueError) as exc:
        raise _fail(exc) from None
    _report(card, out, t0, lambda m: f"mAP_2m {m.get('mAP_2m', float('nan')):.4f}")


@app.command("camera-2d")
def train_camera_2d_cmd(
    config: Annotated[str, typer.Argument(
        help="A model config: a .toml path or a shipped name (centernet-2d).")],
    dataset: DatasetOpt,
    split: SplitOpt,
    out: OutOpt,
    val_split: ValOpt = None,
    seed: SeedOpt = 0,
    epochs: EpochsOpt = None,
    resume: ResumeOpt = False,
    threads: ThreadsOpt = None,
    store: StoreOpt = None,
) -> None:
    """Train the 2D camera detector (centernet-2d) on the split's projected 3D GT boxes."""
    from lt3d.models.centernet2d import train_camera_2d

    t0 = time.perf_counter()
    try:
        card = train_camera_2d(config, dataset, split, out, store=store, val_split=val_split,
                               seed=seed, resume=resume, threads=threads, epochs=epochs,
                               command=_command("train", "camera-2d", config, dataset=dataset,
                                                split=split, val_split=val_split, seed=seed,
                                                epochs=epochs, threads=threads, out=out,
                                                store=store))
    except (LT3DError, ValueError) as exc:
        raise _fail(exc) from None
    _report(card, out, t0, lambda m: f"mAP {m['map']:.4f}, AP50 {m['map50']:.4f}")


def _report(card: Any, out: Path, t0: float, metrics: Callable[[dict[str, Any]], str]) -> None:
    """The lines a training command ends with: losses, validation metrics, the checkpoint."""
    losses = ", ".join(f"{k} {v:.4f}" for k, v in card.final_losses.items())
    console.print(f"{card.name}: {card.epochs} epochs in {time.perf_counter() - t0:.0f} s; "
                  f"final {losses}", highlight=False)
    if card.val_metrics:
        console.print(f"validation on {card.val_split}: {metrics(card.val_metrics)}",
                      highlight=False)
    console.print(f"checkpoint: {out} (sha256 {card.weights_sha256[:16]}...)", highlight=False)
