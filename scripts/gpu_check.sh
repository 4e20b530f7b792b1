#!/usr/bin/env bash
# The one GPU run: inference at 1152x832 (fp32/bf16/fp16), training steps at 640x512 (fp32, bf16 autocast,
# fp16 with GradScaler), torchrun on NCCL, test.py + fusion.py on CUDA against the CPU, the Tanks-and-Temples
# setting and tests/test_gpu.py, in about 5 minutes on one GPU (scripts/gpu_check.py; docs/gpu.md):
#
#   bash scripts/gpu_check.sh [OUT_DIR]        # default: $OUT, else ./gpu_check_out
#   DEVICE=cpu bash scripts/gpu_check.sh DIR   # the dry run: tiny sizes on the CPU (tests/test_gpu_check.py)
#
# Writes OUT_DIR/gpu_check.json and prints one table; exits non-zero when an item fails.
set -euo pipefail
# OUT_DIR is relative to where the script is called from (it runs from the repository root).
out="${1:-${OUT:-gpu_check_out}}"
mkdir -p "$out"
out="$(cd "$out" && pwd)"
cd "$(dirname "${BASH_SOURCE[0]}")/.."
device="${DEVICE:-cuda}"
python="${PYTHON:-python}"
extra=()
[[ "$device" == cpu ]] && extra+=(--tiny)
[[ -n "${ONLY:-}" ]] && extra+=(--only "$ONLY")
exec "$python" scripts/gpu_check.py --out "$out" --device "$device" "${extra[@]}"
