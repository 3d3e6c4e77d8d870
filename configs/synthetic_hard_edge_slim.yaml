# configs/synthetic_hard_lite0_att.yaml (the same recipe, scenes and images seen) for pomona's edge design for
# CPUs, solov2_edge_p34_slim; scale ranges derived from the training scenes at the 320 px input.
#   pomona train configs/synthetic_hard_edge_slim.yaml --out runs/synthetic_hard_edge_slim
_base_: synthetic_hard_lite0_att.yaml
output_dir: runs/synthetic_hard_edge_slim
model:
  name: solov2_edge_p34_slim
  kwargs: {min_size: 320, max_size: 320, position_prior: true, grid_reference: 320, scale_ranges: auto}
