# configs/applebbch81_solov2_edge_slim.yaml (the same recipe, data and images seen) for the wider edge design
# solov2_edge_p34 (96-channel head tower, 3x3 last mask conv): the edge_p34 arm of
# benchmarks/bench_real_training.py.
#   pomona train configs/applebbch81_solov2_edge_p34.yaml --out runs/applebbch81_solov2_edge_p34
_base_: applebbch81_solov2_edge_slim.yaml
output_dir: runs/applebbch81_solov2_edge_p34
model:
  name: solov2_edge_p34
