# Tanks and Temples advanced (6 scenes), as the authors' scripts/test_tnt_adv.sh: 21 views, sizes by the
# loader's per-scene rules (Courtroom resized to 1216x640, the others cropped to 1920x1024), 16-8-4-4
# hypotheses, [0, 1] input, confidence = product of the four stage confidences. Use with bld_best.ckpt.
#   python test.py --config configs/tnt_advanced.yaml dataset.root=/path/to/tankandtemples \
#       weights.checkpoint=/path/to/bld_best.ckpt output_dir=outputs/tnt_advanced
dataset:
  name: tanks
  root: ???
  split: advanced
  scans: datasets/tnt/advanced.txt
  num_views: 21
model:
  ndepths: [16, 8, 4, 4]
  input_norm: none
confidence: product
output_dir: ???
