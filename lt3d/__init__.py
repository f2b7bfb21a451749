"""lt3d: Long-Tailed 3D Detection benchmarking and Multi-Modal Late Fusion."""

__version__ = "0.1.0"
