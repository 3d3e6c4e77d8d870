"""End-to-end CPU latency: one RGB-D frame -> picking points, pomona's models against the peers.

    python benchmarks/latency.py                       # paper model, SOLOv2-R50, edge model vs
                                                       # Mask R-CNN R50-FPN, YOLOv8n-seg, YOLOv8s-seg
    python benchmarks/latency.py --size 1280x720 --memory
    python benchmarks/latency.py --compile --fast-only # also torch.compile (minutes to compile)

The same as ``pomona bench`` (all its options work here); what is measured is described in
``pomona.bench``. Stages are medians of repeated runs after warm-up, the thread count
is printed, and every ratio compares models measured in this one run. The Ultralytics peers are
benchmark-only: ``pip install --no-deps ultralytics && pip install polars psutil ultralytics-thop
requests`` (``--no-deps`` because ultralytics pulls opencv-python, a second cv2 beside pomona's
opencv-python-headless that needs libGL); without them their rows say "skipped".
"""

from __future__ import annotations

import sys

from pomona.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
