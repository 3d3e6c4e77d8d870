# Second stage of the built-in model (src/pomona/resources/demo_model.pt; see its MODEL_CARD.md): a warm start
# from the first stage (configs/demo.yaml, 88 min from the ImageNet backbone), fine-tuned with AppleBBCH81 given
# most of the draws and the derived masks trained with the Dice against the ellipse (the A/B of
# benchmarks/README.md, "A SOLOv2 recipe that learns on a CPU": ellipses beat BoxInst on box AP). The first
# stage's weights are the built-in model of git commit fac862f:
#   git show fac862f:src/pomona/resources/demo_model.pt > stage1.pt
#   pomona train configs/demo_finetune.yaml --out runs/demo_ft model.weights=stage1.pt
#   python scripts/make_demo_model.py runs/demo_ft
_base_: demo.yaml
output_dir: runs/demo_ft
seed: 1
model:
  kwargs:
    mask_loss: dice            # Dice against the ellipses (AppleBBCH) and the exact masks (synthetic)
data:
  train:
    source: mixed
    epoch_size: 1600
    datasets:
      - {source: folder, path: ../shared/data/applebbch81/train.json, kwargs: {box_to_mask: ellipse}, weight: 2.0}
      - {source: folder, path: data/applebbch76/train.json, kwargs: {box_to_mask: ellipse}, weight: 0.5}
      - {source: synthetic, weight: 0.25,
         kwargs: {num: 4000, seed: 0, size: [640, 480], label_next_row: false, distractor_density: 2.0}}
      - {source: synthetic, weight: 0.1,
         kwargs: {num: 1000, seed: 100000, size: [640, 480], preset: hard-occlusion, label_next_row: false}}
solver:
  epochs: 3
  base_lr: 0.0005
  warmup_iters: 50
