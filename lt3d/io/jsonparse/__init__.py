"""Compiled JSON parsing for the I/O layer.

* :mod:`lt3d.io.jsonparse.floatparse`: correctly rounded JSON numbers (compiled, by address).
* :mod:`lt3d.io.jsonparse.fastjson`: the one-pass columnar parser of nuScenes submissions, the
  fast path of :mod:`lt3d.io.submission` (the reader evaluation and import share).
"""
