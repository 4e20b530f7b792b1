# Your own scene in the generic MVSNet layout (images/, cams/, pair.txt; e.g. from COLMAP conversion or
# the synthetic renderer's generic/ folder). dataset.root is the scene folder itself (or a folder of
# scenes, listed in dataset.scans). Images are resized to multiples of 64 (under max_w x max_h if set).
#   python test.py --config configs/generic_test.yaml dataset.root=/path/to/scene \
#       weights.checkpoint=/path/to/model.ckpt output_dir=outputs/my_scene
dataset:
  name: generic
  root: ???
  scans: null
  num_views: 5
model:
  ndepths: [8, 8, 4, 4]
confidence: final
output_dir: ???
