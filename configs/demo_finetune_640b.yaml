# Stage 7 of the built-in model (src/pomona/resources/MODEL_CARD.md), a second 640 px stage after configs/demo_finetune_640.yaml (which reached val box AP50 0.8986 in 300
# iterations from the 512 px run): 320 more iterations at a lower peak learning rate (1e-4, cosine), same data
# mixture and augmentation (measured: AppleBBCH81 val box AP / AP50 0.534 / 0.8998).
#   pomona train configs/demo_finetune_640b.yaml --out runs/demo_640b model.weights=runs/demo_640/checkpoint_last.pt
_base_: demo_finetune_640.yaml
output_dir: runs/demo_640b
seed: 6
data:
  train:
    epoch_size: 1280
solver:
  base_lr: 0.0001
