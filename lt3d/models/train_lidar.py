"""``lt3d train lidar``: train a CenterPoint config on a split of a dataset in the store.

The run reads the split's frames once, then trains with :func:`lt3d.models.training.fit`
(augmentations drawn from the seed, epoch and sample position only), validates with
:func:`lt3d.models.evaluate.simple_map` on ``val_split`` when given, and writes the checkpoint
(``model.safetensors`` + ``card.json``) into ``out``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import lt3d
from lt3d.models import centerpoint as cp
from lt3d.models.checkpoint import Card, git_commit, save_checkpoint
from lt3d.models.config import config_dict, config_digest, load_config
from lt3d.models.lidar_data import Frame, load_frames, split_samples
from lt3d.models.training import epoch_order, epoch_rng, fit, seed_everything


def read_split(dataset: Any, split: str, cfg: cp.CenterPointConfig) -> list[Frame]:
    """The frames of ``split`` with GT of the config's taxonomy."""
    from lt3d.taxonomy import load_taxonomy

    classes = tuple(load_taxonomy(cfg.taxonomy).classes)
    return load_frames(dataset, split_samples(dataset, split), sweeps=cfg.input.sweeps,
                       taxonomy_classes=classes)


def train_lidar(config: str | Path, *, dataset: str, split: str, out: Path,
                store: str | Path | None = None, val_split: str | None = None, seed: int = 0,
                epochs: int | None = None, resume: bool = False, command: str = "",
                progress: bool = True, threads: int | None = None,
                frames: list[Frame] | None = None, val_frames: list[Frame] | None = None
                ) -> Card:
    """Train ``config`` on ``dataset``/``split``; write and return the checkpoint's card.

    Args:
        config: a config file or shipped config name.
        dataset: dataset name in the store.
        split: training split.
        out: output folder (the checkpoint, and ``last/`` to resume from).
        store: the store.
        val_split: validation split (mAP after the last epoch and every ``val_every``).
        seed: the seed (weights init, shuffling, augmentation).
        epochs: overrides ``train.epochs``.
        resume: continue from ``out/last/``.
        command: the command line, recorded in the card.
        progress: show the progress bar.
        threads: torch threads (None: torch's default).
        frames: the training frames already read (tests); read from the store when None.
        val_frames: the validation frames already read (tests).

    Raises:
        lt3d.errors.InputError: a bad config, an unknown dataset or split, a bad point cloud.
    """
    from dataclasses import replace

    import torch

    from lt3d.io.store import Store
    from lt3d.models.evaluate import simple_map
    from lt3d.taxonomy import load_taxonomy

    cfg = load_config(config, cp.CenterPointConfig)
    if epochs is not None:
        cfg = replace(cfg, train=replace(cfg.train, epochs=epochs))
    ds = Store(store).open_dataset(dataset)
    if frames is None:
        frames = read_split(ds, split, cfg)
    if val_split is not None and val_frames is None:
        val_frames = read_split(ds, val_split, cfg)
    classes = list(load_taxonomy(cfg.taxonomy).classes)
    seed_everything(seed, threads=threads)
    model = cp.build(cfg)
    hm = model.hm
    bs = cfg.train.batch_size
    steps = (len(frames) + bs - 1) // bs

    def batches(epoch: int) -> Iterator[cp.Batch]:
        order = epoch_order(len(frames), seed, epoch)
        for i in range(0, len(order), bs):
            items = []
            for j in order[i: i + bs]:
                pts, boxes = cp.augment(frames[int(j)], cfg.augment,
                                        epoch_rng(seed, epoch, 1 + int(j)))
                items.append((pts, boxes, frames[int(j)].labels))
            yield cp.collate(items, cfg, hm, with_targets=True)

    def validate(m: torch.nn.Module, epoch: int) -> dict[str, float]:
        assert val_frames is not None
        dec = cp.predict(model, val_frames, batch_size=bs)
        res = simple_map(dec, val_frames, classes, pc_range=cfg.input.pc_range)
        return {"mAP_2m": res["mAP"], **{k: v for k, v in res.items() if k != "mAP"}}

    res = fit(model, cfg.train, batches=batches, steps_per_epoch=steps,
              loss=lambda m, b: cp.compute_loss(model, b), out=Path(out), seed=seed,
              validate=validate if val_frames else None, resume=resume, config_id=cfg,
              progress=progress, description=f"train {cfg.name}")
    card = Card(
        model=cp.MODEL, name=cfg.name, config=config_dict(cfg), config_digest=config_digest(cfg),
        taxonomy=cfg.taxonomy, classes=classes,
        dataset={"name": dataset, "fingerprint": ds.fingerprint, "split": split},
        val_split=val_split, seed=seed, epochs=res.epochs, lt3d_version=lt3d.__version__,
        git_commit=git_commit(), command=command,
        final_losses=res.final_losses,
        val_metrics={k: v for k, v in res.val_metrics.items() if math.isfinite(v)},
        extra={**cp.describe(cfg), "train_samples": len(frames), "steps": res.steps},
    )
    return save_checkpoint(Path(out), model.state_dict(), card)
