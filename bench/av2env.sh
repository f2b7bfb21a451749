#!/usr/bin/env bash
# Create (idempotently) an Argoverse 2 (av2) reference environment for parity scripts and
# golden-file generators.
#
#   bash bench/av2env.sh 0.3.6            # create bench/.venv-av2-0.3.6 if missing / incomplete
#   bash bench/av2env.sh 0.3.4            # create bench/.venv-av2-0.3.4 (upstream hierarchy numbers)
#   FORCE=1 bash bench/av2env.sh 0.3.6    # recreate it from scratch
#
# av2 depends on torch: the pinned CPU build torch==2.13.0 is installed FIRST (from the local
# wheel directory / index configured for pip) so pip never resolves an unpinned, multi-GB CUDA
# build. The venv is git-ignored and never imported by lt3d itself.
set -euo pipefail

AV2_VERSION="${1:-${AV2_VERSION:-0.3.6}}"
TORCH_VERSION="${TORCH_VERSION:-2.13.0}"
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
VENV="${AV2_VENV:-$HERE/.venv-av2-$AV2_VERSION}"
PYTHON="${PYTHON:-python3.11}"
if ! command -v "$PYTHON" >/dev/null 2>&1; then
    PYTHON=python3
fi

if [[ "${FORCE:-0}" == "1" && -d "$VENV" ]]; then
    echo "av2env: FORCE=1, removing $VENV"
    rm -rf "$VENV"
fi

# pip's exit status is kept; only its notes about absent local index folders are dropped.
pip_install() {
    "$VENV/bin/python" -m pip install --quiet "$@" \
        2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)
}

have_av2() {
    [[ -x "$VENV/bin/python" ]] || return 1
    "$VENV/bin/python" - "$AV2_VERSION" "$TORCH_VERSION" <<'EOF' >/dev/null 2>&1
import sys
from importlib.metadata import version

assert version("av2") == sys.argv[1]
assert version("torch").split("+")[0] == sys.argv[2]
from av2.evaluation.detection.eval import evaluate  # noqa: F401
EOF
}

if have_av2; then
    echo "av2env: $VENV already has av2==$AV2_VERSION (nothing to do)"
else
    if [[ ! -x "$VENV/bin/python" ]]; then
        echo "av2env: creating virtual environment $VENV with $($PYTHON --version 2>&1)"
        "$PYTHON" -m venv "$VENV"
    else
        echo "av2env: $VENV exists but lacks a working av2==$AV2_VERSION"
    fi
    echo "av2env: upgrading pip"
    pip_install --upgrade pip
    echo "av2env: installing torch==$TORCH_VERSION (CPU build) first"
    pip_install "torch==$TORCH_VERSION"
    echo "av2env: installing av2==$AV2_VERSION"
    pip_install "torch==$TORCH_VERSION" "av2==$AV2_VERSION"
    if ! have_av2; then
        echo "av2env: ERROR: av2==$AV2_VERSION does not import in $VENV" >&2
        exit 1
    fi
    echo "av2env: installed"
fi

"$VENV/bin/python" - <<'EOF'
from importlib.metadata import version

import numpy

print(
    f"av2env: av2 {version('av2')}, torch {version('torch')}, numpy {numpy.__version__}, "
    f"pandas {version('pandas')}"
)
EOF
echo "av2env: python is $VENV/bin/python"
