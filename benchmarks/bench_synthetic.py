"""Frames per second of the synthetic orchard generator on one core, against reading the same frame from disk.

The peer, measured in the same run on the same frames: ``cv2.imread`` of the scene's colour PNG plus
its 16-bit depth PNG (what a data loader does for a written data set). Reported: median wall time and
median CPU time of the process per frame (CPU time is steadier on a shared machine), fps, and the
ratio generator / peer.

    python benchmarks/bench_synthetic.py [--cases realsense-d435:640x480 kinect-v2:1920x1080] [--frames 6]

Each case is CAMERA:WxH (a preset at that size; 1920x1080 is the Kinect V2's native colour size).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402


def _timed(fn):
    wall, cpu = time.perf_counter(), time.process_time()
    result = fn()
    return result, time.perf_counter() - wall, time.process_time() - cpu


def bench_size(camera: str, size: str, frames: int, tmp: Path) -> dict:
    from pomona.data.synthetic import SyntheticOrchard
    from pomona.data.synthetic.dataset import depth_to_png16

    orchard = SyntheticOrchard(camera=camera, size=size)
    orchard.generate(1000, 0)  # warm-up: textures, ray table, imports
    gen_wall, gen_cpu, read_wall, read_cpu, apples = [], [], [], [], []
    for i in range(frames):
        sample, wall, cpu = _timed(lambda: orchard.generate(i, 0))
        gen_wall.append(wall)
        gen_cpu.append(cpu)
        apples.append(len(sample.instances))
        rgb_path, depth_path = tmp / f"{size}_{i}.png", tmp / f"{size}_{i}_depth.png"
        cv2.imwrite(str(rgb_path), cv2.cvtColor(sample.image, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(depth_path), depth_to_png16(sample.depth))
        for _ in range(3):  # reading is fast: repeat so its median is stable
            _, wall, cpu = _timed(lambda: (cv2.imread(str(rgb_path), cv2.IMREAD_COLOR),
                                           cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)))
            read_wall.append(wall)
            read_cpu.append(cpu)
    g_wall, g_cpu = statistics.median(gen_wall), statistics.median(gen_cpu)
    r_wall, r_cpu = statistics.median(read_wall), statistics.median(read_cpu)
    return {
        "size": size,
        "camera": camera,
        "frames": frames,
        "apples_per_frame": statistics.median(apples),
        "generate_ms_wall": round(g_wall * 1000, 1),
        "generate_ms_cpu": round(g_cpu * 1000, 1),
        "generate_fps_wall": round(1 / g_wall, 2),
        "generate_fps_cpu": round(1 / g_cpu, 2),
        "read_png_ms_wall": round(r_wall * 1000, 2),
        "read_png_ms_cpu": round(r_cpu * 1000, 2),
        "ratio_generate_over_read_wall": round(g_wall / r_wall, 1),
        "ratio_generate_over_read_cpu": round(g_cpu / max(r_cpu, 1e-6), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", default=["realsense-d435:640x480", "kinect-v2:1920x1080"],
                        metavar="CAMERA:WxH")
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for case in args.cases:
            camera, _, size = case.rpartition(":")
            results.append(bench_size(camera or "realsense-d435", size, args.frames, Path(tmp)))
    if args.json:
        print(json.dumps(results, indent=2))
        return
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"one thread; load average {load:.1f} on {os.cpu_count()} cores (wall times suffer on a busy machine)")
    for r in results:
        print(f"{r['size']:>10} {r['camera']}: generate {r['generate_ms_wall']:.0f} ms wall / "
              f"{r['generate_ms_cpu']:.0f} ms cpu ({r['generate_fps_wall']:.1f} / {r['generate_fps_cpu']:.1f} fps), "
              f"read colour+depth PNG {r['read_png_ms_wall']:.1f} ms wall / {r['read_png_ms_cpu']:.1f} ms cpu -> "
              f"generate/read = {r['ratio_generate_over_read_wall']:.0f}x wall, "
              f"{r['ratio_generate_over_read_cpu']:.0f}x cpu; {r['apples_per_frame']:.0f} apples/frame")


if __name__ == "__main__":
    main()
