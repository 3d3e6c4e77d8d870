# Faster R-CNN ZFNet (the detection paper; box-only)
_base_: base.yaml
output_dir: runs/faster_rcnn_zf
model:
  name: faster_rcnn_zf
solver:
  base_lr: 0.001
