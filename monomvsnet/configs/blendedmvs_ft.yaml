# BlendedMVS fine-tuning as the authors' train_bld.py (JianfeiJ/MonoMVSNet): start from a DTU checkpoint
# (ours or the authors' dtu_best.ckpt, which also holds the backbones), 9 views at 768x576, [0, 1] input
# (input_norm none), lr halved after epochs 6, 8, 10 and 12, 16 epochs (the script's default; the paper
# says 15), batch 4 per process, the same warm-up and optimiser. The authors' BlendedMVS loss has no RC
# (relative consistency) term.
#   python train.py --config configs/blendedmvs_ft.yaml data.train.root=/path/to/low_res \
#       weights.checkpoint=outputs/train/dtu/checkpoints/best.pt
#   torchrun --nproc_per_node=4 train.py --config configs/blendedmvs_ft.yaml ...   (same overrides)
model:
  ndepths: [8, 8, 4, 4]
  input_norm: none
loss:
  use_rc: false
data:
  train:
    name: blendedmvs
    root: ???
    scans: null                                # every scan folder under root but the validation ones
    exclude_scans: datasets/blendedmvs/val.txt
    num_views: 9
    mode: train
  val:
    scans: datasets/blendedmvs/val.txt
    exclude_scans: null
    mode: val
  num_workers: 1
weights:
  checkpoint: ???
train:
  epochs: 16
  batch_size: 4
  lr: 1.0e-3
  weight_decay: 1.0e-4
  milestones: [6, 8, 10, 12]
  lr_gamma: 0.5
  warmup_iters: 500
log:
  run_dir: outputs/train/blendedmvs_ft
