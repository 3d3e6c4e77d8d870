# SOLOv2-R50, the paper's baseline (Table 2/3 row 1)
_base_: base.yaml
output_dir: runs/solov2_r50
model:
  name: solov2_r50
