#!/usr/bin/env bash
# The main job on an embedded default: write a synthetic rosbag2 (MCAP) of one rig 0.3 m / 5°
# away from the nominal mount the shipped model was trained on, replay it from one start for the
# bag (as on a vehicle) drawn from the ground truth perturbed within the bound 10°/50 cm (a bound:
# the start actually drawn is printed as "start"), print the metrics table, the start's and the
# accepted extrinsic's errors and the overlay paths.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
. "${PROJFUSION_VENV:-.venv}/bin/activate"
OUT=${1:-demo_out}
rm -rf "$OUT/bag"
make_bag "$OUT/bag" --synthetic ${DEMO_FRAMES:-20} --seed 12345 --rig-offset 0.3 5
echo "demo: replaying from one start drawn within 10°/50 cm of the ground truth (seed 0);" \
     "its actual error is the 'start' line below"
replay "$OUT/bag" --params-file config/calibration_node.yaml --perturb 10 0.5 --seed 0 --out "$OUT/replay"
