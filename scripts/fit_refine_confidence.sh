#!/usr/bin/env bash
# Re-fit the windowed refinement's confidence mapping (projfusion_core/weights/refine_confidence.json)
# from evaluated windows: every frame's estimate of synthetic drives (one rig 0.3 m / 5° off the
# nominal mount) and of the shared real KITTI drive, from 2°/10 cm and 10°/50 cm starts
# (seeds 121-124, disjoint from the seeds of the published evaluation, 201-207). ~20 min on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
. "${PROJFUSION_VENV:-.venv}/bin/activate"
OUT=${1:-runs/refine_fit}
KITTI=${KITTI_DRIVE:-../shared/data/sequences/kitti_raw_2011_09_26}
mkdir -p "$OUT"
E="python -m projfusion_core.evaluate"
$E --dataset synthetic --seed 121 --drives 10 --window 20 --rig-offset 0.3 5 --perturb 2 0.1 --rows "$OUT/A.json" --rows-every-frame --quiet
$E --dataset synthetic --seed 122 --drives 12 --window 20 --rig-offset 0.3 5 --perturb 10 0.5 --rows "$OUT/B.json" --rows-every-frame --quiet
$E --dataset kitti_odometry --root "$KITTI" --window 20 --starts 12 --perturb 2 0.1 --seed 123 --rows "$OUT/C.json" --rows-every-frame --quiet
$E --dataset kitti_odometry --root "$KITTI" --window 20 --starts 6 --perturb 10 0.5 --seed 124 --rows "$OUT/D.json" --rows-every-frame --quiet
python -m projfusion_core.refine.fit_confidence "$OUT"/A.json "$OUT"/B.json "$OUT"/C.json "$OUT"/D.json \
    --out "${2:-projfusion_core/weights/refine_confidence.json}" \
    --note "scripts/fit_refine_confidence.sh: projfusion-eval --window 20 --rows-every-frame, seeds 121-124 (synthetic 10 drives at 2 deg/0.1 m and 12 at 10 deg/0.5 m, rig 0.3 m/5 deg; KITTI raw drive 12 starts at 2 deg/0.1 m and 6 at 10 deg/0.5 m)"
