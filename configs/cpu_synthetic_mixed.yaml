# Mixed training data: every epoch draws 48 images from two synthetic orchards with weights 2:1 -- default
# scenes seen by a RealSense D435 and hard-occlusion scenes seen by an Azure Kinect. Real datasets mix the same
# way: - {source: folder, path: apples/train.json, kwargs: {box_to_mask: ellipse}, weight: 1.0}
#   pomona train configs/cpu_synthetic_mixed.yaml
#   pomona train configs/cpu_synthetic_mixed.yaml 'data.train.datasets[1].weight=1.0' data.train.epoch_size=96
# The run folder's data_mixture.json states the parts, their sizes and expected shares of an epoch.
_base_: cpu_synthetic.yaml
output_dir: runs/cpu_synthetic_mixed
data:
  train:
    source: mixed
    kwargs: null        # cpu_synthetic.yaml's single-dataset kwargs: each part has its own
    epoch_size: 48      # images per epoch (default: the sum of the parts' lengths)
    datasets:
      - {source: synthetic, kwargs: {num: 48, seed: 0, size: [256, 192]}, weight: 2.0}
      - {source: synthetic, kwargs: {num: 24, seed: 500, camera: azure-kinect, size: [256, 144],
         preset: hard-occlusion}, weight: 1.0}
