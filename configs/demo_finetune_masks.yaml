# Third stage of the built-in model (see src/pomona/resources/MODEL_CARD.md): from the second stage
# (configs/demo_finetune.yaml, Dice on ellipses: box AP up, masks closer to ellipses), a short run with the
# first stage's box-supervised mask loss (BoxInst projection + colour terms + half the ellipse Dice) and more
# synthetic scenes (exact masks), to bring the masks back to the fruit's outline while keeping the boxes.
#   pomona train configs/demo_finetune_masks.yaml --out runs/demo_ftm model.weights=runs/demo_ft/checkpoint_last.pt
#   python scripts/make_demo_model.py runs/demo_ftm
_base_: demo_finetune.yaml
output_dir: runs/demo_ftm
seed: 2
model:
  kwargs:
    mask_loss: boxinst
    boxinst_derived_dice_weight: 0.5
    boxinst_warmup_iters: 0    # the colour term was learned in the first stage: no ramp
data:
  train:
    source: mixed
    epoch_size: 2400
    datasets:
      - {source: folder, path: ../shared/data/applebbch81/train.json, kwargs: {box_to_mask: ellipse}, weight: 1.5}
      - {source: folder, path: data/applebbch76/train.json, kwargs: {box_to_mask: ellipse}, weight: 0.6}
      - {source: synthetic, weight: 0.35,
         kwargs: {num: 4000, seed: 7, size: [640, 480], label_next_row: false, distractor_density: 2.0}}
      - {source: synthetic, weight: 0.15,
         kwargs: {num: 1000, seed: 200000, size: [640, 480], preset: hard-occlusion, label_next_row: false}}
solver:
  epochs: 1
  base_lr: 0.0002
  warmup_iters: 20
