#!/usr/bin/env bash
# Create (idempotently) the nuScenes-devkit reference environment used by the benchmarks.
#
#   bash bench/refenv.sh            # create bench/.venv-devkit if missing / incomplete
#   FORCE=1 bash bench/refenv.sh    # recreate it from scratch
#
# The devkit pins numpy<2 (and pulls opencv-python, matplotlib, shapely, ...), so it lives
# in its own virtual environment, separate from the project's .venv (numpy 2).
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
VENV="${DEVKIT_VENV:-$HERE/.venv-devkit}"
DEVKIT_VERSION="${DEVKIT_VERSION:-1.2.0}"
PYTHON="${PYTHON:-python3.11}"
if ! command -v "$PYTHON" >/dev/null 2>&1; then
    PYTHON=python3
fi

if [[ "${FORCE:-0}" == "1" && -d "$VENV" ]]; then
    echo "refenv: FORCE=1, removing $VENV"
    rm -rf "$VENV"
fi

have_devkit() {
    [[ -x "$VENV/bin/python" ]] || return 1
    "$VENV/bin/python" - "$DEVKIT_VERSION" <<'EOF' >/dev/null 2>&1
import sys
from importlib.metadata import version

assert version("nuscenes-devkit") == sys.argv[1]
from nuscenes.nuscenes import NuScenes  # noqa: F401
EOF
}

if have_devkit; then
    echo "refenv: $VENV already has nuscenes-devkit==$DEVKIT_VERSION (nothing to do)"
else
    if [[ ! -x "$VENV/bin/python" ]]; then
        echo "refenv: creating virtual environment $VENV with $($PYTHON --version 2>&1)"
        "$PYTHON" -m venv "$VENV"
    else
        echo "refenv: $VENV exists but lacks a working nuscenes-devkit==$DEVKIT_VERSION"
    fi
    echo "refenv: upgrading pip"
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    echo "refenv: installing nuscenes-devkit==$DEVKIT_VERSION (pulls numpy<2, opencv, ...)"
    "$VENV/bin/python" -m pip install --quiet "nuscenes-devkit==$DEVKIT_VERSION"
    if ! have_devkit; then
        echo "refenv: ERROR: nuscenes-devkit does not import in $VENV" >&2
        exit 1
    fi
    echo "refenv: installed"
fi

"$VENV/bin/python" - <<'EOF'
from importlib.metadata import version

import numpy

print(f"refenv: nuscenes-devkit {version('nuscenes-devkit')}, numpy {numpy.__version__}")
EOF
echo "refenv: python is $VENV/bin/python"
