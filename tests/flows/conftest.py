"""Flow tests: one local Prefect server for the test session (shared by Dask workers too).

The environment comes from :func:`lt3d.runtime.prefect_environment`, the same the CLI uses.
A real ``prefect server start`` costs about what ``prefect_test_harness`` does and, unlike the
harness's in-process settings, can be shared with worker processes and ``lt3d serve``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from lt3d.runtime import configure_prefect, local_prefect_server


@pytest.fixture(scope="session")
def prefect_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The API URL of a local Prefect server, exported as PREFECT_API_URL for the session."""
    home = tmp_path_factory.mktemp("prefect")
    saved = {k: os.environ.get(k) for k in ("PREFECT_HOME", "PREFECT_API_URL")}
    os.environ["PREFECT_HOME"] = str(home / "client")
    configure_prefect(home)
    with local_prefect_server(Path(home) / "server") as url:
        os.environ["PREFECT_API_URL"] = url
        from prefect.settings import PREFECT_API_URL, temporary_settings

        with temporary_settings(updates={PREFECT_API_URL: url}):
            yield url
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
