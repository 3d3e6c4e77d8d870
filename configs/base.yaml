# The segmentation paper's training set-up (Table 1): SGD, lr 0.01 (x0.1 at epochs 16 and 32),
# momentum 0.9, weight decay 1e-4, batch 4, 40 epochs. Every other config inherits from this file
# (`_base_: base.yaml`) and overrides attribute by attribute; so does the command line:
#   pomona train configs/solov2_effv2s_att.yaml data.train.path=apples/train.json data.val.path=apples/val.json
seed: 0
output_dir: runs/base
model:
  name: solov2_effv2s_att
  num_classes: 1
  kwargs: {}
data:
  train: {source: folder, path: null}   # any format pomona reads (COCO, Labelme, VOC, YOLO, label PNGs)
  val: {source: folder, path: null}
  num_workers: 2
augment:
  hflip_prob: 0.5
  scale_range: [0.8, 1.2]
  brightness: 0.2
  contrast: 0.2
  saturation: 0.2
  hue: 0.02
solver:
  epochs: 40
  batch_size: 4          # global, over all processes (torchrun --nproc_per_node 4 -> 1 image per GPU)
  base_lr: 0.01
  momentum: 0.9
  weight_decay: 0.0001
  milestones: [16, 32]
  gamma: 0.1
  warmup_iters: 500      # linear warmup (the paper does not state one; mmdetection's SOLOv2 uses 500)
  warmup_factor: 0.001
  clip_grad_norm: null
  amp: none              # bf16 on CPU (AMX) or fp16 / bf16 on CUDA
train:
  log_every: 20
  checkpoint_every_iters: 0
  keep_epoch_checkpoints: false
  progress: true
  evaluate: true
  device: auto
eval:
  iou_threshold: 0.5
  score_threshold: null  # null: choose the F1-maximising threshold on the validation data (reported)
  mask_threshold: 0.5
  max_overlays: 4
