# DTU training as the authors' train_dtu.py (JianfeiJ/MonoMVSNet): Adam, lr 1e-3, coupled weight decay
# 1e-4, 15 epochs, lr halved after epochs 10, 12 and 14, 500-iteration linear warm-up from lr/3 (stepped
# every iteration), 5 views at 640x512, 8-8-4-4 hypotheses, batch 4 per process (the authors run 4
# processes: global batch 16). Validation on the test scans in the training layout, deterministic views.
#   python train.py --config configs/dtu.yaml data.train.root=/path/to/dtu_training \
#       weights.mono=/path/to/depth_anything_v2_vits.pth weights.edge=/path/to/TEED_model.pth
#   torchrun --nproc_per_node=4 train.py --config configs/dtu.yaml ...   (same overrides)
model:
  ndepths: [8, 8, 4, 4]
  input_norm: imagenet
data:
  train:
    name: dtu_train
    root: ???
    scans: datasets/dtu/train.txt
    num_views: 5
    mode: train
  val:
    scans: datasets/dtu/test.txt
    mode: val
  num_workers: 4
weights:
  mono: ???
  edge: ???
train:
  epochs: 15
  batch_size: 4
  lr: 1.0e-3
  weight_decay: 1.0e-4
  milestones: [10, 12, 14]
  lr_gamma: 0.5
  warmup_iters: 500
  warmup_factor: 0.3333333333333333
log:
  run_dir: outputs/train/dtu
  summary_every: 100
  image_every: 1000
