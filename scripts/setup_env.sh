#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment in .venv and install the package into it.
# Only Python 3 is needed. A torch that is already importable (e.g. a CUDA build on a GPU machine,
# seen through --system-site-packages) is kept; otherwise the pinned CPU build is installed first,
# so that the plain torch requirement never pulls a multi-GB CUDA build.
#
# The package install is skipped when nothing it depends on changed: $VENV/.projfusion-install
# holds a hash of setup.py, setup.cfg, package.xml, this script and the Python version, written
# after an install that succeeded; it is reused only while the editable install of THIS tree still
# imports and its console scripts exist. PROJFUSION_REINSTALL=1 installs anyway.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd -P)
PY=${PYTHON:-python3}
VENV=${PROJFUSION_VENV:-.venv}
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv --system-site-packages "$VENV"
fi
# shellcheck disable=SC1091
. "$VENV/bin/activate"
export PIP_DISABLE_PIP_VERSION_CHECK=1
STAMP="$VENV/.projfusion-install"
HASH=$( { cat setup.py setup.cfg package.xml scripts/setup_env.sh; python -VV; } | sha256sum \
        | cut -d" " -f1)

installed_here() {
  # the environment imports (torch, rclpy, ...) and so does the editable install of this tree
  # from elsewhere than the tree (so not from the current directory), and every console script
  # of the installed distribution exists
  (cd / && python - "$ROOT" <<'EOF'
import importlib.metadata as md
from pathlib import Path
import sys

root = Path(sys.argv[1])
import cv2, rclpy, rosbags, torch  # noqa: E401,E402,F401
import projfusion_core, ros2_projfusion  # noqa: E401,E402
for mod in (projfusion_core, ros2_projfusion):
    if Path(mod.__file__).resolve().parents[1] != root:
        sys.exit(1)
scripts = [e.name for e in md.distribution("ros2_projfusion").entry_points
           if e.group == "console_scripts"]
bindir = Path(sys.executable).parent
sys.exit(0 if scripts and all((bindir / s).exists() for s in scripts) else 1)
EOF
  ) >/dev/null 2>&1
}

if [ "${PROJFUSION_REINSTALL:-0}" != "1" ] && [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$HASH" ] \
    && installed_here; then
  echo "setup_env: $VENV is up to date (setup.py, setup.cfg, package.xml unchanged); not" \
       "reinstalling (PROJFUSION_REINSTALL=1 forces it)"
  exit 0
fi
rm -f "$STAMP"
if ! python -c "import torch" >/dev/null 2>&1; then
  python -m pip install -q "torch==2.13.0"
fi
python -m pip install -q -e ".[ros,test]" 2>&1 | grep -v "^WARNING: Location" || true
python -c "import torch, rclpy, rosbags, cv2, projfusion_core" \
  || { echo "setup_env: the environment is incomplete (see the pip output above)" >&2; exit 1; }
if installed_here; then
  echo "$HASH" > "$STAMP"
fi

