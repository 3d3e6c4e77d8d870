# Original-RGB vs Foreground-RGB on the synthetic orchard (its scenes have the next tree row 3 m away, beyond
# the 1.2 m threshold), R18-lite SOLOv2, 4 epochs of 48 scenes per input (~4-5 minutes on 2 cores):
#   pomona experiment foreground configs/experiments/foreground_cpu.yaml --out runs/experiments/foreground_cpu
# The synthetic ground truth also annotates the next row's apples; min_visible 0.5 scores both inputs on the
# apples at least half inside the foreground (the near row), as the detection paper's task.
experiment: foreground
base_config: ../cpu_synthetic.yaml
overrides: [eval.max_overlays=2]
output_dir: runs/experiments/foreground_cpu
max_depth: 1.2
keep_missing: false
min_visible: 0.5
rows:
  - {name: SOLOv2 R18-lite, model: solov2_r18_lite}
