"""Streaming `pomona predict` over a 640x480 RealSense recording: frames/s end to end, with the split
of time (model, localization, I/O), against reading the recording alone (the I/O peer).

Both times run from opening the recording to closing it (librealsense's pipeline start and the
end-of-file detection are a fixed cost of roughly 0.1-0.2 s, so use enough ``--frames``).
The recording is written first from synthetic scenes with pyrealsense2's software_device + recorder
(no camera needed) and then played back through :class:`pomona.sources.realsense.RealSensePlayback`
(depth aligned to colour by librealsense, as with a real recording). Both sides replay the same
file; each is timed ``--repeats`` times and the median is reported.

    python benchmarks/bench_stream.py [--model CKPT] [--frames 10] [--repeats 3] [--threads 1]

``--model`` defaults to the built-in demo model (src/pomona/resources/demo_model.pt) when present,
else an untrained ``solov2_tiny`` checkpoint is made (its speed, not its answers, is what counts).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from pomona.data.frame import RGBDFrame
from pomona.data.synthetic.dataset import generate_scene
from pomona.predict import JsonLinesWriter, load_predictor, stream_predict
from pomona.sources import open_source
from pomona.sources.recording import write_realsense_recording

DEMO_MODEL = Path(__file__).resolve().parents[1] / "src" / "pomona" / "resources" / "demo_model.pt"


def _model(path: str | None, folder: Path) -> tuple[str, str]:
    if path:
        return path, f"checkpoint {path}"
    if DEMO_MODEL.is_file():
        return str(DEMO_MODEL), "the demo model"
    from pomona.engine.checkpoint import save_checkpoint
    from pomona.models import build_model

    torch.manual_seed(0)
    ckpt = save_checkpoint(folder / "tiny.pt", build_model("solov2_tiny", num_classes=1), model_name="solov2_tiny",
                           model_kwargs={"num_classes": 1})
    return str(ckpt), "an untrained solov2_tiny (no demo model in src/pomona/resources)"


def _read_only(recording: Path) -> tuple[float, int]:
    start = time.perf_counter()
    with open_source(recording) as source:
        count = sum(1 for _ in source)
    return time.perf_counter() - start, count


def _end_to_end(recording: Path, predictor, out: Path) -> dict:
    start = time.perf_counter()  # like the peer, from opening the recording to closing it
    with open_source(recording) as source, JsonLinesWriter(out) as writer:
        report = stream_predict(source, writer, predictor, progress=False)
    report["total_s"] = time.perf_counter() - start
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="checkpoint (default: the demo model, else an untrained solov2_tiny)")
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--score-threshold", type=float, default=0.3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        recording = folder / "scene.db3"
        scenes = (generate_scene(i, seed=0, size=(640, 480)) for i in range(args.frames))
        frames = (RGBDFrame(s.image, s.depth, s.intrinsics, timestamp=i / 30) for i, s in enumerate(scenes))
        write_realsense_recording(recording, frames, depth_scale=0.001)
        ckpt, what = _model(args.model, folder)
        predictor = load_predictor(ckpt, score_threshold=args.score_threshold)
        print(f"{args.frames} frames 640x480, {os.path.getsize(recording) / 1e6:.1f} MB recording; model: {what}; "
              f"torch threads {args.threads}")
        _read_only(recording)  # warm-up: librealsense start-up, file cache
        reads = [_read_only(recording) for _ in range(args.repeats)]
        runs = [_end_to_end(recording, predictor, folder / "out.jsonl") for _ in range(args.repeats)]
    read_s = statistics.median(t for t, _ in reads)
    count = reads[0][1]
    wall = statistics.median(r["total_s"] for r in runs)
    split = {k: statistics.median(r["time_s"][k] for r in runs) for k in ("model", "localize", "io")}
    frames_done = runs[0]["frames"]
    print(f"read only (I/O peer): {count / read_s:7.2f} frames/s  ({1e3 * read_s / count:.1f} ms/frame)")
    print(f"end to end          : {frames_done / wall:7.2f} frames/s  ({1e3 * wall / frames_done:.1f} ms/frame)")
    for key, label in (("model", "model (forward + post-processing)"), ("localize", "localization"),
                       ("io", "I/O (read + align + write JSON line)")):
        print(f"  {label:44s} {1e3 * split[key] / frames_done:8.1f} ms/frame  {100 * split[key] / wall:5.1f} %")
    rest = wall - sum(split.values())
    print(f"  {'open + close (pipeline start, end of file)':44s} {1e3 * rest / frames_done:8.1f} ms/frame  "
          f"{100 * rest / wall:5.1f} %")
    print(f"end to end / read only time: {wall / read_s:.1f}x (median of {args.repeats})")


if __name__ == "__main__":
    main()
