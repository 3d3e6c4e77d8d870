# the paper's improved SOLOv2 (EfficientNetV2-S + Att-Blocks in both branches)
_base_: base.yaml
output_dir: runs/solov2_effv2s_att
model:
  name: solov2_effv2s_att
