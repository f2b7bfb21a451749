"""numba's ``njit`` for lt3d's kernels, and the one line that says when they are being compiled.

Every lt3d kernel module takes ``njit`` from here (``from lt3d.jit import njit``), so that
importing one installs, once per process, a listener on numba's ``numba:compile`` event. numba
broadcasts that event only when it really compiles a function: after its on-disk cache had no
usable entry for it (first run after install, a new cache folder, an edited module, new argument
types). A cache hit broadcasts nothing, so a warm start says nothing and costs nothing. The
first compilation of an lt3d kernel in a process logs one INFO line on the ``lt3d.jit`` logger,
before compiling::

    compiling numerical kernels (first run after install; cached in /home/me/.cache/lt3d/numba)

The CLI shows lt3d's INFO lines on stderr (``LT3D_LOG_LEVEL=WARNING`` hides it). Compilations of
other packages' numba functions are not announced. The cache folder is the one
:func:`lt3d.runtime.configure_numba_cache` chose.
"""

from __future__ import annotations

import logging
import os
import threading
from typing import Any

from numba import njit
from numba.core import event

__all__ = ["NOTICE", "njit"]

log = logging.getLogger(__name__)

#: The notice, with ``{cache}`` the cache folder.
NOTICE = "compiling numerical kernels (first run after install; cached in {cache})"


def _cache_folder() -> str:
    """The folder numba caches into: its ``CACHE_DIR`` (set by lt3d), else ``__pycache__``."""
    from numba.core import config

    folder = str(getattr(config, "CACHE_DIR", "") or os.environ.get("NUMBA_CACHE_DIR", ""))
    return folder or "__pycache__ beside the lt3d modules"


class _CompileNotice(event.Listener):
    """Logs :data:`NOTICE` at the first compilation of an lt3d function in this process."""

    def __init__(self) -> None:
        self.said = False
        self._lock = threading.Lock()

    def on_start(self, ev: Any) -> None:
        if self.said:
            return
        data = ev.data if isinstance(ev.data, dict) else {}
        func = getattr(data.get("dispatcher"), "py_func", None)
        if not str(getattr(func, "__module__", "")).startswith("lt3d."):
            return
        with self._lock:
            if self.said:
                return
            self.said = True
        log.info(NOTICE.format(cache=_cache_folder()))

    def on_end(self, ev: Any) -> None:
        pass


_NOTICE = _CompileNotice()
event.register("numba:compile", _NOTICE)  # type: ignore[no-untyped-call]
