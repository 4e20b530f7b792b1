# ETH3D high-resolution multi-view, the 13 training scenes (laser-scan GT, scored offline by
# python -m monomvsnet.eval.eth3d); dataset.scans=datasets/eth3d/test.txt for the 12 test scenes (scored
# online). The official download (layout: official; dataset.layout=mvsnet for the preprocessed data of
# PatchmatchNet / IterMVS). 7 views, as PatchmatchNet and IterMVS evaluate ETH3D. The 6048x4032 images
# are resized to 1920x1280 (their 3:2 aspect, sides multiples of 64): the width and about the pixel count
# of the Tanks-and-Temples presets (1920x1024); PatchmatchNet's larger setting is dataset.max_w=2688
# dataset.max_h=1792. The network is the BlendedMVS fine-tuned one, as for Tanks and Temples: [0, 1]
# input, stage-4 confidence.
#   python test.py --config configs/eth3d_test.yaml dataset.root=/path/to/eth3d \
#       weights.checkpoint=/path/to/bld_best.ckpt output_dir=outputs/eth3d
dataset:
  name: eth3d
  root: ???
  layout: official
  scans: datasets/eth3d/train.txt
  num_views: 7
  max_w: 1920
  max_h: 1280
model:
  ndepths: [8, 8, 4, 4]
  input_norm: none
confidence: final
output_dir: ???
