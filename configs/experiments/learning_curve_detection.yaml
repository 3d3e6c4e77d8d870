# The detection paper's learning curve (Fig. 5): AP on the validation data vs training-set size
# (10, 20, 50, 100, 200, 300, 400, 560 images; capped to your training set), 5 random subsets per size,
# Faster R-CNN ZF and VGG16 as in the paper, TP at IoU >= 0.7 for F1 and the "AP at IoU 0.7" column:
#   pomona experiment learning-curve configs/experiments/learning_curve_detection.yaml \
#       data.train.path=apples/train.json data.val.path=apples/val.json --out runs/experiments/learning_curve
# 8 sizes x 5 repeats x 2 models = 80 trainings: use --rows / --sizes / --repeats to split the work
# (rows already done are skipped on a rerun, so several invocations can fill one output folder in turn).
experiment: learning-curve
base_config: ../base.yaml
overrides: [eval.iou_threshold=0.7]
output_dir: runs/experiments/learning_curve_detection
sizes: [10, 20, 50, 100, 200, 300, 400, 560]
repeats: 5
subset_seed: 0
# The paper does not say how long each subset trained. true: every size trains about as many iterations as the
# full set (epochs and lr milestones stretched), so small sets are not also under-trained (with 10 images and
# batch 4 a fixed 40 epochs would be 80 iterations, inside the 500-iteration warmup); false: the same epochs.
equal_iterations: true
rows:
  - {name: ZF, model: faster_rcnn_zf, overrides: [solver.base_lr=0.001]}
  - {name: VGG16, model: faster_rcnn_vgg16, overrides: [solver.base_lr=0.001]}
