# YOLACT R50-FPN (comparison, Table 2: the fastest row), 550 px input
_base_: base.yaml
output_dir: runs/yolact_r50_fpn
model:
  name: yolact_r50_fpn
solver:
  base_lr: 0.0005        # YOLACT's 1e-3 at batch 8, scaled linearly to batch 4
  weight_decay: 0.0005   # YOLACT's
