# Mask R-CNN R50-FPN (comparison, Table 2)
_base_: base.yaml
output_dir: runs/mask_rcnn_r50_fpn
model:
  name: mask_rcnn_r50_fpn
