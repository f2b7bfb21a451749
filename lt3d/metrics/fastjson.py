"""Moved: the submission parser is :mod:`lt3d.io.jsonparse.fastjson` (the I/O layer).

This old import path is the same module object (not a copy), so that code and tests that still
import ``lt3d.metrics.fastjson`` (or patch its settings) see the parser itself.
"""

import sys

from lt3d.io.jsonparse import fastjson as _fastjson

sys.modules[__name__] = _fastjson
