#!/usr/bin/env bash
# Create the environment and run the test suite (CI runs exactly this).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
. "${PROJFUSION_VENV:-.venv}/bin/activate"
# two workers (pytest-xdist, from the test extras): most tests use one core; each worker gets
# its own ROS domain ids (test/conftest.py); -rs lists every skip with its reason (under CI=true
# a skip whose reason test/conftest.py does not allow fails instead)
python -m pytest -q -n 2 -rs test "$@"
