"""Training throughput (images/s) per model and input size, against torchvision's Mask R-CNN in the same run.

    python benchmarks/bench_train.py                                  # defaults below
    python benchmarks/bench_train.py --models solov2_r18_lite solov2_mbv3_att --sizes 320x240 --iters 4 --amp bf16

For each input size, scenes of the synthetic orchard are rendered once up front (data generation is not
timed), then each model runs ``--warmup`` + ``--iters`` SGD steps (forward, backward, step) at batch
``--batch``. Reported: median seconds per step, images/s, and the ratio to torchvision
``maskrcnn_resnet50_fpn(weights=None, weights_backbone=None)`` measured in the same run (> 1 = faster
than Mask R-CNN). Also the eval-mode forward time per image. Timings on a shared machine vary; compare
within one run only.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from pomona.engine.data import collate, sample_to_tensors
from pomona.engine.train import _autocast

PEER = "torchvision_maskrcnn_r50_fpn"


def _build(name: str, height: int, width: int):
    size = dict(min_size=min(height, width), max_size=max(height, width))
    if name == PEER:
        import torchvision

        return torchvision.models.detection.maskrcnn_resnet50_fpn(weights=None, weights_backbone=None,
                                                                  num_classes=2, **size)
    from pomona.models import build_model

    return build_model(name, num_classes=1, **size)


def _batches(height: int, width: int, batch: int, count: int):
    from pomona.data.synthetic import SyntheticDataset

    scenes = SyntheticDataset(batch * count, seed=123, size=(width, height))
    items = [sample_to_tensors(scenes[i]) for i in range(len(scenes))]
    return [collate(items[i * batch:(i + 1) * batch]) for i in range(count)]


def _time_training(model, batches, warmup: int, amp: str):
    model.train()
    opt = torch.optim.SGD(model.parameters(), lr=1e-3, momentum=0.9, weight_decay=1e-4)
    times = []
    for i, (images, targets) in enumerate(batches):
        t0 = time.perf_counter()
        with _autocast(amp, torch.device("cpu")):
            losses = model(images, targets)
        total = sum(losses.values())
        opt.zero_grad()
        total.backward()
        opt.step()
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _time_inference(model, batches, warmup: int):
    model.eval()
    times = []
    images = [im for b in batches for im in b[0]][: warmup + 3]
    with torch.no_grad():
        for i, image in enumerate(images):
            t0 = time.perf_counter()
            model([image])
            if i >= warmup:
                times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", nargs="+", default=["solov2_r18_lite", "solov2_mbv3_att", "solov2_r50"])
    parser.add_argument("--sizes", nargs="+", default=["320x240"], help="WIDTHxHEIGHT")
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--iters", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--amp", default="none", choices=["none", "bf16"])
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, batch {args.batch}, amp {args.amp}, "
          f"median of {args.iters} steps after {args.warmup} warm-up")
    for size in args.sizes:
        width, height = (int(v) for v in size.lower().split("x"))
        batches = _batches(height, width, args.batch, args.warmup + args.iters)
        rows = []
        for name in [PEER] + [m for m in args.models if m != PEER]:
            torch.manual_seed(0)
            model = _build(name, height, width)
            step = _time_training(model, batches, args.warmup, args.amp)
            infer = _time_inference(model, batches, args.warmup)
            params = sum(p.numel() for p in model.parameters()) / 1e6
            rows.append((name, params, step, args.batch / step, infer))
            del model
        peer_ips = rows[0][3]
        print(f"\ninput {width}x{height}")
        print(f"{'model':<30} {'params M':>9} {'s/step':>8} {'img/s':>7} {'vs MaskRCNN':>12} {'eval s/img':>11}")
        for name, params, step, ips, infer in rows:
            print(f"{name:<30} {params:>9.2f} {step:>8.3f} {ips:>7.2f} {ips / peer_ips:>11.2f}x {infer:>11.3f}")


if __name__ == "__main__":
    main()
