# ablation: + EfficientNetV2-S backbone
_base_: base.yaml
output_dir: runs/solov2_effv2s
model:
  name: solov2_effv2s
