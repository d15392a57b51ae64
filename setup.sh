#!/usr/bin/env bash
# Set up iu in ./.venv: a virtual environment with the package and its test tools.
# torch is pinned only when none is installed, so that the CPU build on this machine's disk is
# used instead of a multi-GB CUDA download; the package itself asks for torch>=2.5.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || {
  echo "setup.sh: iu needs Python 3.11 or newer (found $("$PY" --version 2>&1))" >&2; exit 1; }
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -c 'import torch' 2>/dev/null || .venv/bin/python -m pip install -q "torch==${IU_TORCH_VERSION:-2.13.0}"
.venv/bin/python -m pip install -q -e ".[test]"
echo "iu is set up in .venv (run .venv/bin/iu --help)"
