"""Package a `pomona train configs/demo.yaml` run as the built-in demo model.

    pomona train configs/demo.yaml --out runs/demo
    python scripts/make_demo_model.py runs/demo

Writes src/pomona/resources/demo_model.pt: the weights and model identity only (no optimizer state),
the validation metrics of the run, and the score threshold chosen on that validation data (the one
maximising F1), which `pomona demo` uses by default. The backbone is rebuilt without loading the
ImageNet weights (the checkpoint holds all trained weights), so the demo needs no `pomona[pretrained]`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pomona.engine.checkpoint import export_weights, load_checkpoint

RESOURCE = Path(__file__).resolve().parents[1] / "src" / "pomona" / "resources" / "demo_model.pt"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="the run folder of `pomona train configs/demo.yaml`")
    parser.add_argument("--out", type=Path, default=RESOURCE)
    args = parser.parse_args()
    ckpt = args.run / "checkpoint_last.pt"
    metrics_file = args.run / "eval" / "metrics.json"
    metrics = json.loads(metrics_file.read_text()) if metrics_file.is_file() else {}
    paper = metrics.get("paper", {})
    threshold = paper.get("score_threshold", 0.5)
    data = load_checkpoint(ckpt)
    kwargs = dict(data.get("model_kwargs") or {})
    kwargs["pretrained"] = False  # all weights come from the checkpoint
    summary = {
        "segm": metrics.get("segm"), "bbox": metrics.get("bbox"),
        "paper": {k: v for k, v in paper.items() if not isinstance(v, (list, dict))},
        "num_images": metrics.get("num_images"), "num_gt": metrics.get("num_gt"),
    }
    path = export_weights(ckpt, args.out, half=False, model_kwargs=kwargs, score_threshold=float(threshold),
                          metrics=json.loads(json.dumps(summary)))
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB), score threshold {threshold}")


if __name__ == "__main__":
    main()
