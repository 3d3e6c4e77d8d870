# Faster R-CNN VGG16 (the detection paper; box-only, so mask metrics are skipped)
_base_: base.yaml
output_dir: runs/faster_rcnn_vgg16
model:
  name: faster_rcnn_vgg16
solver:
  base_lr: 0.001   # py-faster-rcnn's VGG16 end-to-end rate; 0.01 diverges without pretrained weights
