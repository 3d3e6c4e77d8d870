"""Localization time per frame (30 apples, 640x480), separate from any model.

Variants: the paper's method, the robust depth with the circle model's size (with and without the
check for merged masks), the robust default (silhouette size, :mod:`pomona.sizing`), and the robust
depth with the free (RANSAC) and the cone-constrained sphere fits. Peers measured in the same run:

- ``findContours(label image)``: one OpenCV contour pass over the frame's label image, the
  least any mask-based localization must spend;
- ``naive per-mask circles``: what typical code does per mask: ``findContours`` on the full-frame
  mask and ``minEnclosingCircle`` on the raw contour (no crop, no hull).

Times are medians over repeats; ratios against the peers are what to compare across machines.

    python benchmarks/bench_localize.py [--repeats 30] [--apples 30]
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from pomona.camera import Intrinsics
from pomona.data.frame import RGBDFrame
from pomona.localize import LocalizeConfig, localize
from pomona.ops.masks import masks_to_boxes


def sphere_scene(num: int, seed: int, intr: Intrinsics):
    """Ray-traced spheres (z-buffered) with 1 mm depth noise and 2 % holes -> (frame, masks)."""
    rng = np.random.default_rng(seed)
    vs, us = np.mgrid[: intr.height, : intr.width].astype(np.float64)
    rays = np.stack([(us - intr.cx) / intr.fx, (vs - intr.cy) / intr.fy, np.ones_like(us)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    depth = np.full(us.shape, np.inf)
    owner = np.full(us.shape, -1)
    for k in range(num):
        z = rng.uniform(0.5, 1.1)
        c = np.array([rng.uniform(-0.4, 0.4) * z, rng.uniform(-0.3, 0.3) * z, z])
        r = rng.uniform(0.03, 0.045)
        b = rays @ c
        disc = b * b - c @ c + r * r
        t = np.where(disc >= 0, b - np.sqrt(np.maximum(disc, 0)), np.inf)
        hit_z = t * rays[..., 2]
        nearer = hit_z < depth
        depth[nearer], owner[nearer] = hit_z[nearer], k
    depth = np.where(np.isfinite(depth), depth + rng.normal(0, 0.001, depth.shape), 0)
    depth[rng.random(depth.shape) < 0.02] = 0
    masks = np.stack([owner == k for k in range(num)])
    rgb = np.zeros((intr.height, intr.width, 3), np.uint8)
    return RGBDFrame(rgb, depth.astype(np.float32), intr), masks, owner


def median_ms(fn, repeats: int):
    """Median wall and thread-CPU milliseconds (CPU time is steadier on a shared, loaded machine)."""
    fn()  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.thread_time()
        fn()
        wall.append(time.perf_counter() - start)
        cpu.append(time.thread_time() - start_cpu)
    return 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


def naive_circles(masks: np.ndarray) -> None:
    for m in masks:
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if contours:
            cv2.minEnclosingCircle(np.concatenate(contours))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--apples", type=int, default=30)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    intr = Intrinsics(640, 480, 610.0, 605.0, 318.0, 243.0)
    frame, masks, owner = sphere_scene(args.apples, 0, intr)
    labels = (owner + 1).astype(np.uint8)
    peers = {
        "findContours(label image)": median_ms(
            lambda: cv2.findContours(labels, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE), args.repeats
        ),
        "naive per-mask circles": median_ms(lambda: naive_circles(masks), args.repeats),
    }
    variants = {
        "paper": LocalizeConfig(method="paper"),
        "robust, circle size": LocalizeConfig(method="robust", size_estimator="circle", split_merged=False),
        "robust, circle size + merged check": LocalizeConfig(method="robust", size_estimator="circle"),
        "robust (default: silhouette size)": LocalizeConfig(method="robust"),
        "robust + cone sphere fit": LocalizeConfig(method="robust", sphere_fit=True, sphere_model="cone"),
        "robust + free RANSAC sphere fit": LocalizeConfig(method="robust", sphere_fit=True, sphere_model="free"),
    }
    pickable = {name: sum(a.pickable for a in localize(masks, frame, config=cfg)) for name, cfg in variants.items()}
    times = {}
    for name, cfg in variants.items():
        times[name] = median_ms(lambda cfg=cfg: localize(masks, frame, config=cfg), args.repeats)
    boxes = masks_to_boxes(masks)  # as a model delivers them: no scan of each full-frame mask
    for name in ("paper", "robust (default: silhouette size)"):
        cfg, key = variants[name], f"{name}, with the model's boxes"
        times[key] = median_ms(lambda cfg=cfg: localize(masks, frame, config=cfg, boxes=boxes), args.repeats)
        pickable[key] = pickable[name]
    print(f"{args.apples} masks at {intr.width}x{intr.height}, median of {args.repeats} repeats: "
          "wall ms (thread CPU ms)")
    for name, (ms, cpu) in peers.items():
        print(f"  peer   {name:46s} {ms:8.3f} ({cpu:7.3f})")
    naive = peers["naive per-mask circles"][1]
    contours = peers["findContours(label image)"][1]
    for name, (ms, cpu) in times.items():
        print(
            f"  pomona {name:38s} {ms:8.3f} ({cpu:7.3f})  CPU {cpu / naive:5.2f}x naive circles, "
            f"{cpu / contours:6.1f}x one findContours; {pickable[name]} pickable"
        )


if __name__ == "__main__":
    main()
