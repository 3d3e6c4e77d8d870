# The built-in demo model (src/pomona/resources/demo_model.pt; see its MODEL_CARD.md):
# the edge SOLOv2 (EfficientNet-Lite0, ImageNet weights from pomona[pretrained], the paper's
# Att-Blocks in both branches) trained on synthetic RGB-D orchard scenes streamed on the fly.
#   pomona train configs/demo.yaml --out runs/demo
_base_: base.yaml
output_dir: runs/demo
seed: 0
model:
  name: solov2_lite0_att
  kwargs: {min_size: 240, max_size: 320}
data:
  train: {source: synthetic, kwargs: {num: 350, seed: 0, size: [320, 240]}}
  val: {source: synthetic, kwargs: {num: 16, seed: 1000, size: [320, 240]}}
  num_workers: 1
augment:
  hflip_prob: 0.5
  scale_range: [0.8, 1.25]
  brightness: 0.15
  contrast: 0.15
  saturation: 0.15
  hue: 0.02
solver:
  epochs: 4
  batch_size: 2
  base_lr: 0.01
  milestones: [3]
  warmup_iters: 50
  clip_grad_norm: 10.0
train:
  log_every: 10
  checkpoint_every_iters: 25
  progress: false
eval:
  max_overlays: 4
