"""Errors raised by lt3d. Each names the file, the record and the field it concerns."""

from __future__ import annotations


class LT3DError(Exception):
    """Base class of every error lt3d raises on purpose."""


class SchemaError(LT3DError):
    """A table does not match its declared schema."""


class InputError(LT3DError):
    """Bad user input: a malformed file, a missing table, a dangling reference, a bad value.

    Args:
        message: what is wrong, in the form "expected X, got Y".
        file: the file concerned, if any.
        record: the token (or index) of the offending record, if any.
        field: the offending field, if any.
    """

    def __init__(
        self,
        message: str,
        *,
        file: str | None = None,
        record: str | None = None,
        field: str | None = None,
    ) -> None:
        self.file = file
        self.record = record
        self.field = field
        self.reason = message
        where = []
        if file is not None:
            where.append(file)
        if record is not None:
            where.append(f"record {record}")
        if field is not None:
            where.append(f"field {field!r}")
        super().__init__(f"{': '.join(where)}: {message}" if where else message)


class UpstreamUnsupported(LT3DError):
    """An input that the reference cannot evaluate, asked for in a mode that reproduces it.

    Raised by ``--compat upstream`` evaluations (e.g. av2 0.3.4's ``evaluate_hierarchy``)
    where the reference itself would crash; the message names the record and says why, and
    that the default (fixed) evaluation accepts the input.
    """


class UnknownName(LT3DError, KeyError):
    """A name (class, taxonomy, dataset, ...) that lt3d does not know."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "unknown name"
