#!/usr/bin/env bash
# Reproduce the shipped model: train small_cpu on the synthetic world in four stages (each resumes
# from its runs/*/last.pt; stage 4 trains on rigs and cameras drawn per scene), install the best
# checkpoint, fit the confidence mapping on held-out synthetic scenes (seeds 2,000,000+, rigs
# 0.3 m / 5° off nominal), and evaluate it (scenes from --seed 4242, >= 2**32) with and without
# the rig offset.
set -euo pipefail
cd "$(dirname "$0")/.."
. "${PROJFUSION_VENV:-.venv}/bin/activate"
W=projfusion_core/weights
mkdir -p "$W" runs
for c in config/train_small_cpu_finetune.yaml config/train_small_cpu_rigs.yaml; do
    python scripts/cache_scenes.py --config "$c" --shard 0 --shards 2 &
    python scripts/cache_scenes.py --config "$c" --shard 1 --shards 2
    wait
done
projfusion-train --config config/train_small_cpu.yaml            # stage 1: 500 scenes, from scratch
projfusion-train --config config/train_small_cpu_finetune.yaml   # stage 2: 4,000 scenes, from stage 1
projfusion-train --config config/train_small_cpu_stage3.yaml     # stage 3: same scenes, from stage 2, lower lr
cp runs/small_cpu_s3/best.pt "$W/small_cpu_synthetic.pt"   # stage 4 starts from it
(cd "$W" && sha256sum small_cpu_synthetic.pt > small_cpu_synthetic.pt.sha256)
OMP_WAIT_POLICY=PASSIVE projfusion-train --config config/train_small_cpu_rigs.yaml  # stage 4: 3,000 scenes, own rig and camera each
cp runs/small_cpu_rigs/best.pt "$W/small_cpu_synthetic.pt"
(cd "$W" && sha256sum small_cpu_synthetic.pt > small_cpu_synthetic.pt.sha256)   # checked on load
python -m projfusion_core.confidence --checkpoint "$W/small_cpu_synthetic.pt" --frames 200 --seed 777 --origin first_step \
    --rig-offset 0.3 5 --rows runs/confidence_fit_rows.json
(cd "$W" && sha256sum small_cpu_synthetic.pt > small_cpu_synthetic.pt.sha256)   # the fit rewrote it
projfusion-eval --dataset synthetic --seed 4242 --frames 200 --perturb 10 0.5 --steps 3 \
    --json "$W/eval_synthetic_r10_t0.5.json"
projfusion-eval --dataset synthetic --seed 4242 --frames 200 --perturb 10 0.5 --steps 3 --rig-offset 0.3 5 \
    --json "$W/eval_synthetic_r10_t0.5_rig0.3_5.json"
projfusion-eval --dataset synthetic --seed 4242 --frames 300 --perturb 10 0.5 --steps 3 --confidence \
    --rig-offset 0.3 5 --json "$W/eval_synthetic_confidence.json"
projfusion-eval --dataset real --root ../shared/data/real --perturb 10 0.5 --draws 5 --seed 0 \
    --json "$W/eval_real_r10_t0.5.json"
projfusion-eval --dataset real --root ../shared/data/real --detect-miscalibration 2 0.05 --trials 20 \
    --json "$W/miscalibration_real_r2_t0.05.json"
