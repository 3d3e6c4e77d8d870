# The detection paper's Original-RGB vs Foreground-RGB: every pixel farther than 1.2 m, or without depth,
# becomes black, in training and validation images; Faster R-CNN ZF and VGG16; TP at IoU >= 0.7.
# Needs data with registered depth (e.g. COCO with a depth_file per image):
#   pomona experiment foreground configs/experiments/foreground_detection.yaml \
#       data.train.path=apples/train.json data.val.path=apples/val.json --out runs/experiments/foreground
# min_visible: both inputs are scored on the same ground truth, the instances with at least this fraction
# of their pixels in the foreground (0 keeps every annotated instance, also those blacked out).
experiment: foreground
base_config: ../base.yaml
overrides: [eval.iou_threshold=0.7]
output_dir: runs/experiments/foreground_detection
max_depth: 1.2
keep_missing: false
min_visible: 0.0
rows:
  - {name: ZF, model: faster_rcnn_zf, overrides: [solver.base_lr=0.001]}
  - {name: VGG16, model: faster_rcnn_vgg16, overrides: [solver.base_lr=0.001]}
