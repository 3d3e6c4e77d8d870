# Real-data benchmark (issue 7 / benchmarks/README.md): the edge SOLOv2 trained on AppleBBCH81's real orchard
# boxes (a seeded random 600 of the 1332 training images, one epoch = 300 iterations of 2), with masks derived from the boxes (inscribed ellipses: apples are round), evaluated on val.json boxes.
#   pomona train configs/applebbch81_solov2_lite0.yaml --out runs/applebbch81_solov2_lite0
# The data lies outside the repository (../shared/data/applebbch81); pass data.*.path=... if yours is elsewhere.
_base_: base.yaml
output_dir: runs/applebbch81_solov2_lite0
seed: 0
model:
  name: solov2_lite0_att
  kwargs: {min_size: 320, max_size: 320}
data:
  train: {source: folder, path: ../shared/data/applebbch81/train.json, limit: 600, subset_seed: 0, kwargs: {box_to_mask: ellipse}}
  val: {source: folder, path: ../shared/data/applebbch81/val.json}
  num_workers: 1
solver:
  epochs: 1
  batch_size: 2
  base_lr: 0.01
  milestones: [1]
  warmup_iters: 50
  clip_grad_norm: 10.0
train:
  log_every: 10
  checkpoint_every_iters: 50
  progress: false
eval:
  max_overlays: 4
