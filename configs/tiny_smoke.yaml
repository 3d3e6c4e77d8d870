# A few iterations on tiny synthetic scenes: checks an installation end to end in well under a minute.
_base_: cpu_synthetic.yaml
output_dir: runs/tiny_smoke
model:
  kwargs: {min_size: 96, max_size: 128}
data:
  train: {kwargs: {num: 4, seed: 0, size: [128, 96]}}
  val: {kwargs: {num: 2, seed: 1000, size: [128, 96]}}
solver:
  epochs: 1
  warmup_iters: 1
