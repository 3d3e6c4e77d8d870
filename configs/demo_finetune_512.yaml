# Stage 5 of the built-in model (see src/pomona/resources/MODEL_CARD.md): stage 4
# (configs/demo_finetune_448.yaml) continued at a 512 px network input for 650 iterations (52 min). The AppleBBCH81 val crops are 640 px;
# at 448 px the small fruit is still the most missed (AP small 0.19, recall 0.84 at IoU 0.5), and at 320 px
# longer training plateaued while the step 320 -> 448 gave +0.04 AP: resolution, not iterations, is the lever.
#   pomona train configs/demo_finetune_512.yaml --out runs/demo_512 model.weights=runs/demo_448/checkpoint_last.pt
#   (measured: AppleBBCH81 val box AP / AP50 0.532 / 0.894 against the shipped 0.527 / 0.892)
_base_: demo_finetune_448.yaml
output_dir: runs/demo_512
seed: 4
model:
  kwargs:
    min_size: 512
    max_size: 512
data:
  train:
    epoch_size: 2600
