# The built-in model (src/pomona/resources/demo_model.pt; see its MODEL_CARD.md): the edge SOLOv2
# (EfficientNet-Lite0 with ImageNet weights from pomona[pretrained], the paper's Att-Blocks in both branches)
# with pomona's training recipe (benchmarks/README.md, "A SOLOv2 recipe that learns on a CPU"), trained on
# real orchard photos and synthetic RGB-D scenes at once:
#   pomona train configs/demo.yaml --out runs/demo
#   python scripts/make_demo_model.py runs/demo
# Data (read from beside the checkout; pass data.train.datasets[k].path=... if yours is elsewhere):
# - AppleBBCH81 train (../shared/data/applebbch81, CC BY 4.0), masks derived from the boxes (ellipses);
# - AppleBBCH76 train (CC BY 4.0, github:ai-agriculture-circuits-and-systems/AppleBBCH76 @ b3d6555),
#   converted with `python ../shared/tools/applebbch76_to_coco.py GIT_DIR data/applebbch76`;
# - synthetic scenes rendered on the fly (exact masks; the next row unlabelled, look-alike distractors).
_base_: base.yaml
output_dir: runs/demo
seed: 0
model:
  name: solov2_lite0_att
  kwargs:
    min_size: 320
    max_size: 320
    position_prior: true      # masks local from the first iteration (the recipe's root fix)
    grid_reference: 320       # grids follow the input size: the same cell size on tiles and camera frames
    mask_loss: boxinst        # box-derived masks: BoxInst's projection + colour terms ...
    boxinst_derived_dice_weight: 0.5   # ... plus half the Dice against the ellipse (synthetic masks: Dice)
    test_cfg: {max_per_img: 200}
data:
  train:
    source: mixed
    epoch_size: 1800
    datasets:
      - {source: folder, path: ../shared/data/applebbch81/train.json, kwargs: {box_to_mask: ellipse}, weight: 1.0}
      - {source: folder, path: data/applebbch76/train.json, kwargs: {box_to_mask: ellipse}, weight: 0.8}
      - {source: synthetic, weight: 0.3,
         kwargs: {num: 4000, seed: 0, size: [640, 480], label_next_row: false, distractor_density: 2.0}}
      - {source: synthetic, weight: 0.1,
         kwargs: {num: 1000, seed: 100000, size: [640, 480], preset: hard-occlusion, label_next_row: false}}
  val: {source: folder, path: ../shared/data/applebbch81/val.json}
  num_workers: 1
augment:
  hflip_prob: 0.5
  scale_range: [0.7, 1.3]
  brightness: 0.3
  contrast: 0.3
  saturation: 0.3
  hue: 0.03
  fruit_hue_prob: 0.15        # red fruit turned green / yellow: other varieties
  gamma: [0.7, 1.4]           # overcast to flash
  blur_prob: 0.15
  noise_std: 6.0
  jpeg_prob: 0.2
solver:
  epochs: 4
  batch_size: 4
  optimizer: adamw
  base_lr: 0.001
  weight_decay: 0.05
  schedule: cosine
  warmup_iters: 100
  clip_grad_norm: 10.0
train:
  log_every: 20
  checkpoint_every_iters: 100
  progress: false
eval:
  max_overlays: 4
