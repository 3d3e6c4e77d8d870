# Mask Scoring R-CNN R50-FPN (comparison, Table 2): torchvision's Mask R-CNN + the MaskIoU head
_base_: base.yaml
output_dir: runs/mask_scoring_rcnn_r50_fpn
model:
  name: mask_scoring_rcnn_r50_fpn
solver:
  base_lr: 0.005   # mmdetection's 0.02 at batch 16, scaled linearly to batch 4
