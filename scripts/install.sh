#!/usr/bin/env bash
# Create .venv and install markeredit + nm_core into it, with the CPU build of PyTorch.
#
# PyTorch's CPU index is asked first (short timeout, no retries), because a plain
# `pip install torch` on Linux pulls the multi-GB CUDA build; where that index cannot be
# reached, the default index is used. An environment that already has torch keeps it.
#     bash scripts/install.sh            # TORCH=2.13.0 by default; PYTHON=python3.12 to choose
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
TORCH=${TORCH:-2.13.0}
CPU_INDEX=https://download.pytorch.org/whl/cpu

die() { echo "install.sh: $*" >&2; exit 1; }

command -v "$PYTHON" >/dev/null || die "$PYTHON not found: install Python 3.10 or newer"
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 10))' \
  || die "Python 3.10 or newer is needed, $PYTHON is $("$PYTHON" -c 'import platform; print(platform.python_version())')"
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -c 'import venv, ensurepip' 2>/dev/null \
    || die "$PYTHON has no venv module (on Debian/Ubuntu: sudo apt install python3-venv)"
  "$PYTHON" -m venv .venv || { rm -rf .venv; die "could not create .venv with $PYTHON -m venv"; }
fi
. .venv/bin/activate
if ! python -c "import torch" 2>/dev/null; then
  pip install -q --timeout 5 --retries 0 --index-url "$CPU_INDEX" "torch==$TORCH" 2>/dev/null \
    || { echo "install.sh: PyTorch's CPU index not reachable, using the default index" >&2
         pip install -q "torch==$TORCH"; }
fi
pip install -q -e ".[test]"
