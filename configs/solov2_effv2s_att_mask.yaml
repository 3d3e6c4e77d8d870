# ablation: + Att-Block in the mask-feature branch
_base_: base.yaml
output_dir: runs/solov2_effv2s_att_mask
model:
  name: solov2_effv2s_att_mask
