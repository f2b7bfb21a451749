"""Scenes written apart (other processes, any order) give the same world, byte for byte."""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from lt3d.synth.generate import SceneJob, generate


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_scene_map_on_processes_and_reversed_order(tmp_path: Path) -> None:
    generate(tmp_path / "seq", scenes=3, samples_per_scene=2, seed=5)

    with ProcessPoolExecutor(2) as pool:
        def on_pool(fn: Callable[[SceneJob], dict[str, Any]], jobs: list[SceneJob]
                    ) -> Iterable[dict[str, Any]]:
            return pool.map(fn, jobs)

        generate(tmp_path / "par", scenes=3, samples_per_scene=2, seed=5, scene_map=on_pool)

    def reversed_order(fn: Callable[[SceneJob], dict[str, Any]], jobs: list[SceneJob]
                       ) -> Iterable[dict[str, Any]]:
        done = {j.index: fn(j) for j in reversed(jobs)}  # computed last-first
        return [done[j.index] for j in jobs]

    generate(tmp_path / "rev", scenes=3, samples_per_scene=2, seed=5, scene_map=reversed_order)
    seq = _digest(tmp_path / "seq")
    assert len(seq) > 30
    assert _digest(tmp_path / "par") == seq
    assert _digest(tmp_path / "rev") == seq
