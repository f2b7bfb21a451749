"""Lazy re-exports for package faces (PEP 562): a name is imported from its module on first use.

A package whose ``__init__`` re-exports names of heavy submodules (compiled kernels, pyarrow)
declares where each lives and gets the module-level ``__getattr__`` and ``__dir__``::

    __getattr__, __dir__ = lazy_exports(__name__, {"SE3": "lt3d.geometry.se3"}, __all__)

so that importing the package, or a light submodule of it such as a ``cli`` module, loads none
of them. A name is stored on the package after its first lookup (later lookups are plain).
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any


def lazy_exports(package: str, homes: Mapping[str, str], names: Sequence[str]
                 ) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The ``__getattr__`` and ``__dir__`` of ``package``; ``homes``: name -> its module."""

    def __getattr__(name: str) -> Any:
        home = homes.get(name)
        if home is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(home), name)
        setattr(sys.modules[package], name, value)  # the next lookup is a plain attribute
        return value

    def __dir__() -> list[str]:
        return sorted({*vars(sys.modules[package]), *names})

    return __getattr__, __dir__
