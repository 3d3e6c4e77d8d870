# Small CPU run on the synthetic orchard streamed on the fly: trains in minutes on 2 cores.
#   pomona train configs/cpu_synthetic.yaml
#   pomona val runs/cpu_synthetic/checkpoint_last.pt
_base_: base.yaml
output_dir: runs/cpu_synthetic
model:
  name: solov2_r18_lite
  kwargs: {min_size: 192, max_size: 256}
data:
  train: {source: synthetic, kwargs: {num: 48, seed: 0, size: [256, 192]}}
  val: {source: synthetic, kwargs: {num: 12, seed: 1000, size: [256, 192]}}
  num_workers: 0
solver:
  epochs: 4
  batch_size: 2
  base_lr: 0.01
  milestones: [3]
  warmup_iters: 20
  clip_grad_norm: 10.0
train:
  log_every: 5
eval:
  max_overlays: 3
