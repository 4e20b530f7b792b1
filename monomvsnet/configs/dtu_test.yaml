# DTU test set (22 evaluation scans), as the authors' scripts/test_dtu_dypcd.sh: 5 views resized to
# 1152x832 (multiples of 64 under 832x1152), 8-8-4-4 hypotheses, ImageNet input normalisation, stage-4
# confidence. Use with dtu_best.ckpt (add model.cvpe_camera=legacy for the released weights).
#   python test.py --config configs/dtu_test.yaml dataset.root=/path/to/dtu_test \
#       weights.checkpoint=/path/to/dtu_best.ckpt output_dir=outputs/dtu_test
dataset:
  name: dtu_test
  root: ???
  scans: datasets/dtu/test.txt
  num_views: 5
  max_h: 832
  max_w: 1152
model:
  ndepths: [8, 8, 4, 4]
  input_norm: imagenet
confidence: final
output_dir: ???
