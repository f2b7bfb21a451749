"""What kind of evaluation a ``metrics_summary.json`` is (standard library only)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def is_av2_summary(summary: Mapping[str, Any]) -> bool:
    """Whether a ``metrics_summary.json`` is an AV2 preset's (``categories`` and ``average``).

    The nuScenes-style presets' summaries have ``nd_score`` and ``mean_ap`` instead.
    """
    return "categories" in summary and "average" in summary and "nd_score" not in summary


def preset_info(summary: Mapping[str, Any]) -> dict[str, Any]:
    """The evaluated preset of a summary: ``{"name", "version", "config_hash"}``.

    A nuScenes-style summary holds that table under ``preset``; an AV2 one the name under
    ``preset`` and the version and hash beside it.
    """
    got = summary.get("preset")
    if isinstance(got, Mapping):
        return dict(got)
    if got is None:
        return {}
    return {"name": got, "version": summary.get("version"),
            "config_hash": summary.get("config_hash")}
