"""``python -m lt3d``: the CLI."""

from lt3d.cli import app

app(prog_name="lt3d")
