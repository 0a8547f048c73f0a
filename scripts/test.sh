#!/usr/bin/env bash
# Create the environment and run the test suite (CI runs exactly this).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
. "${PROJFUSION_VENV:-.venv}/bin/activate"
python -m pytest -q test "$@"
