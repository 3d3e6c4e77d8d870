"""Reading a 1920x1080 colour + 16-bit depth pair: `load_frame` -> RGBDFrame vs plain `cv2.imread`.

The pair is written to a temporary folder from the real Azure Kinect orchard frame when
``../shared/data`` is beside the checkout (or $POMONA_SHARED_DATA), else synthesised. Both sides
read the same two PNG files; the ratio is the cost of pomona's conversions and checks (RGB order,
metres as float32, truncation / range / NaN checks, frame validation) over bare decoding.

    python benchmarks/bench_read_frame.py [--repeats 15]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from pomona.data.io import load_frame


def _shared_data() -> Path:
    env = os.environ.get("POMONA_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


def _write_pair(folder: Path) -> str:
    orchard = _shared_data() / "azure-kinect-orchard"
    colors = sorted(orchard.glob("*_color.png")) if orchard.is_dir() else []
    if colors:
        bgr = cv2.imread(str(colors[0]), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(colors[0]).replace("_color.png", "_depth_mm.png"), cv2.IMREAD_UNCHANGED)
        origin = f"real frame {colors[0].name}"
    else:
        rng = np.random.default_rng(0)
        yy, xx = np.mgrid[0:1080, 0:1920]
        bgr = np.dstack([(xx // 8) % 256, (yy // 4) % 256, rng.integers(0, 64, (1080, 1920))]).astype(np.uint8)
        depth = (800 + 600 * np.sin(xx / 90.0) * np.cos(yy / 70.0) + 900).astype(np.uint16)
        depth[rng.random((1080, 1920)) < 0.3] = 0
        origin = "synthetic frame"
    assert bgr.shape == (1080, 1920, 3) and depth.dtype == np.uint16
    cv2.imwrite(str(folder / "f_color.png"), bgr)
    cv2.imwrite(str(folder / "f_depth.png"), depth)
    return origin


def _median_seconds(fn, repeats: int) -> float:
    fn()  # warm-up (page cache, lazy imports)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    cv2.setNumThreads(2)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        origin = _write_pair(folder)
        color, depth = folder / "f_color.png", folder / "f_depth.png"

        def plain():
            return cv2.imread(str(color), cv2.IMREAD_COLOR), cv2.imread(str(depth), cv2.IMREAD_UNCHANGED)

        def pomona():
            return load_frame(color, depth)

        # interleave the two so drifting machine load affects both alike
        t_plain, t_pomona = [], []
        for _ in range(3):
            t_plain.append(_median_seconds(plain, args.repeats))
            t_pomona.append(_median_seconds(pomona, args.repeats))
        plain_s, pomona_s = statistics.median(t_plain), statistics.median(t_pomona)
    print(f"pair: 1920x1080 colour PNG + 16-bit depth PNG ({origin}), median of 3 x {args.repeats} repeats")
    print(f"cv2.imread x2          : {plain_s * 1000:8.1f} ms")
    print(f"load_frame -> RGBDFrame: {pomona_s * 1000:8.1f} ms")
    print(f"ratio load_frame / cv2.imread: {pomona_s / plain_s:.2f}")


if __name__ == "__main__":
    main()
