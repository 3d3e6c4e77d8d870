"""Learning curves on real orchard boxes: pomona's edge SOLOv2s, torchvision's Faster R-CNN and Ultralytics YOLOv8n-seg.

All arms train on the same images -- AppleBBCH81 ``train.json`` (1332 crops of 640x640) with masks
derived from the boxes as inscribed ellipses (YOLO gets the same masks as segmentation polygons,
:func:`pomona.data.formats.yolo.write_yolo`) -- at the same network input size, for the same number
of epochs, one after the other on an otherwise idle machine (2 torch threads each). Every epoch's
weights are kept; afterwards each is scored once on the whole ``val.json`` (229 crops of photos
in neither split) with pomona's COCO box evaluation (pycocotools), so AP is computed the same way
for every arm. Each arm trains with its own library's recipe:

- ``solov2``: ``configs/applebbch81_solov2_lite0.yaml`` (the recipe of ``benchmarks/README.md``,
  EfficientNet-Lite0 ImageNet backbone from ``pomona[pretrained]``) through ``pomona train``.
- ``edge``: ``configs/applebbch81_solov2_edge_slim.yaml`` -- pomona's edge design for CPUs,
  ``solov2_edge_p34_slim``, on the same recipe as ``solov2`` (scale ranges derived from the training boxes
  at this input size); ``edge_p34``: ``configs/applebbch81_solov2_edge_p34.yaml``, the wider
  ``solov2_edge_p34`` on the same recipe.
- ``faster_rcnn``: ``configs/applebbch81_faster_rcnn_lite0.yaml`` (torchvision's Faster R-CNN on the
  same pretrained Lite0 + FPN) through ``pomona train``.
- ``yolo``: ``YOLO("yolov8n-seg.yaml").train(...)`` with Ultralytics' defaults (random initialisation:
  no pretrained YOLO weights install offline; optimizer ``auto``, batch 16 with gradients accumulated to
  64, 3 warm-up epochs, mosaic, its augmentation), only ``epochs``, ``imgsz``, ``workers`` and ``device`` set. Ultralytics is a benchmark-only dependency:
  ``pip install --no-deps ultralytics && pip install polars psutil ultralytics-thop requests``.

Score thresholds for AP are each library's evaluation default: SOLOv2 0.1 (its test config), Faster
R-CNN 0.05 (torchvision), YOLO 0.001 (Ultralytics val); at most 100 detections per image.

    python benchmarks/bench_real_training.py --epochs 4 --size 320 --out /tmp/bench_real_training
    python benchmarks/bench_real_training.py --report --out /tmp/bench_real_training   # table + plot again

Writes OUT/<arm>/ (runs), OUT/curves.json, OUT/curves.md, OUT/curves.png. Arms already trained are
not trained again (delete OUT/<arm> to redo one); evaluations are cached in OUT/curves.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Dict, List

REPO = Path(__file__).resolve().parents[1]
ARMS = ("solov2", "faster_rcnn", "yolo", "edge", "edge_p34")
CONFIGS = {"solov2": "configs/applebbch81_solov2_lite0.yaml", "faster_rcnn": "configs/applebbch81_faster_rcnn_lite0.yaml",
           "edge": "configs/applebbch81_solov2_edge_slim.yaml", "edge_p34": "configs/applebbch81_solov2_edge_p34.yaml"}
SCORE_THR = {"solov2": 0.1, "faster_rcnn": 0.05, "yolo": 0.001, "edge": 0.1, "edge_p34": 0.1}


def data_dir() -> Path:
    env = os.environ.get("POMONA_SHARED_DATA")
    return (Path(env) if env else REPO.parent / "shared" / "data") / "applebbch81"


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--arms", nargs="+", default=list(ARMS), choices=ARMS)
    p.add_argument("--epochs", type=int, default=4, help="epochs over the 1332 training crops, every arm")
    p.add_argument("--size", type=int, default=320, help="network input side (640x640 crops are resized to it)")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default="/tmp/bench_real_training")
    p.add_argument("--report", action="store_true", help="only evaluate what is missing and write the report")
    p.add_argument("--val-limit", type=int, default=None, help="smoke runs: evaluate the first N val images only")
    p.add_argument("--train-limit", type=int, default=None, help="smoke runs: train on the first N images only")
    return p.parse_args()


# ----------------------------------------------------------------------------- training

def _train_pomona(arm: str, args: argparse.Namespace, out: Path) -> Dict[str, Any]:
    root = data_dir()
    cmd = [sys.executable, "-m", "pomona", "train", str(REPO / CONFIGS[arm]),
           f"data.train.path={root / 'train.json'}", f"data.val.path={root / 'val.json'}",
           f"solver.epochs={args.epochs}", f"solver.batch_size={args.batch_size}",
           "train.keep_epoch_checkpoints=true", "train.evaluate=false", "train.progress=false",
           "--input-size", str(args.size), "--out", str(out)]
    if args.train_limit:
        cmd.insert(5, f"data.train.limit={args.train_limit}")
    if (out / "checkpoint_last.pt").is_file():
        cmd.append("--resume")
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env)
    log = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return {"wall_s": time.perf_counter() - t0, "log": log}


def _yolo_env() -> None:
    os.environ.setdefault("YOLO_OFFLINE", "1")
    os.environ.setdefault("YOLO_VERBOSE", "False")
    os.environ.setdefault("YOLO_CONFIG_DIR", os.path.join(os.path.dirname(os.path.abspath(__file__)), ".ultralytics"))


def _train_yolo(args: argparse.Namespace, out: Path) -> Dict[str, Any]:
    import torch

    from pomona.data.formats import load_dataset
    from pomona.data.formats.yolo import write_yolo, write_yolo_yaml

    _yolo_env()
    from ultralytics import YOLO

    data = out / "data"
    if not (data / "data.yaml").is_file():
        train = load_dataset(data_dir() / "train.json", box_to_mask="ellipse")
        val = load_dataset(data_dir() / "val.json", box_to_mask="ellipse")
        if args.train_limit:
            train = train.subset(list(range(args.train_limit)))
            val = val.subset(list(range(min(len(val), 8))))
        write_yolo(train, data, "train")
        write_yolo(val, data, "val")
        write_yolo_yaml(data, train.categories, ["train", "val"])
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    YOLO("yolov8n-seg.yaml").train(
        data=str(data / "data.yaml"), epochs=args.epochs, imgsz=args.size, batch=16, workers=0,
        device="cpu", plots=False, val=False, save_period=1, project=str(out), name="run", exist_ok=True,
        pretrained=False, amp=False, seed=0, deterministic=False, verbose=False)
    return {"wall_s": time.perf_counter() - t0}


# ----------------------------------------------------------------------------- evaluation

class _YoloDetector:
    """An Ultralytics model behind pomona's detection contract (boxes, labels 1-based, scores)."""

    def __init__(self, weights: Path, size: int, conf: float):
        _yolo_env()
        from ultralytics import YOLO

        self.model, self.size, self.conf = YOLO(str(weights)), size, conf

    def __call__(self, images):
        import numpy as np

        outs = []
        for image in images:
            bgr = (image.permute(1, 2, 0).numpy()[:, :, ::-1] * 255).round().astype(np.uint8)
            r = self.model.predict(bgr, imgsz=self.size, conf=self.conf, iou=0.7, max_det=100, device="cpu",
                                   verbose=False, retina_masks=False)[0]
            boxes = r.boxes
            outs.append({"boxes": boxes.xyxy.float(), "scores": boxes.conf.float(),
                         "labels": boxes.cls.long() + 1})
        return outs

    # evaluate() calls these
    def to(self, device):
        return self

    def eval(self):
        return self

    def parameters(self):
        return self.model.model.parameters()


def _checkpoints(arm: str, out: Path) -> List[Path]:
    if arm == "yolo":
        found = sorted((out / "run" / "weights").glob("epoch*.pt"), key=lambda p: int(p.stem[5:]))
        return found
    return sorted(out.glob("checkpoint_epoch*.pt"))


def _evaluate(arm: str, path: Path, args: argparse.Namespace) -> Dict[str, Any]:
    import torch

    from pomona.data.formats import load_dataset
    from pomona.engine.checkpoint import load_model
    from pomona.engine.evaluate import evaluate

    torch.set_num_threads(args.threads)
    val = load_dataset(data_dir() / "val.json")
    if args.val_limit:
        val = val.subset(list(range(min(args.val_limit, len(val)))))
    if arm == "yolo":
        model = _YoloDetector(path, args.size, SCORE_THR[arm])
    else:
        model = load_model(path)
        if hasattr(model, "test_cfg"):
            model.test_cfg.score_thr = SCORE_THR[arm]
        if hasattr(model, "roi_heads"):
            model.roi_heads.score_thresh = SCORE_THR[arm]
    t0 = time.perf_counter()
    m = evaluate(model, val, flops=False, max_overlays=0)
    box = m["bbox"]
    return {"AP": box["AP"], "AP50": box["AP50"], "AP75": box["AP75"], "AR100": box["AR100"],
            "eval_s": time.perf_counter() - t0, "val_images": m["num_images"]}


def _epoch_times(arm: str, out: Path, info: Dict[str, Any], iters_per_epoch: int) -> List[float]:
    """CPU-minutes of training at the end of each epoch."""
    if arm == "yolo":
        csv = out / "run" / "results.csv"
        if csv.is_file():
            lines = csv.read_text().splitlines()
            head = [h.strip() for h in lines[0].split(",")]
            if "time" in head:
                col = head.index("time")
                return [float(line.split(",")[col]) / 60.0 for line in lines[1:]]
        return []
    log = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    ends = {}
    for rec in log:
        if rec["iteration"] % iters_per_epoch == 0:
            ends[rec["iteration"] // iters_per_epoch] = rec["time_s"] / 60.0
    return [ends[e] for e in sorted(ends)]


def main() -> int:
    args = parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "curves.json"
    state = json.loads(state_path.read_text()) if state_path.is_file() else {"settings": {}, "arms": {}}
    state["settings"] = {"epochs": args.epochs, "input_size": args.size, "batch_size": args.batch_size,
                         "threads": args.threads, "train_images": 1332, "val": str(data_dir() / "val.json")}
    for arm in args.arms:
        arm_dir = out / arm
        entry = state["arms"].setdefault(arm, {"points": {}})
        if not args.report and len(_checkpoints(arm, arm_dir)) < args.epochs:
            load0 = os.getloadavg()[0]
            info = _train_yolo(args, arm_dir) if arm == "yolo" else _train_pomona(arm, args, arm_dir)
            entry.update(wall_s=info["wall_s"], loadavg_before=load0, loadavg_after=os.getloadavg()[0])
        n_train = args.train_limit or 1332
        times = _epoch_times(arm, arm_dir, entry, n_train // args.batch_size)
        for k, ckpt in enumerate(_checkpoints(arm, arm_dir)[: args.epochs], start=1):
            key = str(k)
            if key not in entry["points"]:
                entry["points"][key] = _evaluate(arm, ckpt, args)
            entry["points"][key].update(epoch=k, images_seen=k * n_train,
                                        train_minutes=times[k - 1] if k - 1 < len(times) else None)
            state_path.write_text(json.dumps(state, indent=2))
            p = entry["points"][key]
            print(f"{arm:12s} epoch {k}: box AP {100 * p['AP']:.1f} AP50 {100 * p['AP50']:.1f} "
                  f"({p['train_minutes'] or float('nan'):.1f} CPU-min)", flush=True)
    _report(state, out)
    return 0


def _report(state: Dict[str, Any], out: Path) -> None:
    lines = ["| model | epoch | images seen | training CPU-min | box AP | AP50 | AP75 | AR100 |", "|---|---|---|---|---|---|---|---|"]
    for arm, entry in state["arms"].items():
        for key in sorted(entry["points"], key=int):
            p = entry["points"][key]
            tm = f"{p['train_minutes']:.1f}" if p.get("train_minutes") is not None else "-"
            lines.append(f"| {arm} | {p['epoch']} | {p['images_seen']} | {tm} | {100 * p['AP']:.1f} | "
                         f"{100 * p['AP50']:.1f} | {100 * p['AP75']:.1f} | {100 * p['AR100']:.1f} |")
    (out / "curves.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for arm, entry in state["arms"].items():
        pts = [entry["points"][k] for k in sorted(entry["points"], key=int)]
        axes[0].plot([p["images_seen"] for p in pts], [p["AP50"] for p in pts], "o-", label=f"{arm} AP50")
        axes[0].plot([p["images_seen"] for p in pts], [p["AP"] for p in pts], "s--", label=f"{arm} AP")
        if all(p.get("train_minutes") is not None for p in pts):
            axes[1].plot([p["train_minutes"] for p in pts], [p["AP50"] for p in pts], "o-", label=f"{arm} AP50")
    axes[0].set(xlabel="training images seen", ylabel="box AP on AppleBBCH81 val", ylim=(0, 1))
    axes[1].set(xlabel="training CPU-minutes (2 threads)", ylabel="box AP50", ylim=(0, 1))
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=100)


if __name__ == "__main__":
    raise SystemExit(main())
