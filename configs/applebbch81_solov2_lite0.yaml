# The edge SOLOv2 trained on AppleBBCH81's real orchard boxes alone with pomona's recipe (benchmarks/README.md:
# "A SOLOv2 recipe that learns on a CPU"); the SOLOv2 arm of benchmarks/bench_real_training.py.
#   pomona train configs/applebbch81_solov2_lite0.yaml --out runs/applebbch81_solov2_lite0
# Masks are derived from the boxes (inscribed ellipses: apples are round). The data lies outside the repository
# (../shared/data/applebbch81); pass data.*.path=... if yours is elsewhere.
_base_: base.yaml
output_dir: runs/applebbch81_solov2_lite0
seed: 0
model:
  name: solov2_lite0_att
  kwargs: {min_size: 320, max_size: 320, position_prior: true, grid_reference: 320}
data:
  train: {source: folder, path: ../shared/data/applebbch81/train.json, kwargs: {box_to_mask: ellipse}}
  val: {source: folder, path: ../shared/data/applebbch81/val.json}
  num_workers: 0
solver:
  epochs: 4
  batch_size: 4
  optimizer: adamw
  base_lr: 0.001
  weight_decay: 0.05
  schedule: cosine
  warmup_iters: 50
  clip_grad_norm: 10.0
train:
  log_every: 10
  checkpoint_every_iters: 100
  progress: false
eval:
  max_overlays: 4
