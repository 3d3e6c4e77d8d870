# Stage 8, the last, of the built-in model (src/pomona/resources/MODEL_CARD.md), a third 640 px stage: configs/demo_finetune_640b.yaml continued for 280 iterations, same settings (peak
# learning rate 1e-4, cosine), because AP, AP50 and AP75 were all still rising at 640 px (val box AP50 0.8943 at
# 512 px -> 0.8986 -> 0.8998; AP75 0.570 -> 0.558 -> 0.576).
#   pomona train configs/demo_finetune_640c.yaml --out runs/demo_640c model.weights=runs/demo_640b/checkpoint_last.pt
#   python scripts/make_demo_model.py runs/demo_640c
#   (measured: AppleBBCH81 val box AP / AP50 / AP75 0.540 / 0.901 / 0.573, Kinect 25 of 26 tagged apples)
_base_: demo_finetune_640b.yaml
output_dir: runs/demo_640c
seed: 7
data:
  train:
    epoch_size: 1120
