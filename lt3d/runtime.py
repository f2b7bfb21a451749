"""Process-wide settings, made in one place: logging levels, numba's cache, Prefect's environment.

:func:`configure_numba_cache` points numba's on-disk cache of the ``@njit(cache=True)`` kernels
at a user cache folder (:func:`numba_cache_dir`) instead of ``__pycache__`` next to the package,
which a read-only install cannot write. numba reads ``NUMBA_CACHE_DIR`` when it is imported, so
``import lt3d`` (``lt3d/__init__.py``) applies it before any lt3d module imports numba; a
``NUMBA_CACHE_DIR`` already set wins.

:func:`prefect_environment` gives the variables that keep Prefect 3 offline and quiet (no
telemetry, no account, a temporary local server when none is configured, with a start-up
timeout long enough for a cold machine) and its home folder inside the store. The CLI applies them
at start-up and the test fixtures apply the same ones; values already set in the environment win,
so a user can point lt3d at a real server with ``PREFECT_API_URL``.

lt3d itself never imports Prefect: these are plain environment variables.

:func:`local_prefect_server` runs a temporary ``prefect server start`` in its own session, so a
Ctrl-C at the terminal reaches lt3d only, and :class:`Interruptible` runs a long command in a
worker thread so that SIGINT / SIGTERM stop it at once and in order: one line, the run recorded,
the server stopped, exit 130 / 143 (a second signal exits at once).
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from lt3d.errors import LT3DError

T = TypeVar("T")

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


def numba_cache_dir(env: Mapping[str, str] | None = None) -> Path:
    """Where numba caches lt3d's compiled kernels.

    ``$LT3D_CACHE_DIR/numba``, else ``$XDG_CACHE_HOME/lt3d/numba``, else
    ``~/.cache/lt3d/numba`` (an empty variable counts as unset, as the XDG spec says).
    """
    env = os.environ if env is None else env
    if env.get("LT3D_CACHE_DIR"):
        return Path(env["LT3D_CACHE_DIR"]).expanduser() / "numba"
    if env.get("XDG_CACHE_HOME"):
        return Path(env["XDG_CACHE_HOME"]).expanduser() / "lt3d" / "numba"
    return Path.home() / ".cache" / "lt3d" / "numba"


def configure_numba_cache() -> None:
    """Set ``NUMBA_CACHE_DIR`` to :func:`numba_cache_dir` unless it is already set.

    Called by ``import lt3d``, before numba is imported. Should numba already be imported (and
    with no cache folder of its own), its config is set too: a kernel module imported after
    this caches there. The folder is created by numba on the first compilation; where it cannot
    be, numba falls back to its own locations.
    """
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    try:
        path = str(numba_cache_dir())
    except RuntimeError:  # no home folder to expand "~" in: leave numba's default
        return
    os.environ["NUMBA_CACHE_DIR"] = path
    import sys

    config = sys.modules.get("numba.core.config")
    if config is not None and not getattr(config, "CACHE_DIR", ""):
        setattr(config, "CACHE_DIR", path)  # noqa: B010 - a module's attribute, set at runtime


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


#: The servers :func:`local_prefect_server` started and has not stopped yet; once
#: :func:`stop_servers` ran for an interrupt, no new one starts (the process is exiting).
_servers: list[subprocess.Popen[bytes]] = []
_servers_lock = threading.RLock()
_servers_closed = False


def _signal_session(proc: subprocess.Popen[bytes], sig: int) -> None:
    """Send ``sig`` to every process of ``proc``'s session (it leads its own group)."""
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _stop(proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    """SIGTERM to the server's group; SIGKILL after ``timeout_s``; reaped either way."""
    if proc.poll() is None:
        _signal_session(proc, signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _signal_session(proc, signal.SIGKILL)
            proc.wait()


def stop_servers(timeout_s: float = 2.0, *, final: bool = True) -> None:
    """Stop every server :func:`local_prefect_server` started (the interrupt path).

    ``final``: the process is exiting, so no server starts after this (a start-up in another
    thread raises instead of leaving an orphan).
    """
    global _servers_closed
    locked = _servers_lock.acquire(timeout=1.0)
    try:
        _servers_closed = _servers_closed or final
        procs = list(_servers)
    finally:
        if locked:
            _servers_lock.release()
    for proc in procs:
        if proc.poll() is None:
            _signal_session(proc, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for proc in procs:
        _stop(proc, max(0.05, deadline - time.monotonic()))


@contextmanager
def local_prefect_server(home: str | Path, port: int | None = None,
                         timeout_s: float = 120.0) -> Iterator[str]:
    """Run ``prefect server start`` on localhost for the block; yield its API URL.

    The temporary server of ``lt3d benchmark`` (one for all processes of a run, Dask workers
    included) and of the flow tests. It runs in its own session, so a terminal's Ctrl-C reaches
    lt3d only, which stops it after the flow (:class:`Interruptible`). The server's home
    (database) is ``home``; its output goes to ``home/server.log``.

    Raises:
        LT3DError: the server did not answer ``/api/health`` within ``timeout_s``.
    """
    import shutil
    import sys
    import urllib.request

    from lt3d.io.locks import key_lock

    home = Path(home)
    home.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, **prefect_environment(), "PREFECT_HOME": str(home.resolve())}
    env.pop("PREFECT_API_URL", None)
    exe = shutil.which("prefect", path=str(Path(sys.executable).parent)) or "prefect"
    # One server starts at a time on one home: concurrent runs on a store share its database,
    # whose migrations at start-up must not race ("duplicate column name"), and its port.
    with key_lock(home, "prefect", "server-start", timeout_s=4 * timeout_s):
        port = port or free_port()
        url = f"http://127.0.0.1:{port}/api"
        # Its own session: a Ctrl-C at the terminal goes to lt3d's process group only, and
        # lt3d stops the server after the flow (a server killed first leaves the flow retrying
        # its API).
        with _servers_lock, (home / "server.log").open("ab") as log_file:
            if _servers_closed:
                raise LT3DError("interrupted: not starting a Prefect server")
            proc = subprocess.Popen([exe, "server", "start", "--host", "127.0.0.1", "--port",
                                     str(port)], env=env, stdin=subprocess.DEVNULL,
                                    stdout=log_file, stderr=subprocess.STDOUT,
                                    start_new_session=True)
            _servers.append(proc)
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
                    raise LT3DError(
                        f"the Prefect server did not start (see {home / 'server.log'})")
                time.sleep(0.5)
        except BaseException:
            _forget(proc)
            raise
    try:
        yield url
    finally:
        _forget(proc)


def _forget(proc: subprocess.Popen[bytes]) -> None:
    """Stop a server this process started and drop it from the list."""
    _stop(proc, 20.0)
    with _servers_lock:
        if proc in _servers:
            _servers.remove(proc)


def exit_status(sig: int) -> int:
    """The shell's exit status of a command stopped by ``sig``: 130 for SIGINT, 143 SIGTERM."""
    return 128 + int(sig)


class Interruptible:
    """Run a long command so that SIGINT / SIGTERM stop it at once, in order, quietly.

    :meth:`run` runs the command's body in a worker thread while the main thread waits with
    handlers for both signals. On the first signal the handler (main thread): runs the
    :attr:`displays` stops (a live progress bar gives the terminal back), writes the one line
    ``message(signal name)`` to stderr, silences everything else (stdout, stderr and logging:
    the worker goes on for a moment and its clients fail once the server is gone), runs the
    :attr:`records` in a helper thread (what is written in ``grace_s`` is kept, the rest is
    skipped), stops the servers :func:`local_prefect_server` started, and exits with
    :func:`exit_status` without unwinding the worker (``os._exit``: what a stage left half-done
    is what SIGKILL leaves, which the next run resumes). A second signal exits at once.

    Outside the main thread (signal handlers cannot be installed) the body just runs.
    """

    def __init__(self, message: Callable[[str], str], grace_s: float = 3.0) -> None:
        self.message = message
        self.grace_s = grace_s
        self.displays: list[Callable[[], None]] = []
        self.records: list[Callable[[str], None]] = []
        self._signalled = False
        self._finished = False

    def run(self, body: Callable[[], T]) -> T:
        """``body()`` in a worker thread; its value, or its exception re-raised here."""
        if threading.current_thread() is not threading.main_thread():
            return body()
        box: dict[str, Any] = {}

        def target() -> None:
            try:
                box["value"] = body()
            except BaseException as exc:  # handed to the main thread
                box["error"] = exc
            finally:
                self._finished = True

        previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        for s in previous:
            signal.signal(s, self._handle)
        try:
            worker = threading.Thread(target=target, name="lt3d-command", daemon=True)
            worker.start()
            while worker.is_alive():
                worker.join(0.25)
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
        if "error" in box:
            raise box["error"]
        return box["value"]  # type: ignore[no-any-return]

    def _handle(self, signum: int, frame: Any) -> None:
        if self._signalled:
            _exit_now(signum, frame)
        self._signalled = True
        for s in (signal.SIGINT, signal.SIGTERM):  # a second signal: out at once
            signal.signal(s, _exit_now)
        deadline = time.monotonic() + self.grace_s
        name = signal.Signals(signum).name
        for stop in self.displays:
            try:
                stop()
            except Exception:  # the line and the exit matter more than the display
                pass
        try:
            os.write(2, (self.message(name) + "\n").encode())
        except OSError:
            pass
        _silence()
        if not self._finished:  # a body that just ended has recorded its run itself
            helper = threading.Thread(target=self._record, args=(name,), daemon=True)
            helper.start()
        else:
            helper = None
        stop_servers(min(1.5, max(0.2, deadline - time.monotonic() - 0.5)))
        if helper is not None:
            helper.join(max(0.0, deadline - time.monotonic()))
        os._exit(exit_status(signum))

    def _record(self, name: str) -> None:
        for record in self.records:
            try:
                record(name)
            except Exception:  # skipped: the exit must not wait or fail on bookkeeping
                pass


def _exit_now(signum: int, frame: Any) -> None:
    """A second signal: SIGKILL the servers (no waiting) and exit."""
    for proc in list(_servers):
        _signal_session(proc, signal.SIGKILL)
    os._exit(exit_status(signum))


def _silence() -> None:
    """Send stdout, stderr and every logger to nowhere (for the last moments of a process)."""
    logging.disable(logging.CRITICAL)
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
    except OSError:
        pass
