#!/usr/bin/env bash
# The prepared GPU run of the speed work (one call on a lent CUDA machine, ~5 minutes):
#   1. the paper configuration (and the shipped small one) per frame at batch 1 and 8, in fp32,
#      bf16 (image encoder), bf16-all and auto, stage by stage, beside the GPU's matmul peaks;
#   2. the node's pipeline with the shipped defaults on the synthetic 20-frame 1242x375 drive, the
#      network on the GPU (the alignment and the refinement run on the CPU, as in the node);
#   3. bf16 against fp32 on 100 synthetic frames with the shipped model.
# Its python3 must hold torch with CUDA, numpy, OpenCV and PyYAML (the lent machines' image does);
# nothing is installed. Usage: bash scripts/gpu_bench.sh OUT_DIR (default gpu_bench/).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-gpu_bench}
mkdir -p "$OUT"
PY=${PYTHON:-python3}
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
"$PY" -c "import torch; assert torch.cuda.is_available(), 'gpu_bench: torch sees no CUDA device'
print('torch', torch.__version__, torch.cuda.get_device_name())" | tee "$OUT/device.txt"
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv >> "$OUT/device.txt" || true
# 1. the network
timeout 240 "$PY" -m ros2_projfusion.bench.cli --device cuda --config paper_kitti small_cpu \
  --precision fp32 bf16 bf16-all auto --batch 1 8 --repeats 10 --warmup 3 \
  --json "$OUT/network.json" 2>&1 | tee "$OUT/network.log"
# 2. the pipeline
timeout 180 "$PY" -m ros2_projfusion.bench.cli --device cuda --pipeline --repeats 3 \
  --json "$OUT/pipeline.json" 2>&1 | tee "$OUT/pipeline.log"
# 3. bf16 agreement (exit 1 when the mean difference exceeds 0.05 deg / 0.1 cm: reported, not fatal)
timeout 120 "$PY" scripts/bf16_agreement.py --device cuda --frames 100 --json "$OUT/bf16.json" \
  2>&1 | tee "$OUT/bf16.log" || true
