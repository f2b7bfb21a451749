"""``python -m lt3d`` and the ``lt3d`` command: the CLI.

The command module is imported here, inside the guard, so that a Ctrl-C while it loads (its
imports take a moment) exits quietly with the shell's status 130 instead of a traceback; once
a command runs, its own handling applies (``lt3d benchmark`` stops its run in order).

Once a command that loaded the compiled kernels is done, the process exits without the
interpreter's teardown of every module (numba's and LLVM's objects alone take about 0.2 s to
tear down): the ``atexit`` handlers run, the standard streams are flushed, and the process ends
with the command's status (:func:`_exit_after_command`). Where something may still need the
teardown (a non-daemon thread alive, a profiler or tracer installed) it exits normally.
"""

from __future__ import annotations

import sys


def main() -> None:
    """Run the CLI."""
    try:
        from lt3d.cli import app

        app(prog_name="lt3d")
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        sys.exit(130)
    except SystemExit as exc:
        if _teardown_is_useless():
            _exit_after_command(exc.code)
        raise


def _teardown_is_useless() -> bool:
    """Whether skipping the interpreter's teardown loses nothing and saves time."""
    import threading

    if "numba" not in sys.modules:  # a light command: its teardown is quick
        return False
    if sys.gettrace() is not None or sys.getprofile() is not None:  # coverage, cProfile
        return False
    main_thread = threading.main_thread()
    return all(t is main_thread or t.daemon for t in threading.enumerate())


def _exit_after_command(code: object) -> None:
    """End the process now with ``code`` (as ``sys.exit`` would), after the ``atexit`` handlers."""
    import atexit
    import os

    if code is None:
        status = 0
    elif isinstance(code, int):
        status = code
    else:  # sys.exit("message"): Python prints it and exits with 1
        sys.stderr.write(f"{code}\n")
        status = 1
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: as the interpreter would
            status = status or 120
    os._exit(status)


if __name__ == "__main__":
    main()
