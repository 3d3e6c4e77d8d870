# The segmentation paper's ablation (Table 3) at paper scale: SOLOv2-R50 baseline, then EfficientNetV2-S,
# then the Att-Blocks in the mask-feature branch, the kernel branch, and both; Table 1 schedule (base.yaml).
# Point it at your data (any format pomona reads) and run:
#   pomona experiment ablation configs/experiments/ablation_paper.yaml \
#       data.train.path=apples/train.json data.val.path=apples/val.json --out runs/experiments/ablation
# Evaluate existing checkpoints instead of training: --checkpoints baseline=runs/solov2_r50/checkpoint_last.pt
# The "paper" entries are the paper's own numbers on its real orchard data (Table 3), for reference.
experiment: ablation
base_config: ../base.yaml
overrides: []
output_dir: runs/experiments/ablation_paper
rows:
  - {name: baseline, model: solov2_r50, kwargs: {attention: none}, paper: {f1: 86.1, map: 86.5}}
  - {name: +EfficientNetV2, model: solov2_effv2s, kwargs: {attention: none}, paper: {f1: 86.6, map: 86.7}}
  - {name: +Att mask-feature, model: solov2_effv2s_att_mask, paper: {f1: 86.6, map: 87.7}}
  - {name: +Att kernel, model: solov2_effv2s_att_kernel, paper: {f1: 87.8, map: 89.0}}
  - {name: both, model: solov2_effv2s_att, paper: {f1: 88.5, map: 90.1}}
