# ablation: + Att-Block in the kernel branch
_base_: base.yaml
output_dir: runs/solov2_effv2s_att_kernel
model:
  name: solov2_effv2s_att_kernel
