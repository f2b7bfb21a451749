"""A synthetic world written in the nuScenes v1.0 format (``lt3d synth``).

:func:`generate` writes the 13 v1.0 JSON tables, LIDAR_TOP sweeps ray-cast from a 32-beam
spinning scan, six 1600x900 camera JPEGs per keyframe rendered with the real nuScenes camera rig,
and ``lt3d_synth.json`` (marked ``"simulated": true``). All 23 raw nuScenes categories appear,
with long-tailed frequencies, realistic sizes, motion and attributes; annotations carry
``num_lidar_pts`` counted from the written sweeps and visibility levels from camera occlusion.
"""

from lt3d.synth.generate import SUMMARY_FILE, generate

__all__ = ["SUMMARY_FILE", "generate"]
