"""A generic, CPU-deterministic training loop: AdamW + one-cycle, progress bar, validation, resume.

Use::

    seed_everything(seed)                  # before building the model (its initial weights)
    model = build(cfg)
    result = fit(model, cfg.train, batches=lambda epoch: ..., steps_per_epoch=n,
                 loss=lambda model, batch: {"loss": ..., "heatmap": ...},
                 out=out_dir, seed=seed, validate=lambda model, epoch: {"mAP": ...})
    save_checkpoint(out_dir, model.state_dict(), card)   # lt3d.models.checkpoint

* ``batches(epoch)`` yields the epoch's batches; it must depend only on the seed and the epoch
  (use :func:`epoch_order` and :func:`epoch_rng`), which is what makes a resumed run give the
  bytes of an uninterrupted one.
* ``loss(model, batch)`` returns named scalar tensors, ``loss`` the one optimised; every term is
  averaged over the epoch into :attr:`TrainResult.final_losses`.
* ``validate(model, epoch)`` (optional) runs every ``val_every`` epochs and after the last one,
  in ``eval`` mode under ``torch.inference_mode``.
* After every ``checkpoint_every`` epochs the resumable state is written to ``OUT/last/``
  (``model.safetensors``, ``optimizer.safetensors``, ``state.json``: epoch, scheduler, losses,
  seed and config digest, all safetensors/JSON, no pickle). ``resume=True`` continues from it
  (refused if it was written with another seed or config).

Same seed, same config, same data, same thread count: the same weights bytes. The loop sets
``torch.use_deterministic_algorithms(True)``.
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lt3d.errors import InputError
from lt3d.models.checkpoint import _atomic_write, read_safetensors, write_safetensors
from lt3d.models.config import TrainConfig, config_digest

if TYPE_CHECKING:
    import torch
    from rich.console import Console

LAST_DIR = "last"
STATE_FILE = "state.json"
OPTIMIZER_FILE = "optimizer.safetensors"
MODEL_FILE = "model.safetensors"


@dataclass
class TrainResult:
    """What :func:`fit` reached.

    Attributes:
        epochs: epochs trained in all (resumed ones included).
        resumed_from: epochs that were already done when this call started.
        final_losses: each loss term's mean over the last epoch.
        history: per epoch, each loss term's mean.
        val_metrics: the last validation's metrics (empty without ``validate``).
        steps: optimiser steps in all.
    """

    epochs: int
    resumed_from: int
    final_losses: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)
    val_metrics: dict[str, float] = field(default_factory=dict)
    steps: int = 0


def seed_everything(seed: int, *, threads: int | None = None) -> None:
    """Seed Python, numpy and torch; make torch deterministic; optionally set its threads."""
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 (third-party code drawing from the global)
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    if threads is not None:
        torch.set_num_threads(threads)


def epoch_rng(seed: int, epoch: int, stream: int = 0) -> np.random.Generator:
    """A random stream that depends only on the seed, the epoch and a stream number."""
    return np.random.default_rng([seed, epoch, stream])


def epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    """The shuffled order of ``n`` training samples in ``epoch``."""
    return epoch_rng(seed, epoch).permutation(n)


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig, total_steps: int
                   ) -> tuple[torch.optim.AdamW, torch.optim.lr_scheduler.OneCycleLR]:
    """AdamW and its one-cycle schedule over ``total_steps`` steps, from ``cfg``."""
    import torch

    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay,
                            betas=(cfg.betas[0], cfg.betas[1]))
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=cfg.lr, total_steps=max(1, total_steps), pct_start=cfg.pct_start,
        div_factor=cfg.div_factor, final_div_factor=cfg.final_div_factor,
        anneal_strategy="cos", cycle_momentum=False,
    )
    return opt, sched


def _jsonable(value: Any) -> bool:
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError):
        return False
    return True


def _save_state(folder: Path, model: torch.nn.Module, opt: torch.optim.AdamW,
                sched: torch.optim.lr_scheduler.OneCycleLR, state: dict[str, Any]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    write_safetensors(folder / MODEL_FILE, model.state_dict())
    sd = opt.state_dict()
    tensors = {f"state.{i}.{k}": v for i, s in sd["state"].items() for k, v in s.items()}
    write_safetensors(folder / OPTIMIZER_FILE, tensors)
    body = {**state, "param_groups": sd["param_groups"],
            "scheduler": {k: v for k, v in sched.state_dict().items() if _jsonable(v)}}
    # the state file last: it is what says the folder is complete
    _atomic_write(folder / STATE_FILE, (json.dumps(body, sort_keys=True, indent=1) + "\n").encode())


def _load_state(folder: Path, model: torch.nn.Module, opt: torch.optim.AdamW,
                sched: torch.optim.lr_scheduler.OneCycleLR, *, seed: int, digest: str
                ) -> dict[str, Any]:
    from lt3d.models.checkpoint import load_into

    path = folder / STATE_FILE
    try:
        body = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot resume: expected the training state JSON ({exc})",
                         file=str(path)) from None
    for key, want in (("seed", seed), ("config_digest", digest)):
        if body.get(key) != want:
            raise InputError(f"cannot resume: the state was written with {key} "
                             f"{body.get(key)!r}, this run has {want!r}", file=str(path),
                             field=key)
    load_into(model, read_safetensors(folder / MODEL_FILE), file=str(folder / MODEL_FILE))
    flat = read_safetensors(folder / OPTIMIZER_FILE)
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, t in flat.items():
        _, i, k = name.split(".", 2)
        state.setdefault(int(i), {})[k] = t
    opt.load_state_dict({"state": state, "param_groups": body["param_groups"]})
    sched.load_state_dict({**sched.state_dict(), **body["scheduler"]})
    return dict(body)


class _Rate:
    """A rich column: optimiser steps per second."""

    def __new__(cls) -> Any:
        from rich.progress import ProgressColumn
        from rich.text import Text

        class Rate(ProgressColumn):
            def render(self, task: Any) -> Text:
                speed = task.finished_speed or task.speed
                return Text(f"{speed:.2f} it/s" if speed else "-- it/s")

        return Rate()


def fit(
    model: torch.nn.Module,
    cfg: TrainConfig,
    *,
    batches: Callable[[int], Iterable[Any]],
    steps_per_epoch: int,
    loss: Callable[[torch.nn.Module, Any], Mapping[str, torch.Tensor]],
    out: Path,
    seed: int,
    validate: Callable[[torch.nn.Module, int], Mapping[str, float]] | None = None,
    resume: bool = False,
    config_id: Any = None,
    progress: bool = True,
    console: Console | None = None,
    description: str = "train",
) -> TrainResult:
    """Train ``model`` with AdamW + one-cycle for ``cfg.epochs`` epochs (see the module doc).

    Args:
        model: the model (built after :func:`seed_everything`).
        cfg: the ``[train]`` block.
        batches: ``epoch -> batches`` (deterministic in seed and epoch).
        steps_per_epoch: the number of batches ``batches`` yields per epoch.
        loss: ``(model, batch) -> named losses``; ``loss`` is the one optimised.
        out: the output folder (``OUT/last/`` holds the resumable state).
        seed: the run's seed (recorded; a resume with another seed is refused).
        validate: ``(model, epoch) -> metrics``, or None.
        resume: continue from ``OUT/last/`` when it exists.
        config_id: the whole model config (its digest is recorded; a resume with another
            config is refused); ``cfg`` when None.
        progress: show a progress bar (loss, it/s, ETA) on ``console`` (stderr by default).
        console: where the bar goes.
        description: the bar's label.

    Raises:
        InputError: a loss that is not finite (names the epoch and step), or a resume state
            from another seed or config.
    """
    import torch

    out = Path(out)
    total = cfg.epochs * steps_per_epoch
    opt, sched = make_optimizer(model, cfg, total)
    digest = config_digest(config_id if config_id is not None else cfg)
    last = out / LAST_DIR
    start, history, val_metrics, steps = 0, [], {}, 0
    if resume and (last / STATE_FILE).exists():
        body = _load_state(last, model, opt, sched, seed=seed, digest=digest)
        start, history = int(body["epoch"]), list(body["history"])
        val_metrics, steps = dict(body.get("val_metrics", {})), int(body["steps"])
    resumed_from = start

    bar: Any = None
    if progress:
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        from lt3d.cliutil import err_console

        bar = Progress(TextColumn("{task.description}"), BarColumn(),
                       TextColumn("{task.completed}/{task.total}"),
                       TextColumn("loss {task.fields[loss]}"), _Rate(), TimeRemainingColumn(),
                       console=console or err_console, transient=False)
        bar.start()
        task = bar.add_task(description, total=total, completed=start * steps_per_epoch,
                            loss="--")
    try:
        for epoch in range(start, cfg.epochs):
            model.train()
            sums: dict[str, float] = {}
            n = 0
            for batch in batches(epoch):
                terms = loss(model, batch)
                value = terms["loss"]
                if not torch.isfinite(value):
                    raise InputError(f"the loss is not finite ({value.item()!r})",
                                     record=f"epoch {epoch} step {n}", field="loss")
                opt.zero_grad(set_to_none=True)
                value.backward()  # type: ignore[no-untyped-call]
                if cfg.grad_clip_norm > 0:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip_norm)
                opt.step()
                sched.step()
                steps += 1
                n += 1
                for k, v in terms.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
                if bar is not None:
                    bar.update(task, advance=1, loss=f"{float(value.detach()):.4f}")
            means = {k: v / max(n, 1) for k, v in sorted(sums.items())}
            history.append(means)
            done = epoch + 1
            if validate is not None and (
                done == cfg.epochs or (cfg.val_every and done % cfg.val_every == 0)
            ):
                model.eval()
                with torch.inference_mode():
                    val_metrics = {k: float(v) for k, v in validate(model, epoch).items()}
                if bar is not None:
                    shown = ", ".join(f"{k} {v:.4f}" for k, v in val_metrics.items()
                                      if math.isfinite(v) and "/" not in k)
                    bar.console.print(f"epoch {done}: validation {shown}", highlight=False)
            if done % cfg.checkpoint_every == 0 or done == cfg.epochs:
                _save_state(last, model, opt, sched, {
                    "epoch": done, "steps": steps, "history": history, "seed": seed,
                    "config_digest": digest, "val_metrics": val_metrics})
    finally:
        if bar is not None:
            bar.stop()
    model.eval()
    return TrainResult(epochs=cfg.epochs, resumed_from=resumed_from,
                       final_losses=dict(history[-1]) if history else {}, history=history,
                       val_metrics=val_metrics, steps=steps)


__all__ = ["TrainResult", "epoch_order", "epoch_rng", "fit", "make_optimizer",
           "seed_everything"]
