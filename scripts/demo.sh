#!/usr/bin/env bash
# The main job on an embedded default: write a synthetic rosbag2 (MCAP), replay it through the
# shipped model with a 10°/50 cm perturbation per frame, print the metrics table and overlays.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
. "${PROJFUSION_VENV:-.venv}/bin/activate"
OUT=${1:-demo_out}
rm -rf "$OUT/bag"
make_bag "$OUT/bag" --synthetic ${DEMO_FRAMES:-20} --seed 12345
replay "$OUT/bag" --params-file config/calibration_node.yaml --perturb 10 0.5 --seed 0 --out "$OUT/replay"
