# Fourth stage of the built-in model (of eight; the last is configs/demo_finetune_640c.yaml) (see src/pomona/resources/MODEL_CARD.md): the third stage
# (configs/demo_finetune_masks.yaml) continued at a 448 px network input for 400 iterations. At 320 px the median
# AppleBBCH81 apple is 28 px and small fruit is missed (AP small 0.11); at 448 px box AP rose from 0.487 to 0.527.
#   pomona train configs/demo_finetune_448.yaml --out runs/demo_448 model.weights=runs/demo_ftm/checkpoint_last.pt
#   python scripts/make_demo_model.py runs/demo_448   (the built-in model until git commit 0b12526)
# (the shipped run was the equivalent `pomona train configs/demo_finetune_masks.yaml --out runs/demo_448
#  --input-size 448 model.weights=runs/demo_ftm/checkpoint_last.pt data.train.epoch_size=1600 seed=3`)
_base_: demo_finetune_masks.yaml
output_dir: runs/demo_448
seed: 3
model:
  kwargs:
    min_size: 448
    max_size: 448
data:
  train:
    epoch_size: 1600
