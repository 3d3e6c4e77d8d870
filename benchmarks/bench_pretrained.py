"""Pretrained vs random initialisation: the same detector, the same budget, on real apples.

``faster_rcnn_lite0_fpn`` is trained on AppleBBCH81 ``train.json`` twice through the engine of
``pomona train``: once from the ImageNet weights of ``pomona[pretrained]`` and once from random
initialisation. Everything else is identical: seed, data order, augmentation, solver, input size and
the number of iterations (the budget is counted in iterations, not minutes, so a busy machine
cannot favour one arm). Each last checkpoint is then evaluated once with the engine's COCO
evaluation on ``val.json``: box AP and AP50. Nothing is tuned on val.

Defaults of the two arms, both bounded by the engine's defaults otherwise: pretrained -> BatchNorm
statistics frozen and stem + stage 1 frozen (the backbone's defaults with weights); random -> batch
statistics and every layer train (frozen statistics of a random init would be meaningless).

Run (both arms one after the other, or one arm per process with ``--arm``; ``--report`` prints the
table from the summaries)::

    python benchmarks/bench_pretrained.py --iters 200 --out /tmp/bench_pretrained
    python benchmarks/bench_pretrained.py --arm pretrained --out /tmp/bench_pretrained &
    python benchmarks/bench_pretrained.py --arm random --out /tmp/bench_pretrained
    python benchmarks/bench_pretrained.py --report --out /tmp/bench_pretrained

The data is read from ``../shared/data/applebbch81`` beside the checkout (or $POMONA_SHARED_DATA).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
MODEL = "faster_rcnn_lite0_fpn"
ARMS = ("pretrained", "random")


def data_dir() -> Path:
    env = os.environ.get("POMONA_SHARED_DATA")
    return (Path(env) if env else REPO.parent / "shared" / "data") / "applebbch81"


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--arm", choices=ARMS, help="run one arm only (default: both, one after the other)")
    p.add_argument("--report", action="store_true", help="only print the table of OUT/*/summary.json")
    p.add_argument("--iters", type=int, default=200, help="training iterations of each arm (the budget)")
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--size", type=int, default=320, help="input side (the 640x640 crops are resized to it)")
    p.add_argument("--lr", type=float, default=0.01)
    p.add_argument("--seed", type=int, default=0, help="config seed: initialisation, data order, augmentation")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a crowded machine)")
    p.add_argument("--val-limit", type=int, default=None, help="smoke runs only: the first N val images")
    p.add_argument("--out", default="/tmp/bench_pretrained")
    return p.parse_args()


def build_config(args: argparse.Namespace, arm: str):
    from pomona.engine.config import load_config

    root = data_dir()
    kwargs = {
        "pretrained": arm == "pretrained",
        "min_size": args.size,
        "max_size": args.size,
        # Training boxes have sqrt(w*h) 31-86 px (5-95th percentile) at 640, i.e. 16-43 px at 320.
        "anchor_sizes": [16, 32, 64, 128, 256],
        # Fewer sampled RoIs / proposals than torchvision's 512 / 2000: the 12.8M-param box head dominates
        # the CPU cost; the same for both arms.
        "box_batch_size_per_image": 128,
        "rpn_post_nms_top_n_train": 600,
        "rpn_post_nms_top_n_test": 300,
    }
    overrides = [
        f"seed={args.seed}",
        f"model.name={MODEL}",
        f"model.kwargs={json.dumps(kwargs)}",
        f"data.train.path={root / 'train.json'}",
        f"data.val.path={root / 'val.json'}",
        "data.num_workers=0",
        f"solver.batch_size={args.batch_size}",
        f"solver.base_lr={args.lr}",
        "solver.warmup_iters=50",
        "solver.clip_grad_norm=10.0",
        f"train.stop_after_iters={args.iters}",
        "train.evaluate=false",
        "train.progress=false",
        "train.log_every=10",
        "train.device=cpu",
        f"output_dir={Path(args.out) / arm}",
    ]
    return load_config(REPO / "configs" / "base.yaml", overrides), overrides


def run_arm(args: argparse.Namespace, arm: str) -> dict:
    from pomona.data.formats import load_dataset
    from pomona.engine.checkpoint import load_checkpoint, load_model
    from pomona.engine.evaluate import evaluate
    from pomona.engine.train import train
    from pomona.utils.io import atomic_write_text

    config, overrides = build_config(args, arm)
    load_start = os.getloadavg()
    t0 = time.perf_counter()
    result = train(config)
    train_s = time.perf_counter() - t0
    checkpoint = Path(result["checkpoint"])
    model = load_model(checkpoint, device="cpu")
    val = load_dataset(data_dir() / "val.json")
    if args.val_limit is not None:
        val = val.subset(range(min(args.val_limit, len(val))))
    t1 = time.perf_counter()
    metrics = evaluate(model, val, device="cpu", categories=load_checkpoint(checkpoint).get("categories"),
                       out_dir=Path(args.out) / arm / "eval", flops=False, max_overlays=2)
    box = metrics["bbox"]
    summary = {
        "arm": arm, "seed": args.seed, "model": MODEL, "input_size": args.size, "iterations": result["iteration"],
        "batch_size": args.batch_size, "images_seen": result["iteration"] * args.batch_size,
        "train_minutes": train_s / 60.0, "eval_minutes": (time.perf_counter() - t1) / 60.0,
        "val_images": metrics["num_images"], "val_boxes": metrics["num_gt"],
        "box_AP": box["AP"], "box_AP50": box["AP50"], "box_AR100": box["AR100"],
        "threads": args.threads, "last_losses": result["last_losses"],
        "loadavg_start": load_start, "loadavg_end": os.getloadavg(), "overrides": overrides,
    }
    atomic_write_text(Path(args.out) / arm / "summary.json", json.dumps(summary, indent=2, default=str))
    return summary


def report(out: Path) -> None:
    rows = []
    for arm in ARMS:
        path = out / arm / "summary.json"
        if path.is_file():
            rows.append(json.loads(path.read_text()))
    print(f"{'init':<11} {'iters':>5} {'images':>6} {'train min':>9} {'box AP':>6} {'AP50':>6} {'AR100':>6}")
    for s in rows:
        print(f"{s['arm']:<11} {s['iterations']:>5} {s['images_seen']:>6} {s['train_minutes']:>9.1f} "
              f"{100 * s['box_AP']:>6.1f} {100 * s['box_AP50']:>6.1f} {100 * s['box_AR100']:>6.1f}")
    if len(rows) == 2 and rows[1]["box_AP50"] > 0:
        print(f"AP50 ratio pretrained / random: {rows[0]['box_AP50'] / rows[1]['box_AP50']:.2f}")


def main() -> int:
    args = parse_args()
    out = Path(args.out)
    if not args.report:
        torch.set_num_threads(args.threads)
        for arm in [args.arm] if args.arm else ARMS:
            summary = run_arm(args, arm)
            print(json.dumps({k: v for k, v in summary.items() if k != "overrides"}, default=str), flush=True)
    report(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
