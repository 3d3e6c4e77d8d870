# A small learning curve on the synthetic orchard: sizes 4, 8, 16, 32 of 32 scenes, 3 repeats, the R18-lite
# SOLOv2 for the iterations of 2 epochs on all 32 scenes each (12 trainings of 32 iterations, roughly
# 10-15 minutes on 2 cores):
#   pomona experiment learning-curve configs/experiments/learning_curve_cpu.yaml --out runs/experiments/lc_cpu
experiment: learning-curve
base_config: ../cpu_synthetic.yaml
overrides: [data.train.kwargs.num=32, solver.epochs=2, "solver.milestones=[]", eval.max_overlays=0]
output_dir: runs/experiments/learning_curve_cpu
sizes: [4, 8, 16, 32]
repeats: 3
subset_seed: 0
equal_iterations: true   # every size trains 32 iterations (2 epochs of the full set)
rows:
  - {name: SOLOv2 R18-lite, model: solov2_r18_lite}
