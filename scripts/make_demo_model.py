"""Package a `pomona train configs/demo.yaml` run as the built-in model, with the model card's numbers.

    pomona train configs/demo.yaml --out runs/demo
    python scripts/make_demo_model.py runs/demo [--data ../shared/data]

Writes src/pomona/resources/demo_model.pt: the weights (the EMA of the weights when training kept one)
and model identity only (no optimizer state), the score threshold chosen on the run's validation data
(the one maximising F1 there), which `pomona demo` / `predict` use by default, and the metrics below,
also printed as JSON and written beside the run as `model_card_metrics.json`:

- `val`: the run's own evaluation (AppleBBCH81 val.json, box AP / AP50 / AP75, COCO by pycocotools);
- `synthetic_hard_occlusion`: mask AP on 24 synthetic hard-occlusion scenes (seed 6000, 640x480,
  RealSense D435) that no training run rendered, for the row in front of the camera and for all apples;
- `kinect`: the share of the 26 tagged apples of the real Azure Kinect orchard frame found with mask
  IoU >= 0.5 (:func:`pomona.experiments.real_data.tagged_apples_found`), at the input size where the
  frame's median tagged apple has the size of the training median (the rule fixed before looking), and
  at 960x540 and 1280x720 for comparison.

The backbone is rebuilt without loading the ImageNet weights (the checkpoint holds all trained weights),
so the built-in model needs no `pomona[pretrained]`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from pomona.engine.checkpoint import export_weights, load_checkpoint, load_model
from pomona.experiments.real_data import default_shared_data

RESOURCE = Path(__file__).resolve().parents[1] / "src" / "pomona" / "resources" / "demo_model.pt"


def _synthetic(model, label_next_row: bool):
    from pomona.data.synthetic import SyntheticDataset
    from pomona.engine.evaluate import evaluate

    scenes = SyntheticDataset(24, seed=6000, size=(640, 480), preset="hard-occlusion", label_next_row=label_next_row)
    m = evaluate(model, scenes, flops=False, max_overlays=0)
    return {"mask": m["segm"], "box": m["bbox"], "images": m["num_images"], "apples": m["num_gt"]}


def _kinect(model, data: Path, train_median_px: float, score_threshold: float):
    from pomona.engine.input_size import set_input_size
    from pomona.experiments.real_data import BALL_TAGS, kinect_truth, matched_input_size, tagged_apples_found

    rgb, truth = kinect_truth(data)
    sizes = [np.sqrt(m.sum() * 4 / np.pi) for t, m in truth.items() if t not in BALL_TAGS]
    rule = matched_input_size(float(np.median(sizes)), train_median_px, rgb.shape[:2])
    out = {"tagged_apple_median_px": float(np.median(sizes)), "train_median_px": train_median_px,
           "rule_size": list(rule), "sizes": {}}
    for size in [rule, (960, 540), (1280, 720)]:
        set_input_size(model, min(size), max(size))
        r = tagged_apples_found(model, data, score_threshold=score_threshold)
        out["sizes"][f"{size[0]}x{size[1]}"] = {"apples_found": r["apples"]["found"], "apples": r["apples"]["count"],
                                                "share": r["apples"]["share"], "spheres_found": r["spheres"]["found"],
                                                "predictions": r["predictions"]}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="the run folder of `pomona train configs/demo.yaml`")
    parser.add_argument("--out", type=Path, default=RESOURCE)
    parser.add_argument("--data", type=Path, default=None, help="shared real-data folder")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    ckpt = args.run / "checkpoint_last.pt"
    metrics_file = args.run / "eval" / "metrics.json"
    metrics = json.loads(metrics_file.read_text()) if metrics_file.is_file() else {}
    paper = metrics.get("paper", {})
    threshold = float(paper.get("score_threshold", 0.5))
    data = load_checkpoint(ckpt)
    kwargs = dict(data.get("model_kwargs") or {})
    kwargs["pretrained"] = False  # all weights come from the checkpoint
    card = {
        "val": {"segm": metrics.get("segm"), "bbox": metrics.get("bbox"),
                "paper": {k: v for k, v in paper.items() if not isinstance(v, (list, dict))},
                "num_images": metrics.get("num_images"), "num_gt": metrics.get("num_gt")},
        "score_threshold": threshold, "iteration": data.get("iteration"), "epoch": data.get("epoch"),
        "data_mixture": data.get("data_mixture"),
    }
    model = load_model(ckpt)
    card["synthetic_hard_occlusion"] = {"near_row": _synthetic(model, False), "all_apples": _synthetic(model, True)}
    shared = args.data or default_shared_data()
    if (shared / "azure-kinect-orchard").is_dir():
        # AppleBBCH81 train boxes: median 29.6 px at the 320 px input (`pomona data info ... --input-size 320`);
        # the 640 px crops are resized uniformly, so at another training input the median scales with it.
        trained_at = (data.get("input_size") or {}).get("min_size") or kwargs.get("min_size") or 320
        train_median = 29.6 * float(trained_at) / 320.0
        card["kinect"] = _kinect(model, shared, train_median, threshold)
    else:
        card["kinect"] = None
    card = json.loads(json.dumps(card, default=float))
    path = export_weights(ckpt, args.out, half=False, model_kwargs=kwargs, score_threshold=threshold, metrics=card)
    (args.run / "model_card_metrics.json").write_text(json.dumps(card, indent=2) + "\n")
    print(json.dumps(card, indent=2))
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB), score threshold {threshold:.3f}")


if __name__ == "__main__":
    main()
