# Small CPU run of the paper's idea (Att-Blocks in both branches) on a MobileNetV3 backbone.
_base_: cpu_synthetic.yaml
output_dir: runs/cpu_synthetic_att
model:
  name: solov2_mbv3_att
