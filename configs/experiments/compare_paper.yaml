# The segmentation paper's model comparison (Table 2: F1 / mAP / mIoU / FLOPs / Params / FPS; Figures 8 and 9)
# at paper scale, Table 1 schedule (base.yaml). Point it at your data and run:
#   pomona experiment compare configs/experiments/compare_paper.yaml \
#       data.train.path=apples/train.json data.val.path=apples/val.json --out runs/experiments/compare
# FPS is measured on the machine that runs it (the paper's: RTX 3090). "paper" = the paper's Table 2 numbers.
# The R-CNN and YOLACT rows take their references' learning rates scaled to batch 4 (configs/*_r50_fpn.yaml).
experiment: compare
base_config: ../base.yaml
overrides: []
output_dir: runs/experiments/compare_paper
rows:
  - name: Mask R-CNN
    model: mask_rcnn_r50_fpn
    overrides: [solver.base_lr=0.005]
    paper: {f1: 88.3, map: 87.8, miou: 82.1, gflops: 186, params_m: 43.97, fps: 28.2}
  - name: MS R-CNN
    model: mask_scoring_rcnn_r50_fpn
    overrides: [solver.base_lr=0.005]
    paper: {f1: 87.9, map: 88.0, miou: 80.5, gflops: 225, params_m: 60.23, fps: 26.7}
  - name: YOLACT
    model: yolact_r50_fpn
    overrides: [solver.base_lr=0.0005, solver.weight_decay=0.0005]
    paper: {f1: 86.2, map: 85.7, miou: 75.3, gflops: 61.427, params_m: 34.73, fps: 51.4}
  - name: SOLOv2
    model: solov2_r50
    paper: {f1: 86.1, map: 86.5, miou: 79.4, gflops: 178, params_m: 46.23, fps: 30.2}
  - name: Improved SOLOv2
    model: solov2_effv2s_att
    paper: {f1: 88.5, map: 90.1, miou: 83.2, gflops: 147, params_m: 44.29, fps: 29.5}
