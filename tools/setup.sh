#!/usr/bin/env bash
# One-step set-up: a virtual environment in .venv with brakesense (editable), training, test, plant, foxglove, mdf and fleet extras.
# torch is pinned to 2.13.0, the CPU build this machine class has on local disk (an open range would pull a
# multi-GB CUDA build). The daemon itself never imports torch or onnx.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
"$PYTHON" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "brakesense needs Python >= 3.11")'
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[train,test,plant,foxglove,mdf,fleet]'
.venv/bin/brakesense --help > /dev/null
echo "brakesense is set up in .venv (try: .venv/bin/brakesense --help)"
