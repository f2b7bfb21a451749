"""Ctrl-C of ``lt3d benchmark`` through Prefect: the temporary server is stopped, no retries.

The CLI starts its own temporary server here (the session's server is not handed to it), so
the check covers the shutdown order: the one line, exit 130, no ConnectError from a flow talking
to a dead server, no server process left; the next run resumes.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from ..lt3d.pipeline.test_interrupt import check_interrupt_resumes

# With the other flow tests: one worker runs every Prefect test.
pytestmark = pytest.mark.xdist_group("prefect")


def test_ctrl_c_under_prefect_stops_the_server_exits_130_and_resumes(tmp_path: Path) -> None:
    check_interrupt_resumes(tmp_path)
