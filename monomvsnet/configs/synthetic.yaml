# CPU-sized training demo on the synthetic scene (monomvsnet.synthetic), RANDOM frozen backbones
# (no Depth Anything V2 / TEED weights needed; the run warns about it). Render the scene first:
#   python -m monomvsnet.synthetic --out outputs/synthetic_scene --size 320x256 --views 8 --lights 3 \
#       --layouts dtu_training
#   python train.py --config configs/synthetic.yaml
# 8 references x 3 lights = 24 training samples of 3 views at 320x256, batch 2: 12 steps per epoch,
# 10 epochs = 120 steps (a few minutes on 2 cores), lr halved after epochs 6 and 8, validation on the
# light-1 images in deterministic (val) mode.
model:
  ndepths: [8, 8, 4, 4]
data:
  train:
    name: dtu_train
    root: outputs/synthetic_scene/dtu_training
    scans: [scan1]
    num_views: 3
    lights: [0, 1, 2]
    mode: train
  val:
    lights: [1]
    mode: val
  num_workers: 1
weights:
  random: true
train:
  epochs: 10
  batch_size: 2
  lr: 1.0e-3
  milestones: [6, 8]
  warmup_iters: 20
log:
  run_dir: outputs/train/synthetic
  summary_every: 5
  image_every: 30
  keep_last: 2
