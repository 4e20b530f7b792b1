# Tanks and Temples intermediate (8 scenes), as the authors' scripts/test_tnt_inter.sh: 21 views, sizes by
# the loader's per-scene rules (1920x1024 crop; Panther and Playground resized to 1216x640), 8-8-4-4
# hypotheses, [0, 1] input (no ImageNet normalisation), confidence = product of the four stage
# confidences except Lighthouse (stage 4 only). Use with the BlendedMVS fine-tuned bld_best.ckpt.
#   python test.py --config configs/tnt_intermediate.yaml dataset.root=/path/to/tankandtemples \
#       weights.checkpoint=/path/to/bld_best.ckpt output_dir=outputs/tnt_intermediate
dataset:
  name: tanks
  root: ???
  split: intermediate
  scans: datasets/tnt/intermediate.txt
  num_views: 21
model:
  ndepths: [8, 8, 4, 4]
  input_norm: none
confidence: product
confidence_final_scenes: [Lighthouse]
output_dir: ???
