# Stage 6 of the built-in model (see src/pomona/resources/MODEL_CARD.md): the 512 px
# run (configs/demo_finetune_512.yaml) continued at a 640 px network input for 300 iterations (39 min), the native size of the AppleBBCH81
# crops. The 512 px stage gained little when evaluated at its own size (val box AP50 0.892 -> 0.894) but more
# when evaluated at 576 px (0.900): the model wants a larger input than it was trained at; this stage trains
# at it, so that the shipped input size is the training size and is not picked on the validation set.
#   pomona train configs/demo_finetune_640.yaml --out runs/demo_640 model.weights=runs/demo_512/checkpoint_last.pt
#   (measured: AppleBBCH81 val box AP / AP50 / AP75 0.530 / 0.899 / 0.558; then stage 4's 1.4x time per crop)
_base_: demo_finetune_512.yaml
output_dir: runs/demo_640
seed: 5
model:
  kwargs:
    min_size: 640
    max_size: 640
data:
  train:
    epoch_size: 1200
