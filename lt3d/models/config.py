"""Model configs as data: TOML files loaded into frozen dataclasses, validated field by field.

A model module declares its config as a (nested) frozen dataclass whose fields are ``int``,
``float``, ``bool``, ``str``, ``tuple[int, ...]`` / ``tuple[float, ...]`` / ``tuple[str, ...]``
or another such dataclass (a TOML table). Bounds and choices go in the field's metadata::

    lr: float = field(default=1e-3, metadata={"gt": 0.0})
    head: str = field(default="grouping-free", metadata={"choices": ("grouped", "grouping-free")})
    pc_range: tuple[float, ...] = field(default=(...), metadata={"len": 6})

:func:`load_config` reads a TOML file (or a shipped config by name) into such a dataclass:
unknown keys, missing keys without a default, wrong types and out-of-range values are an
:class:`~lt3d.errors.InputError` naming the file and the dotted field (``train.lr``).
:func:`config_dict` gives back plain JSON-able data (for the checkpoint card and the cache key)
and :func:`config_digest` its SHA-256. This module imports no torch.

The shared training block :class:`TrainConfig` (AdamW + one-cycle, epochs, batch size,
validation and checkpoint periods) is used by every trainable model.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import operator
import tomllib
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

from lt3d.errors import InputError

T = TypeVar("T")


@dataclass(frozen=True)
class TrainConfig:
    """The optimisation block of a model config (``[train]``): AdamW + one-cycle.

    Attributes:
        epochs: passes over the training split.
        batch_size: samples per optimiser step.
        lr: the one-cycle peak learning rate.
        weight_decay: AdamW decoupled weight decay.
        betas: AdamW betas.
        pct_start: fraction of the steps spent rising to ``lr``.
        div_factor: initial lr = ``lr / div_factor``.
        final_div_factor: final lr = initial lr / ``final_div_factor``.
        grad_clip_norm: clip the gradients' global norm to this (0: no clipping).
        val_every: validate every this many epochs (0: only after the last one).
        checkpoint_every: write the resumable checkpoint every this many epochs.
    """

    epochs: int = field(default=20, metadata={"ge": 1})
    batch_size: int = field(default=4, metadata={"ge": 1})
    lr: float = field(default=2e-3, metadata={"gt": 0.0})
    weight_decay: float = field(default=0.01, metadata={"ge": 0.0})
    betas: tuple[float, ...] = field(default=(0.9, 0.99), metadata={"len": 2, "gt": 0.0,
                                                                   "lt": 1.0})
    pct_start: float = field(default=0.4, metadata={"gt": 0.0, "lt": 1.0})
    div_factor: float = field(default=10.0, metadata={"gt": 0.0})
    final_div_factor: float = field(default=100.0, metadata={"gt": 0.0})
    grad_clip_norm: float = field(default=10.0, metadata={"ge": 0.0})
    val_every: int = field(default=0, metadata={"ge": 0})
    checkpoint_every: int = field(default=1, metadata={"ge": 1})


def _fail(file: str, path: str, expected: str, got: Any) -> InputError:
    return InputError(f"expected {expected}, got {got!r:.80}", file=file, field=path)


def _check_bounds(value: float, meta: typing.Mapping[str, Any], file: str, path: str) -> None:
    checks: tuple[tuple[str, Callable[[Any, Any], bool], str], ...] = (
        ("gt", operator.gt, ">"), ("ge", operator.ge, ">="), ("lt", operator.lt, "<"),
        ("le", operator.le, "<="))
    for key, ok, text in checks:
        if key in meta and not ok(value, meta[key]):
            raise _fail(file, path, f"a number {text} {meta[key]}", value)


def _scalar(value: Any, tp: Any, meta: typing.Mapping[str, Any], file: str, path: str) -> Any:
    if tp is bool:
        if not isinstance(value, bool):
            raise _fail(file, path, "true or false", value)
        return value
    if tp is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise _fail(file, path, "an integer", value)
        _check_bounds(value, meta, file, path)
        return value
    if tp is float:
        if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(
            value
        ):
            raise _fail(file, path, "a finite number", value)
        _check_bounds(float(value), meta, file, path)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise _fail(file, path, "a string", value)
        choices = meta.get("choices")
        if choices is not None and value not in choices:
            raise _fail(file, path, f"one of {list(choices)}", value)
        return value
    raise TypeError(f"unsupported config field type {tp!r} at {path}")  # a programming error


def _value(value: Any, tp: Any, meta: typing.Mapping[str, Any], file: str, path: str) -> Any:
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise _fail(file, path, "a table", value)
        return _build(typing.cast(type[Any], tp), value, file, f"{path}.")
    if typing.get_origin(tp) is tuple:
        (item,) = {a for a in typing.get_args(tp) if a is not Ellipsis}
        if not isinstance(value, list | tuple):
            raise _fail(file, path, "a list", value)
        n = meta.get("len")
        if n is not None and len(value) != n:
            raise _fail(file, path, f"a list of {n} values", value)
        if meta.get("nonempty") and not value:
            raise _fail(file, path, "a non-empty list", value)
        if typing.get_origin(item) is tuple:
            out = tuple(_value(v, item, {}, file, f"{path}[{i}]") for i, v in enumerate(value))
        else:
            out = tuple(_scalar(v, item, meta, file, f"{path}[{i}]")
                        for i, v in enumerate(value))
        if meta.get("unique") and len(set(out)) != len(out):
            raise _fail(file, path, "a list without repeats", value)
        return out
    return _scalar(value, tp, meta, file, path)


def _build(cls: type[T], data: typing.Mapping[str, Any], file: str, prefix: str) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(typing.cast(Any, cls))}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise InputError(f"unknown key; expected one of {sorted(fields)}", file=file,
                         field=f"{prefix}{unknown[0]}")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        path = f"{prefix}{name}"
        if name in data:
            kwargs[name] = _value(data[name], hints[name], f.metadata, file, path)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise InputError("missing key (no default)", file=file, field=path)
    return cls(**kwargs)


def config_from_dict(cls: type[T], data: typing.Mapping[str, Any], *, file: str = "<config>"
                     ) -> T:
    """Build and validate config ``cls`` from plain data (a parsed TOML or a card's JSON).

    Raises:
        InputError: an unknown or missing key, a wrong type, a value out of range; it names
            ``file`` and the dotted field.
    """
    return _build(cls, data, file, "")


def shipped_config_path(name: str) -> Path:
    """The path of a config shipped in ``lt3d/models/data/`` (``centerpoint-lt3d``)."""
    return Path(str(resources.files("lt3d.models").joinpath("data", f"{name}.toml")))


def load_config(source: str | Path, cls: type[T]) -> T:
    """Load a TOML config file, or a shipped config by name, into ``cls``.

    Args:
        source: a ``.toml`` path, or the name of a shipped config (``centerpoint-lt3d``).
        cls: the config dataclass.

    Raises:
        InputError: the file is missing or not TOML, or a field is invalid (named).
    """
    path = Path(source)
    if path.suffix != ".toml" and not path.exists():
        path = shipped_config_path(str(source))
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("no such config file (a .toml path or a shipped config name)",
                         file=str(source)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the config: {exc}", file=str(path)) from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"expected TOML: {exc}", file=str(path)) from None
    return config_from_dict(cls, data, file=str(path))


def config_dict(cfg: Any) -> dict[str, Any]:
    """A config dataclass as plain JSON-able data (tuples as lists)."""
    def plain(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [plain(x) for x in v]
        return v

    return typing.cast(dict[str, Any], plain(dataclasses.asdict(cfg)))


def config_digest(cfg: Any) -> str:
    """SHA-256 of the config's canonical JSON (sorted keys, no spaces)."""
    text = json.dumps(config_dict(cfg), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


__all__ = ["TrainConfig", "config_dict", "config_digest", "config_from_dict", "load_config",
           "shipped_config_path"]
