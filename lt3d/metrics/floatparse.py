"""Moved: the number parser is :mod:`lt3d.io.jsonparse.floatparse` (the I/O layer).

This old import path is the same module object (not a copy), kept for code and tests that still
import ``lt3d.metrics.floatparse``.
"""

import sys

from lt3d.io.jsonparse import floatparse as _floatparse

sys.modules[__name__] = _floatparse
