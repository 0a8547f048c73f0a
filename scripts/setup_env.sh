#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment in .venv and install the package into it.
# Only Python 3 is needed. A torch that is already importable (e.g. a CUDA build on a GPU machine,
# seen through --system-site-packages) is kept; otherwise the pinned CPU build is installed first,
# so that the plain torch requirement never pulls a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=${PROJFUSION_VENV:-.venv}
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv --system-site-packages "$VENV"
fi
# shellcheck disable=SC1091
. "$VENV/bin/activate"
export PIP_DISABLE_PIP_VERSION_CHECK=1
if ! python -c "import torch" >/dev/null 2>&1; then
  python -m pip install -q "torch==2.13.0"
fi
python -m pip install -q -e ".[ros,test]" 2>&1 | grep -v "^WARNING: Location" || true
python -c "import torch, rclpy, rosbags, cv2, projfusion_core" \
  || { echo "setup_env: the environment is incomplete (see the pip output above)" >&2; exit 1; }
