"""``python -m lt3d`` and the ``lt3d`` command: the CLI.

The command module is imported here, inside the guard, so that a Ctrl-C while it loads (its
imports take a moment) exits quietly with the shell's status 130 instead of a traceback; once
a command runs, its own handling applies (``lt3d benchmark`` stops its run in order).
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


if __name__ == "__main__":
    main()
