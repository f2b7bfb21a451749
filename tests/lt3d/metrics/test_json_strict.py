"""``--json-strict``: NaN and infinities written as null, so strict JSON readers take the file."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from lt3d.cliutil import JsonStrictOpt, json_text, strict_json


def _strict_loads(text: str) -> object:
    def refuse(name: str) -> object:
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_non_finite_numbers_become_null() -> None:
    doc = {"ap": float("nan"), "n": 3, "curve": [0.5, float("inf"), -math.inf],
           "nested": {"x": (np.float64("nan"), 0.25, 7)}, "s": "NaN"}
    with pytest.raises(ValueError, match="not strict JSON"):
        _strict_loads(json_text(doc))  # the default: Python's NaN literals
    doc["nested"] = {"x": (np.float64("nan"), np.float32(0.25), np.int64(7))}  # numpy scalars
    back = _strict_loads(json_text(doc, strict=True, sort_keys=True))
    assert back == {"ap": None, "n": 3, "curve": [0.5, None, None],
                    "nested": {"x": [None, 0.25, 7]}, "s": "NaN"}
    assert json_text({"a": 1.5}, strict=True, indent=2) == json.dumps({"a": 1.5}, indent=2)
    assert strict_json((np.float32("inf"), [math.nan], {"k": "v"})) == [None, [None], {"k": "v"}]


def test_the_option_is_a_flag() -> None:
    app = typer.Typer()

    @app.command()
    def show(json_strict: JsonStrictOpt = False) -> None:
        typer.echo(json_text({"v": float("nan")}, strict=json_strict))

    runner = CliRunner()
    assert runner.invoke(app, []).stdout.strip() == '{"v": NaN}'
    assert runner.invoke(app, ["--json-strict"]).stdout.strip() == '{"v": null}'
