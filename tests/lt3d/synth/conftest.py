"""Fixtures of the synthetic-world tests: a tiny world generated once per session."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from lt3d.synth import generate

TINY = {"scenes": 2, "samples_per_scene": 3, "seed": 0}


@dataclass
class World:
    root: Path
    version: str
    summary: dict[str, Any]
    tables: dict[str, list[dict[str, Any]]]

    def index(self, table: str) -> dict[str, dict[str, Any]]:
        return {r["token"]: r for r in self.tables[table]}


def load_world(root: Path, summary: dict[str, Any]) -> World:
    version = summary["version"]
    tables = {p.stem: json.loads(p.read_text()) for p in sorted((root / version).glob("*.json"))}
    return World(root, version, summary, tables)


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory: pytest.TempPathFactory) -> World:
    root = tmp_path_factory.mktemp("synth_tiny")
    summary = generate(root, **TINY)
    return load_world(root, summary)
