# The Table 3 rows on CPU-sized models and the synthetic orchard (streamed on the fly): cpu_synthetic.yaml's
# 4 epochs of 48 scenes (256x192) per row. The EfficientNetV2 step is played by EfficientNet-Lite0 (same family,
# CPU-sized; random init like the baseline so the rows stay comparable), the baseline by ResNet-18:
#   pomona experiment ablation configs/experiments/ablation_cpu.yaml --out runs/experiments/ablation_cpu
# Measured with this command on the 2-core Intel Xeon development VM (2026-12-14, busy cores, 1 thread): one epoch
# of the R18-lite row 25 s, 10 minutes for the five rows. After 4 epochs from random init every row is still near
# 0 AP (baseline F1 0.4 %), so this shows that the pipeline works, not which variant is better: for numbers that
# separate the rows add e.g. solver.epochs=24 "solver.milestones=[18]" (about 1 hour on that VM).
experiment: ablation
base_config: ../cpu_synthetic.yaml
overrides: [eval.max_overlays=2]
output_dir: runs/experiments/ablation_cpu
rows:
  - {name: baseline, model: solov2_r18_lite, kwargs: {attention: none}, paper: {f1: 86.1, map: 86.5}}
  - {name: +EfficientNetV2, model: solov2_lite0_att, kwargs: {attention: none, pretrained: false},
     paper: {f1: 86.6, map: 86.7}}
  - {name: +Att mask-feature, model: solov2_lite0_att, kwargs: {attention: mask_feature, pretrained: false},
     paper: {f1: 86.6, map: 87.7}}
  - {name: +Att kernel, model: solov2_lite0_att, kwargs: {attention: kernel, pretrained: false},
     paper: {f1: 87.8, map: 89.0}}
  - {name: both, model: solov2_lite0_att, kwargs: {attention: both, pretrained: false},
     paper: {f1: 88.5, map: 90.1}}
