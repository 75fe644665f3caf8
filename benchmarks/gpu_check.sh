#!/usr/bin/env bash
# The GPU benchmark set in one short run (a few minutes on one recent GPU), for a check on a
# lent or new GPU machine:
#
#     bash benchmarks/gpu_check.sh [OUT_DIR]        # default runs/benchmarks/gpu
#
# 1. agent_speed: update / BC / planning times at state, 64, 84 and 224 px, fp32 and bf16;
# 2. replay_memory: 100K steps of 224 px frames (disk-backed) and sampling time;
# 3. train_loop: 3000 steps of the quick preset on the GPU (steps/s per phase, time shares).
# Each step writes its JSON into OUT_DIR; the tables go to OUT_DIR/gpu_check.txt.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-runs/benchmarks/gpu}"
PY="${PYTHON:-.venv/bin/python}"
mkdir -p "$OUT"
"$PY" -c "import torch; assert torch.cuda.is_available(), 'no CUDA device visible to torch'; print(torch.cuda.get_device_name(0), torch.__version__)" | tee "$OUT/gpu_check.txt"
"$PY" benchmarks/agent_speed.py --device cuda --sizes 0 64 84 224 --repeats 5 \
    --out "$OUT/agent_speed.json" | tee -a "$OUT/gpu_check.txt"
"$PY" benchmarks/replay_memory.py --sizes 224 --steps 100000 --dir "$OUT" \
    --out "$OUT/replay_memory.json" | tee -a "$OUT/gpu_check.txt"
"$PY" benchmarks/train_loop.py device=cuda steps=3000 | tee -a "$OUT/gpu_check.txt"
cp runs/benchmarks/train_loop.json "$OUT/train_loop.json"
echo "tables: $OUT/gpu_check.txt"
