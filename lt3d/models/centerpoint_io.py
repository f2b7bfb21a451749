"""Loading a CenterPoint checkpoint folder into a model, validated (see lt3d.models.checkpoint)."""

from __future__ import annotations

from pathlib import Path

from lt3d.models import centerpoint as cp
from lt3d.models.checkpoint import CARD_FILE, load_checkpoint, load_into, read_card
from lt3d.models.config import config_dict, config_digest, config_from_dict, load_config


def load_model(folder: Path, config: str | Path | None = None) -> cp.CenterPoint:
    """The model of a checkpoint folder, in eval mode.

    Args:
        folder: the checkpoint folder (``model.safetensors`` + ``card.json``).
        config: the config the weights must have been trained with (a path or shipped name);
            None: the card's own config (validated as a config).

    Raises:
        lt3d.errors.InputError: the card is not a CenterPoint's of the config's taxonomy and
            classes, its config is invalid or is not ``config``, the weights are missing,
            truncated, pickled, not the card's, or do not fit the model (each named).
    """
    from lt3d.errors import InputError
    from lt3d.taxonomy import load_taxonomy

    folder = Path(folder)
    card_path = str(folder / CARD_FILE)
    if config is not None:
        cfg = load_config(config, cp.CenterPointConfig)
    else:
        cfg = config_from_dict(cp.CenterPointConfig, read_card(folder).config, file=card_path)
    tax = load_taxonomy(cfg.taxonomy)
    tensors, card = load_checkpoint(folder, model=cp.MODEL, taxonomy=cfg.taxonomy,
                                    classes=list(tax.classes), config=config_dict(cfg))
    if card.config_digest != config_digest(cfg):
        raise InputError("the card's config_digest is not its config's", file=card_path,
                         field="config_digest")
    model = cp.build(cfg)
    load_into(model, tensors, file=str(folder / "model.safetensors"))
    return model.eval()
