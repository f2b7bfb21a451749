"""Evaluation: the official nuScenes metrics and the LT3D protocol (hierarchical mAP_H)."""
