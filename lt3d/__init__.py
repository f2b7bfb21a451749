"""lt3d: Long-Tailed 3D Detection benchmarking and Multi-Modal Late Fusion."""

from lt3d.runtime import configure_numba_cache as _configure_numba_cache

__version__ = "0.1.0"

# numba reads NUMBA_CACHE_DIR when it is imported: set it before any lt3d module imports numba.
_configure_numba_cache()
