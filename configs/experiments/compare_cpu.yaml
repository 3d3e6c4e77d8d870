# Table 2's columns for CPU-sized models on the synthetic orchard (cpu_synthetic.yaml's 4 epochs of 48 scenes
# each; roughly 2-4 minutes per row on 2 cores for the SOLOv2 / Lite0 rows):
#   pomona experiment compare configs/experiments/compare_cpu.yaml --out runs/experiments/compare_cpu
# The paper's numbers (its real data, full-size models, RTX 3090) are shown for the rows they correspond to.
# The last three rows are the paper's R50-FPN comparison models at the CPU input size (192/256 px): several
# times slower per iteration than the lite rows (a few seconds per 2-image batch on 2 cores), so budget about
# ten minutes each. YOLACT gets anchors of 1 x stride (YOLACT: 3 x): the synthetic apples are 2-24 px here.
experiment: compare
base_config: ../cpu_synthetic.yaml
overrides: [eval.max_overlays=2]
output_dir: runs/experiments/compare_cpu
rows:
  - {name: SOLOv2 R18-lite, model: solov2_r18_lite}
  - {name: SOLOv2 MobileNetV3 + Att, model: solov2_mbv3_att}
  - {name: SOLOv2 Lite0 + Att, model: solov2_lite0_att}
  - name: Faster R-CNN Lite0-FPN (boxes)
    model: faster_rcnn_lite0_fpn
    overrides: [solver.base_lr=0.005]
  - name: Mask R-CNN R50-FPN
    model: mask_rcnn_r50_fpn
    overrides: [solver.base_lr=0.005]
  - name: MS R-CNN R50-FPN
    model: mask_scoring_rcnn_r50_fpn
    overrides: [solver.base_lr=0.005]
  - name: YOLACT R50-FPN
    model: yolact_r50_fpn
    kwargs: {anchor_sizes: [8, 16, 32, 64, 128]}
    overrides: [solver.base_lr=0.005]
