# The same small synthetic run with torchvision's Mask R-CNN R50-FPN (a slow peer on 2 cores).
_base_: cpu_synthetic.yaml
output_dir: runs/cpu_synthetic_maskrcnn
model:
  name: mask_rcnn_r50_fpn
  kwargs: {min_size: 192, max_size: 256}
solver:
  base_lr: 0.005
