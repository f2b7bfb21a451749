"""Checkpoints: safetensors weights plus a JSON card. Never a pickle.

A checkpoint is a folder holding

* ``model.safetensors``: the model's tensors (``safetensors``; no code, no pickle), and
* ``card.json``: the :class:`Card`: what the weights are (architecture, config, taxonomy and its
  classes), how they were made (dataset name, fingerprint and split, validation split, seed,
  epochs, lt3d version and git commit, the exact command), what they reached (final losses,
  validation metrics) and the SHA-256 of the weights file.

:func:`save_checkpoint` writes both (each staged then renamed; the card last, and the card's
digest ties it to the weights, so a half-written pair is refused on load).
:func:`load_checkpoint` validates before any tensor is used: the card is JSON of this format,
names the expected architecture and taxonomy (same classes, same order), its config parses into
the model's config class, the weights file is a complete safetensors file (not a pickle, not
truncated) with the card's digest, and the tensors have the names and shapes of the model's
own (:func:`load_into`). Each failure is an :class:`~lt3d.errors.InputError` naming the file and
the field. Nothing here calls ``torch.load``.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import subprocess
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lt3d.errors import InputError

if TYPE_CHECKING:
    import torch

WEIGHTS_FILE = "model.safetensors"
CARD_FILE = "card.json"
CARD_FORMAT = "lt3d-checkpoint"
CARD_VERSION = 1
#: The first bytes of the files that must never be read as weights.
_PICKLE_MAGIC = (b"\x80",)  # pickle protocol >= 2
_ZIP_MAGIC = b"PK\x03\x04"  # torch.save's zip container (a pickle inside)
_MAX_HEADER = 100_000_000


@dataclass(frozen=True)
class Card:
    """What a checkpoint is and how it was made (``card.json``).

    Attributes:
        model: the architecture (``centerpoint``, ``centernet-2d``).
        name: the config's name (``centerpoint-lt3d``).
        config: the model config as plain data (:func:`lt3d.models.config.config_dict`).
        config_digest: SHA-256 of the config's canonical JSON.
        taxonomy: the taxonomy of the output classes.
        classes: the taxonomy's classes in output order.
        dataset: ``{"name", "fingerprint", "split"}`` of the training data.
        val_split: the validation split, or None.
        seed: the training seed.
        epochs: epochs trained.
        lt3d_version: the lt3d version that trained it.
        git_commit: the source tree's git commit (``unknown`` outside a checkout).
        command: the exact command line that trained it.
        final_losses: the mean of each loss term over the last epoch.
        val_metrics: the last validation's metrics (empty without a validation split).
        weights_sha256: SHA-256 of ``model.safetensors`` (filled in by :func:`save_checkpoint`).
        extra: anything else a model records (JSON-able).
    """

    model: str
    name: str
    config: dict[str, Any]
    config_digest: str
    taxonomy: str
    classes: list[str]
    dataset: dict[str, str]
    val_split: str | None
    seed: int
    epochs: int
    lt3d_version: str
    git_commit: str
    command: str
    final_losses: dict[str, float] = field(default_factory=dict)
    val_metrics: dict[str, float] = field(default_factory=dict)
    weights_sha256: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        """The card as JSON text (sorted keys, indented, trailing newline)."""
        body = {"format": CARD_FORMAT, "format_version": CARD_VERSION, **asdict(self)}
        return json.dumps(body, sort_keys=True, indent=2, allow_nan=False) + "\n"


_CARD_TYPES: dict[str, tuple[type, ...]] = {
    "model": (str,), "name": (str,), "config": (dict,), "config_digest": (str,),
    "taxonomy": (str,), "classes": (list,), "dataset": (dict,), "val_split": (str, type(None)),
    "seed": (int,), "epochs": (int,), "lt3d_version": (str,), "git_commit": (str,),
    "command": (str,), "final_losses": (dict,), "val_metrics": (dict,),
    "weights_sha256": (str,), "extra": (dict,),
}


def git_commit() -> str:
    """The git commit of the lt3d source tree, or ``unknown`` (an installed package).

    ``-dirty`` is appended when tracked files have uncommitted changes.
    """
    root = Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    commit = out.stdout.strip()
    if out.returncode != 0 or not commit:
        return "unknown"
    try:
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                 "--untracked-files=no"], capture_output=True, text=True,
                                timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return commit
    return f"{commit}-dirty" if status.stdout.strip() else commit


def sha256_file(path: Path) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def weights_path(folder: Path) -> Path:
    """The weights file of a checkpoint folder."""
    return Path(folder) / WEIGHTS_FILE


def weights_digest(folder: Path) -> str:
    """SHA-256 of a checkpoint folder's weights file (checked to be safetensors first).

    Raises:
        InputError: the file is missing, a pickle, or not a complete safetensors file.
    """
    path = weights_path(folder)
    check_safetensors_file(path)
    return sha256_file(path)


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def safetensors_bytes(tensors: Mapping[str, torch.Tensor],
                      metadata: Mapping[str, str] | None = None) -> bytes:
    """The safetensors encoding of ``tensors`` (contiguous CPU copies).

    The bytes are deterministic without ``metadata`` (safetensors writes a metadata map in no
    fixed order).
    """
    from safetensors.torch import save

    plain = {k: v.detach().to("cpu").contiguous().clone() for k, v in sorted(tensors.items())}
    return bytes(save(plain, metadata=dict(metadata) if metadata else None))


def write_safetensors(path: Path, tensors: Mapping[str, torch.Tensor],
                      metadata: Mapping[str, str] | None = None) -> None:
    """Write ``tensors`` to ``path`` as safetensors (staged, then renamed)."""
    _atomic_write(Path(path), safetensors_bytes(tensors, metadata))


def check_safetensors_file(path: Path) -> dict[str, Any]:
    """Check that ``path`` is a complete safetensors file; return its parsed header.

    Raises:
        InputError: the file is missing; it is a pickle or a ``torch.save`` zip (refused, never
            unpickled); its header is not safetensors JSON; or it is shorter or longer than its
            header says (truncated).
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(8)
            if head.startswith(_ZIP_MAGIC) or head.startswith(_PICKLE_MAGIC):
                raise InputError(
                    "expected a safetensors file, got a pickle (torch.save) file; lt3d never "
                    "unpickles weights: convert it to safetensors", file=str(path),
                    field="weights")
            if len(head) < 8:
                raise InputError(f"expected a safetensors file, got {size} bytes (truncated)",
                                 file=str(path), field="weights")
            (n,) = struct.unpack("<Q", head)
            if n > min(_MAX_HEADER, size - 8):
                raise InputError(f"safetensors header of {n} bytes in a file of {size} bytes "
                                 "(truncated or not safetensors)", file=str(path),
                                 field="weights")
            raw = f.read(n)
    except FileNotFoundError:
        raise InputError("missing weights file (expected safetensors)", file=str(path),
                         field="weights") from None
    except OSError as exc:
        raise InputError(f"cannot read the weights: {exc.strerror or exc}", file=str(path),
                         field="weights") from None
    try:
        header = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise InputError("expected a safetensors JSON header (not safetensors)",
                         file=str(path), field="weights") from None
    if not isinstance(header, dict):
        raise InputError("expected a safetensors JSON header object", file=str(path),
                         field="weights")
    end = 0
    for name, info in header.items():
        if name == "__metadata__":
            continue
        offsets = info.get("data_offsets") if isinstance(info, dict) else None
        if not (isinstance(offsets, list) and len(offsets) == 2):
            raise InputError("expected data_offsets in the safetensors header", file=str(path),
                             record=name, field="weights")
        end = max(end, int(offsets[1]))
    if 8 + n + end != size:
        raise InputError(f"expected {8 + n + end} bytes as the safetensors header says, got "
                         f"{size} (truncated or corrupt)", file=str(path), field="weights")
    return header


def read_safetensors(path: Path) -> dict[str, torch.Tensor]:
    """The tensors of a safetensors file, after :func:`check_safetensors_file`.

    Raises:
        InputError: see :func:`check_safetensors_file`; or safetensors rejects the file.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load

    check_safetensors_file(path)
    try:
        return dict(load(Path(path).read_bytes()))
    except (SafetensorError, ValueError) as exc:
        raise InputError(f"not a valid safetensors file: {exc}", file=str(path),
                         field="weights") from None


def save_checkpoint(folder: Path, tensors: Mapping[str, torch.Tensor], card: Card) -> Card:
    """Write ``model.safetensors`` and ``card.json`` into ``folder``; return the final card.

    The weights are written first, then the card with their digest (each staged, then renamed).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    # no safetensors metadata: its key order is not stable across runs (the card says it all)
    data = safetensors_bytes(tensors)
    _atomic_write(folder / WEIGHTS_FILE, data)
    final = Card(**{**asdict(card), "weights_sha256": hashlib.sha256(data).hexdigest()})
    _atomic_write(folder / CARD_FILE, final.to_json().encode())
    return final


def read_card(folder: Path) -> Card:
    """The card of a checkpoint folder, checked for format and field types.

    Raises:
        InputError: missing or not JSON, another format, a missing or mistyped field.
    """
    path = Path(folder) / CARD_FILE
    try:
        body = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("missing checkpoint card", file=str(path)) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"expected a JSON card: {exc}", file=str(path)) from None
    if not isinstance(body, dict) or body.get("format") != CARD_FORMAT:
        got = body.get("format") if isinstance(body, dict) else type(body).__name__
        raise InputError(f"expected format {CARD_FORMAT!r}, got {got!r}", file=str(path),
                         field="format")
    if body.get("format_version") != CARD_VERSION:
        raise InputError(f"expected format_version {CARD_VERSION}, got "
                         f"{body.get('format_version')!r}", file=str(path),
                         field="format_version")
    for key, types in _CARD_TYPES.items():
        if key not in body:
            raise InputError("missing field", file=str(path), field=key)
        if not isinstance(body[key], types) or (isinstance(body[key], bool) and int in types):
            raise InputError(f"expected {' or '.join(t.__name__ for t in types)}, got "
                             f"{body[key]!r:.60}", file=str(path), field=key)
    return Card(**{k: body[k] for k in _CARD_TYPES})


def load_checkpoint(folder: Path, *, model: str, taxonomy: str, classes: list[str],
                    config: Mapping[str, Any] | None = None
                    ) -> tuple[dict[str, torch.Tensor], Card]:
    """Validate a checkpoint folder and read its tensors.

    Args:
        folder: the checkpoint folder.
        model: the architecture the caller builds (the card's ``model`` must equal it).
        taxonomy: the taxonomy the caller reports in (the card's must equal it) ...
        classes: ... with these classes in this order.
        config: the config the caller expects (plain data); None accepts the card's (the
            caller then parses it into its config class, which validates it).

    Raises:
        InputError: see :func:`read_card` and :func:`read_safetensors`; the card names another
            architecture, taxonomy, class list or config, or its digest is not the weights'.
    """
    card = read_card(folder)
    path = Path(folder) / CARD_FILE
    if card.model != model:
        raise InputError(f"expected model {model!r}, got {card.model!r}", file=str(path),
                         field="model")
    if card.taxonomy != taxonomy:
        raise InputError(f"expected taxonomy {taxonomy!r}, got {card.taxonomy!r}",
                         file=str(path), field="taxonomy")
    if list(card.classes) != list(classes):
        diff = sorted(set(card.classes) ^ set(classes)) or ["(order)"]
        raise InputError(f"expected the {len(classes)} classes of {taxonomy} in order, got "
                         f"{len(card.classes)} (differ: {', '.join(diff[:5])})",
                         file=str(path), field="classes")
    if config is not None and dict(card.config) != dict(config):
        keys = sorted({*card.config, *config})
        bad = [k for k in keys if card.config.get(k) != config.get(k)]
        raise InputError(f"the card's config does not match the model config (differ: "
                         f"{', '.join(bad)})", file=str(path), field=f"config.{bad[0]}")
    wpath = weights_path(folder)
    tensors = read_safetensors(wpath)
    digest = sha256_file(wpath)
    if digest != card.weights_sha256:
        raise InputError(f"expected weights with SHA-256 {card.weights_sha256[:16]}..., got "
                         f"{digest[:16]}... (weights and card do not belong together)",
                         file=str(wpath), field="weights_sha256")
    return tensors, card


def load_into(module: torch.nn.Module, tensors: Mapping[str, torch.Tensor], *, file: str
              ) -> None:
    """Copy ``tensors`` into ``module`` after checking names, shapes and dtypes exactly.

    Raises:
        InputError: a missing, unexpected or mis-shaped tensor (named).
    """
    own = module.state_dict()
    missing = sorted(set(own) - set(tensors))
    extra = sorted(set(tensors) - set(own))
    if missing:
        raise InputError(f"missing tensor ({len(missing)} missing)", file=file,
                         record=missing[0], field="weights")
    if extra:
        raise InputError(f"unexpected tensor ({len(extra)} not in the model)", file=file,
                         record=extra[0], field="weights")
    for name, t in own.items():
        got = tensors[name]
        if tuple(got.shape) != tuple(t.shape) or got.dtype != t.dtype:
            raise InputError(f"expected {t.dtype} {tuple(t.shape)}, got {got.dtype} "
                             f"{tuple(got.shape)}", file=file, record=name, field="weights")
    module.load_state_dict(dict(tensors), strict=True)


__all__ = ["CARD_FILE", "WEIGHTS_FILE", "Card", "check_safetensors_file", "git_commit",
           "load_checkpoint", "load_into", "read_card", "read_safetensors", "save_checkpoint",
           "sha256_file", "weights_digest", "weights_path", "write_safetensors"]
