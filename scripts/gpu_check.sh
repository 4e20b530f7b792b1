#!/usr/bin/env bash
# The GPU measurements (autocast, fusion) and the CUDA tests, as one short script (a few minutes on one GPU):
#
#   bash scripts/gpu_check.sh [OUT_DIR]        # default: $OUT, else ./gpu_check_out
#
# Writes OUT_DIR/{fp32,bf16,fp16,fusion}.json and prints the tables: inference at 1152x832 with 5 views
# (time per view synchronised, CUDA allocator peak, per-module split; bf16/fp16 also report their
# difference to a float32 run), dynamic fusion per view (10 sources, every pixel checked), then the
# CUDA tests (tests/test_gpu.py: CPU and GPU agree, autocast paths). Random weights and random images
# (--scene random: the cost does not depend on them, and the renderer needs Open3D); pass
# CHECKPOINT=path for a meaningful autocast depth difference.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
out="${1:-${OUT:-gpu_check_out}}"
mkdir -p "$out"
python -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.__version__, torch.cuda.get_device_name(0))"
common=(--device cuda --height 832 --width 1152 --views 5 --runs 5 --scene random)
[[ -n "${CHECKPOINT:-}" ]] && common+=(--checkpoint "$CHECKPOINT")
python scripts/benchmark.py "${common[@]}" --dtype fp32 --breakdown --json "$out/fp32.json"
python scripts/benchmark.py "${common[@]}" --dtype bf16 --breakdown --json "$out/bf16.json"
python scripts/benchmark.py "${common[@]}" --dtype fp16 --json "$out/fp16.json"
python scripts/benchmark_fusion.py --device cuda --photo-fraction 1.0 --json "$out/fusion.json"
python -m pytest -q -p no:cacheprovider tests/test_gpu.py
