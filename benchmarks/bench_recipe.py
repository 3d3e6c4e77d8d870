"""A/B of the SOLOv2 training recipe on real orchard boxes at a fixed budget (benchmarks/README.md).

Each variant trains ``solov2_lite0_att`` (EfficientNet-Lite0 ImageNet backbone, 320x320 input, batch 4,
masks derived from the boxes as ellipses) through the engine of ``pomona train`` on AppleBBCH81
``train.json`` *minus a development split* -- 15 % of its source photos, chosen by a hash of the photo name
(all crops of a photo on the same side) -- and is scored once on that development split (box AP / AP50,
pycocotools, score threshold 0.05). ``val.json`` is never looked at here: it stays for the final numbers.

    python benchmarks/bench_recipe.py --list
    python benchmarks/bench_recipe.py baseline prior          # the variants, one after the other
    python benchmarks/bench_recipe.py --report                 # the table of everything measured
    python benchmarks/bench_recipe.py --masks prior prior_boxinst   # mask quality on real masks (below)

``--masks`` scores the masks of trained variants where masks are real rather than derived from boxes: the
26 tagged apples of the Azure Kinect frame (mean of each apple's best mask IoU, and the share found at
IoU >= 0.5, at 1280x720 with grids following the input) and 24 synthetic scenes (seed 6000, 640x480,
next row unlabelled; mask AP). It compares ellipses with the box-supervised loss, which see the same boxes.

Results are appended to OUT/results.jsonl (default /tmp/bench_recipe); a variant already there is skipped.
Budgets are counted in iterations (epochs over the training part), so a busy machine slows a run down
but does not change its result; the CPU seconds are printed beside it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import time
from pathlib import Path
from typing import Dict, List, Tuple

REPO = Path(__file__).resolve().parents[1]
ADAMW = ["solver.optimizer=adamw", "solver.base_lr=0.001", "solver.weight_decay=0.05"]
PRIOR = ["model.kwargs.position_prior=true"]

#: name -> (epochs, overrides, what it tests)
VARIANTS: Dict[str, Tuple[float, List[str], str]] = {
    "baseline": (1, [], "the previous recipe: SGD lr 0.01 (Table 1 optimiser), standard SOLOv2"),
    "adamw": (1, ADAMW, "AdamW lr 1e-3, weight decay 0.05 (no decay on norms and biases)"),
    "prior_sgd": (1, PRIOR, "the position prior, SGD as the baseline"),
    "prior": (1, ADAMW + PRIOR, "the position prior + AdamW"),
    "prior_auto_ranges": (1, ADAMW + PRIOR + ["model.kwargs.scale_ranges=auto"], "+ scale ranges derived from the data"),
    "prior_lr2e-3": (1, [o.replace("0.001", "0.002") for o in ADAMW] + PRIOR, "+ AdamW lr 2e-3"),
    "prior_boxinst": (1, ADAMW + PRIOR + ["model.kwargs.mask_loss=boxinst"], "+ BoxInst box-supervised mask loss"),
    "prior_cos2": (2, ADAMW + PRIOR + ["solver.schedule=cosine"], "2 epochs, cosine schedule"),
    "prior_cos2_ema": (2, ADAMW + PRIOR + ["solver.schedule=cosine", "solver.ema_decay=0.9998", "solver.ema_tau=100"],
                       "2 epochs, cosine + weight EMA"),
    "prior_cos2_mosaic": (2, ADAMW + PRIOR + ["solver.schedule=cosine", "augment.mosaic_prob=0.5"],
                          "2 epochs, cosine + mosaic 0.5"),
    "prior_cos2_boxinst": (2, ADAMW + PRIOR + ["solver.schedule=cosine", "model.kwargs.mask_loss=boxinst"], "2 epochs, cosine + BoxInst"),
    "prior_cos2_hybrid": (2, ADAMW + PRIOR + ["solver.schedule=cosine", "model.kwargs.mask_loss=boxinst",
                                             "model.kwargs.boxinst_derived_dice_weight=0.5"],
                          "2 epochs, cosine + BoxInst + half the ellipse Dice"),
    "prior_448_cos1": (1, ADAMW + PRIOR + ["solver.schedule=cosine",
                                          "model.kwargs={min_size: 448, max_size: 448, position_prior: true, "
                                          "grid_reference: 320}"],
                       "448x448 input (grids follow it), 1 epoch ~ the CPU time of 2 epochs at 320"),
}


def data_dir() -> Path:
    env = os.environ.get("POMONA_SHARED_DATA")
    return (Path(env) if env else REPO.parent / "shared" / "data") / "applebbch81"


def photo_of(file_name: str) -> str:
    """``DSC_1042_17kv1r16k_3.jpg`` -> ``DSC_1042_17kv1r16k`` (the crops of one photo share it)."""
    return re.sub(r"_\d+$", "", Path(file_name).stem)


def dev_split(dataset) -> Tuple[List[int], List[int]]:
    """(training indices, development indices): 15 % of the photos by a hash of their name."""
    dev = [i for i, r in enumerate(dataset.records)
           if int(hashlib.sha1(photo_of(str(r["file_name"])).encode()).hexdigest(), 16) % 100 < 15]
    chosen = set(dev)
    return [i for i in range(len(dataset)) if i not in chosen], dev


def run_variant(name: str, out: Path, threads: int) -> Dict:
    import torch

    from pomona.data.formats import load_dataset
    from pomona.engine.checkpoint import load_model
    from pomona.engine.config import load_config
    from pomona.engine.evaluate import evaluate
    from pomona.engine.train import train

    torch.set_num_threads(threads)
    epochs, overrides, _ = VARIANTS[name]
    full = load_dataset(data_dir() / "train.json", box_to_mask="ellipse")
    train_idx, dev_idx = dev_split(full)
    train_set, dev_set = full.subset(train_idx), full.subset(dev_idx)
    batch = 4
    total = int(round(epochs * (len(train_set) // batch)))
    run_dir = out / name
    base = ["model.name=solov2_lite0_att", "model.kwargs={min_size: 320, max_size: 320}", f"solver.batch_size={batch}",
            "solver.warmup_iters=50", "solver.clip_grad_norm=10.0", "solver.milestones=[1000]",
            f"solver.epochs={max(1, int(-(-epochs // 1)))}", f"train.stop_after_iters={total}",
            "train.evaluate=false", "train.progress=false", "train.log_every=10", "train.device=cpu",
            "data.num_workers=0", "data.train.source=null", "data.val.source=null", f"output_dir={run_dir}",
            "augment.scale_range=[0.8,1.2]"]
    config = load_config(REPO / "configs" / "base.yaml", base + overrides)
    t0 = time.perf_counter()
    result = train(config, train_dataset=train_set, resume=(run_dir / "checkpoint_last.pt").is_file())
    train_s = time.perf_counter() - t0
    model = load_model(result["checkpoint"])
    model.test_cfg.score_thr = 0.05
    t1 = time.perf_counter()
    m = evaluate(model, dev_set, flops=False, max_overlays=0)
    return {"name": name, "epochs": epochs, "overrides": overrides, "iterations": result["iteration"],
            "train_images": len(train_set), "dev_images": len(dev_set), "train_s": round(train_s),
            "eval_s": round(time.perf_counter() - t1), "loadavg": os.getloadavg()[0],
            **{k: m["bbox"][k] for k in ("AP", "AP50", "AP75", "AR100")}}


def mask_quality(name: str, out: Path, threads: int) -> Dict:
    import numpy as np
    import torch

    from pomona.data.synthetic import SyntheticDataset
    from pomona.engine.checkpoint import load_model
    from pomona.engine.evaluate import evaluate
    from pomona.engine.input_size import set_input_size
    from pomona.experiments.real_data import tagged_apples_found

    torch.set_num_threads(threads)
    model = load_model(out / name / "checkpoint_last.pt")
    model.test_cfg.score_thr = 0.05
    synthetic = evaluate(model, SyntheticDataset(24, seed=6000, size=(640, 480), label_next_row=False),
                         flops=False, max_overlays=0)
    model.network.head.grid_reference = 320  # trained at 320 x 320: the same grids there
    set_input_size(model, 720, 1280)
    kinect = tagged_apples_found(model, data_dir().parent, score_threshold=0.3)
    best = list(kinect["apples"]["best_iou"].values())
    return {"name": name, "synthetic_mask_AP": synthetic["segm"]["AP"], "synthetic_mask_AP50": synthetic["segm"]["AP50"],
            "kinect_mean_best_iou": float(np.mean(best)) if best else 0.0, "kinect_found": kinect["apples"]["found"],
            "kinect_apples": kinect["apples"]["count"]}


def report(out: Path) -> None:
    path = out / "results.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []
    print("| variant | what | epochs | box AP | AP50 | AP75 | AR100 | train s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        what = VARIANTS.get(r["name"], (None, None, ""))[2]
        print(f"| {r['name']} | {what} | {r['epochs']} | {100 * r['AP']:.1f} | {100 * r['AP50']:.1f} | "
              f"{100 * r['AP75']:.1f} | {100 * r['AR100']:.1f} | {r['train_s']} |")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("variants", nargs="*", help="variant names (see --list)")
    p.add_argument("--out", default="/tmp/bench_recipe")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--list", action="store_true")
    p.add_argument("--report", action="store_true")
    p.add_argument("--masks", nargs="+", metavar="VARIANT", help="mask quality of trained variants on real masks")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.list:
        for name, (epochs, overrides, what) in VARIANTS.items():
            print(f"{name:20s} {epochs} epoch(s)  {what}")
        return 0
    if args.masks:
        for name in args.masks:
            row = mask_quality(name, out, args.threads)
            with open(out / "masks.jsonl", "a") as f:
                f.write(json.dumps(row) + "\n")
            print(json.dumps(row), flush=True)
        return 0
    done = set()
    if (out / "results.jsonl").is_file():
        done = {json.loads(line)["name"] for line in (out / "results.jsonl").read_text().splitlines()}
    for name in args.variants:
        if name not in VARIANTS:
            raise SystemExit(f"unknown variant {name!r}; --list shows them")
        if name in done:
            print(f"{name}: already measured (in {out / 'results.jsonl'})")
            continue
        row = run_variant(name, out, args.threads)
        with open(out / "results.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps(row), flush=True)
    report(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
