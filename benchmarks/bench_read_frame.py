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


def _alternating_medians(first, second, repeats: int):
    """Median seconds of ``first`` and ``second``, timed alternately so machine load hits both alike."""
    first(), second()  # warm-up (page cache, lazy imports)
    times_first, times_second = [], []
    for _ in range(repeats):
        for fn, times in ((first, times_first), (second, times_second)):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
    return statistics.median(times_first), statistics.median(times_second)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=31)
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

        plain_s, pomona_s = _alternating_medians(plain, pomona, args.repeats)
    print(f"pair: 1920x1080 colour PNG + 16-bit depth PNG ({origin}), median of {args.repeats} alternating repeats")
    print(f"cv2.imread x2          : {plain_s * 1000:8.1f} ms")
    print(f"load_frame -> RGBDFrame: {pomona_s * 1000:8.1f} ms")
    print(f"ratio load_frame / cv2.imread: {pomona_s / plain_s:.2f}")


if __name__ == "__main__":
    main()
