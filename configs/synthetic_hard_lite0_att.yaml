# Equal-budget mask comparison of the edge designs on exact masks (benchmarks/README.md, "The edge designs at
# equal budget"): solov2_lite0_att on the real-box recipe (configs/applebbch81_solov2_lite0.yaml: AdamW,
# cosine, 320 px input, ImageNet Lite0, position prior) trained on 1200 synthetic hard-occlusion scenes (one
# epoch), scored on the 24 hard-occlusion scenes of the built-in model's card (seed 6000, the near row labelled).
#   pomona train configs/synthetic_hard_lite0_att.yaml --out runs/synthetic_hard_lite0_att
# configs/synthetic_hard_edge_slim.yaml is the same run for solov2_edge_p34_slim.
_base_: applebbch81_solov2_lite0.yaml
output_dir: runs/synthetic_hard_lite0_att
data:
  train: {source: synthetic, kwargs: {num: 1200, seed: 100000, size: [640, 480], preset: hard-occlusion, label_next_row: false}}
  val: {source: synthetic, kwargs: {num: 24, seed: 6000, size: [640, 480], preset: hard-occlusion, label_next_row: false}}
  num_workers: 1
solver:
  epochs: 1
