"""Real-data benchmark: train a detector on AppleBBCH81 train.json, report box AP / AP50 on val.json.

The model is trained through the same engine as ``pomona train`` (config ``configs/<model>.yaml``
plus the overrides below) under a fixed CPU budget -- a number of iterations and/or minutes,
whichever comes first -- and the last checkpoint is evaluated with the engine's COCO evaluation
on the whole validation split. Nothing is tuned on val: every setting is fixed before the run
(anchor sizes follow the *training* boxes, see ``--anchor-sizes``), and the numbers printed are the
first and only evaluation.

Run (writes OUT/summary.json, OUT/checkpoint_last.pt, OUT/eval/metrics.json)::

    python benchmarks/bench_applebbch81.py --model faster_rcnn_zf --minutes 20 --out /tmp/bench_applebbch81

The data is read from ``../shared/data/applebbch81`` beside the checkout (or $POMONA_SHARED_DATA).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import threading
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


def data_dir() -> Path:
    env = os.environ.get("POMONA_SHARED_DATA")
    return (Path(env) if env else REPO.parent / "shared" / "data") / "applebbch81"


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="faster_rcnn_zf", help="a model with a configs/<model>.yaml")
    p.add_argument("--size", type=int, default=320, help="input side (640x640 crops are resized to this)")
    p.add_argument("--anchor-sizes", type=int, nargs=3, default=[16, 32, 64],
                   help="single-map models only: 3 sizes x 3 ratios = 9 anchors; the default brackets the "
                        "training boxes (sqrt(w*h) 5-95th percentile 31-86 px at 640, i.e. 16-43 px at 320)")
    p.add_argument("--iters", type=int, default=10_000, help="stop after this many iterations")
    p.add_argument("--minutes", type=float, default=20.0, help="stop training after this many minutes")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--lr", type=float, default=0.005)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default="/tmp/bench_applebbch81")
    p.add_argument("--val-limit", type=int, default=None, help="smoke runs only: evaluate the first N val images")
    return p.parse_args()


def build_config(args: argparse.Namespace):
    from pomona.engine.config import load_config

    root = data_dir()
    kwargs = {"min_size": args.size, "max_size": args.size}
    if args.model in ("faster_rcnn_zf", "faster_rcnn_vgg16"):
        # 64 sampled RoIs per image (py-faster-rcnn: 128) and 100 test proposals (300) halve the cost of the
        # 4096-wide fc head, which dominates these models on a CPU.
        kwargs.update(anchor_sizes=list(args.anchor_sizes), box_batch_size_per_image=64, rpn_post_nms_top_n_test=100)
    elif args.model == "faster_rcnn_lite0_fpn":
        # One anchor size per level P2..P6 starting at the smallest training apples; a 128-channel FPN and
        # 128 sampled RoIs (torchvision: 256 / 512) for the CPU. ImageNet weights: pomona[pretrained].
        sizes = [args.anchor_sizes[0] * 2**i for i in range(5)]
        kwargs.update(anchor_sizes=sizes, fpn_channels=128, box_batch_size_per_image=128)
    overrides = [
        f"data.train.path={root / 'train.json'}",
        f"data.val.path={root / 'val.json'}",
        "data.num_workers=0",
        f"model.kwargs={json.dumps(kwargs)}",
        f"solver.batch_size={args.batch_size}",
        f"solver.base_lr={args.lr}",
        "solver.warmup_iters=50",
        "solver.clip_grad_norm=10.0",
        f"train.stop_after_iters={args.iters}",
        "train.evaluate=false",
        "train.progress=false",
        "train.log_every=10",
        "train.device=cpu",
        f"output_dir={args.out}",
    ]
    config_file = REPO / "configs" / f"{args.model}.yaml"
    if not config_file.is_file():  # a model without its own config: the base schedule, this model
        config_file = REPO / "configs" / "base.yaml"
        overrides.insert(0, f"model.name={args.model}")
    return load_config(config_file, overrides), [f"config={config_file.relative_to(REPO)}", *overrides]


def train_with_budget(config, minutes: float):
    """Train; after ``minutes`` a SIGINT asks the engine to finish the iteration, checkpoint and stop."""
    from pomona.engine.train import train

    timer = threading.Timer(minutes * 60.0, os.kill, args=(os.getpid(), signal.SIGINT))
    timer.daemon = True
    timer.start()
    try:
        return train(config)
    finally:
        timer.cancel()


def main() -> int:
    args = parse_args()
    torch.set_num_threads(args.threads)
    from pomona.data.formats import load_dataset
    from pomona.engine.checkpoint import load_checkpoint, load_model
    from pomona.engine.evaluate import evaluate
    from pomona.utils.io import atomic_write_text

    config, overrides = build_config(args)
    load_start = os.getloadavg()
    t0 = time.perf_counter()
    result = train_with_budget(config, args.minutes)
    train_s = time.perf_counter() - t0
    checkpoint = Path(result["checkpoint"])
    model = load_model(checkpoint, device="cpu")
    val = load_dataset(data_dir() / "val.json")
    if args.val_limit is not None:
        val = val.subset(range(min(args.val_limit, len(val))))
    t1 = time.perf_counter()
    metrics = evaluate(model, val, device="cpu", categories=load_checkpoint(checkpoint).get("categories"),
                       out_dir=Path(args.out) / "eval", flops=False, max_overlays=4)
    eval_s = time.perf_counter() - t1
    box = metrics["bbox"]
    summary = {
        "model": args.model, "input_size": args.size, "iterations": result["iteration"],
        "images_seen": result["iteration"] * args.batch_size, "train_minutes": train_s / 60.0,
        "eval_minutes": eval_s / 60.0, "val_images": metrics["num_images"], "val_boxes": metrics["num_gt"],
        "box_AP": box["AP"], "box_AP50": box["AP50"], "box_AP75": box["AP75"], "box_AR100": box["AR100"],
        "paper_metrics": {k: metrics["paper"][k] for k in ("precision", "recall", "f1", "score_threshold")},
        "params": metrics["params"], "threads": args.threads, "last_losses": result["last_losses"],
        "loadavg_start": load_start, "loadavg_end": os.getloadavg(), "overrides": overrides,
    }
    atomic_write_text(Path(args.out) / "summary.json", json.dumps(summary, indent=2, default=str))
    print(json.dumps(summary, indent=2, default=str))
    print(f"{args.model} @ {args.size}px, {result['iteration']} iterations x {args.batch_size} images "
          f"in {train_s / 60:.1f} min (CPU, {args.threads} threads): box AP {100 * box['AP']:.1f}, "
          f"AP50 {100 * box['AP50']:.1f} on {metrics['num_images']} val images")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
