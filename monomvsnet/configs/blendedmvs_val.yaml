# BlendedMVS validation scans (low-res 768x576), deterministic views (first sources), [0, 1] input.
#   python test.py --config configs/blendedmvs_val.yaml dataset.root=/path/to/low_res \
#       weights.checkpoint=/path/to/bld_best.ckpt output_dir=outputs/blendedmvs_val
dataset:
  name: blendedmvs
  root: ???
  scans: datasets/blendedmvs/val.txt
  num_views: 9
model:
  ndepths: [8, 8, 4, 4]
  input_norm: none
confidence: final
output_dir: ???
