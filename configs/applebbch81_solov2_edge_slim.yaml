# pomona's edge SOLOv2 for CPUs (solov2_edge_p34_slim) trained on AppleBBCH81's real orchard boxes alone with
# the same recipe, data and images seen as configs/applebbch81_solov2_lite0.yaml (the edge arm of
# benchmarks/bench_real_training.py):
#   pomona train configs/applebbch81_solov2_edge_slim.yaml --out runs/applebbch81_solov2_edge_slim
# The edge head's default scale ranges are derived for a 640x480 input; at this recipe's 320 px input they are
# derived again from the training boxes (scale_ranges: auto). Masks are derived from the boxes (inscribed
# ellipses). The data lies outside the repository (../shared/data/applebbch81); pass data.*.path=... if yours is
# elsewhere.
_base_: applebbch81_solov2_lite0.yaml
output_dir: runs/applebbch81_solov2_edge_slim
model:
  name: solov2_edge_p34_slim
  kwargs: {min_size: 320, max_size: 320, position_prior: true, grid_reference: 320, scale_ranges: auto}
