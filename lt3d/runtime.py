"""Process-wide settings, made in one place: logging levels and the Prefect environment.

:func:`prefect_environment` gives the variables that keep Prefect 3 offline and quiet (no
telemetry, no account, a temporary local server when none is configured, with a start-up
timeout long enough for a cold machine) and its home folder inside the store. The CLI applies them
at start-up and the test fixtures apply the same ones; values already set in the environment win,
so a user can point lt3d at a real server with ``PREFECT_API_URL``.

lt3d itself never imports Prefect: these are plain environment variables.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

from lt3d.errors import LT3DError

#: Loggers that are noisy at INFO and say nothing a user of lt3d needs.
QUIET_LOGGERS = ("distributed", "asyncio", "httpx", "httpcore", "numba", "matplotlib", "PIL",
                 "uvicorn", "docket", "alembic", "aiosqlite")


def prefect_environment(store_root: str | Path | None = None) -> dict[str, str]:
    """The Prefect variables lt3d runs with (before any value already in the environment)."""
    root = Path(store_root if store_root is not None else os.environ.get("LT3D_STORE", "data"))
    return {
        "DO_NOT_TRACK": "1",
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "PREFECT_HOME": str((root / "prefect").resolve()),
        "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "120",
        "PREFECT_LOGGING_LEVEL": os.environ.get("LT3D_PREFECT_LOG_LEVEL", "WARNING"),
        "PREFECT_LOGGING_EXTRA_LOGGERS": "lt3d",
        # lt3d logs outside a flow run too (the in-process runner, tests): not an error
        "PREFECT_LOGGING_TO_API_WHEN_MISSING_FLOW": "ignore",
        "PREFECT_SERVER_LOGGING_LEVEL": "WARNING",
        "PREFECT_UI_ENABLED": "false",
        "PREFECT_CLI_COLORS": "false",
        "PREFECT_RESULTS_PERSIST_BY_DEFAULT": "false",
        "PREFECT_TASKS_REFRESH_CACHE": "false",
        "DASK_LOGGING__DISTRIBUTED": "warning",
    }


def apply_environment(env: Mapping[str, str]) -> None:
    """Set each variable not already set."""
    for k, v in env.items():
        os.environ.setdefault(k, v)


def configure_prefect(store_root: str | Path | None = None) -> None:
    """Apply :func:`prefect_environment` (call before importing Prefect).

    Creates the Prefect home folder: the temporary server cannot start (and times out) when its
    database's parent folders do not exist.
    """
    apply_environment(prefect_environment(store_root))
    Path(os.environ["PREFECT_HOME"]).mkdir(parents=True, exist_ok=True)


def configure_logging(level: str | None = None) -> None:
    """Library loggers at ``level`` (``$LT3D_LOG_LEVEL``, else INFO); noisy third parties quiet."""
    logging.getLogger("lt3d").setLevel((level or os.environ.get("LT3D_LOG_LEVEL", "INFO")).upper())
    for name in QUIET_LOGGERS:
        logging.getLogger(name).setLevel(logging.WARNING)


def free_port() -> int:
    """A TCP port free on localhost now."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def local_prefect_server(home: str | Path, port: int | None = None,
                         timeout_s: float = 120.0) -> Iterator[str]:
    """Run ``prefect server start`` on localhost for the block; yield its API URL.

    For runs whose tasks execute in other processes (Dask workers), which must all talk to one
    server. The server's home (database) is ``home``; its output goes to ``home/server.log``.

    Raises:
        LT3DError: the server did not answer ``/api/health`` within ``timeout_s``.
    """
    import shutil
    import subprocess
    import sys
    import time
    import urllib.request

    port = port or free_port()
    url = f"http://127.0.0.1:{port}/api"
    home = Path(home)
    home.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, **prefect_environment(), "PREFECT_HOME": str(home.resolve())}
    env.pop("PREFECT_API_URL", None)
    exe = shutil.which("prefect", path=str(Path(sys.executable).parent)) or "prefect"
    with (home / "server.log").open("ab") as log_file:
        proc = subprocess.Popen([exe, "server", "start", "--host", "127.0.0.1", "--port",
                                 str(port)], env=env, stdout=log_file, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                with urllib.request.urlopen(f"{url}/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise LT3DError(f"the Prefect server did not start (see {home / 'server.log'})")
            time.sleep(0.5)
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
