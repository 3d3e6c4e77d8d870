# torchvision's Faster R-CNN on an FPN over EfficientNet-Lite0 (ImageNet weights from pomona[pretrained]),
# trained on AppleBBCH81's real orchard boxes: the anchor-detector arm of benchmarks/bench_real_training.py.
#   pomona train configs/applebbch81_faster_rcnn_lite0.yaml --input-size 320 --out runs/applebbch81_frcnn
# Anchors start at the smallest training apples (sqrt(w*h) 5th percentile 31 px at 640, 16 px at a 320 input),
# one size per level P2..P6; a 128-channel FPN and 128 sampled RoIs per image for the CPU.
# Solver: torchvision's detection recipe (SGD, momentum 0.9, weight decay 1e-4), lr 0.01 for batch 4 after a
# 50-iteration warm-up, gradient-norm clip 10, cosine decay over the run.
_base_: base.yaml
output_dir: runs/applebbch81_faster_rcnn_lite0
seed: 0
model:
  name: faster_rcnn_lite0_fpn
  kwargs: {min_size: 320, max_size: 320, anchor_sizes: [16, 32, 64, 128, 256], fpn_channels: 128,
           box_batch_size_per_image: 128}
data:
  train: {source: folder, path: ../shared/data/applebbch81/train.json}
  val: {source: folder, path: ../shared/data/applebbch81/val.json}
  num_workers: 0
solver:
  epochs: 4
  batch_size: 4
  base_lr: 0.01
  schedule: cosine
  warmup_iters: 50
  clip_grad_norm: 10.0
train:
  log_every: 10
  progress: false
