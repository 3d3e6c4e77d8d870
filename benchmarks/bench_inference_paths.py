"""A/B of the pieces of pomona's fast CPU path, each against the path without it, in one process.

    python benchmarks/bench_inference_paths.py           # edge model at 640x480 and 320x240, the paper model
    python benchmarks/bench_inference_paths.py --models solov2_lite0_att@320x240 --repeats 30

Prints, with medians of ``--repeats`` interleaved runs (A, B, A, B, ...) after warm-up:
* network forward of the fast path (bf16, channels_last, fused BN + activations, rewrites) against the
  same path with one piece taken out: conv+activation fusion, the rewrites, the whole-network bf16
  cast (autocast over fp32 weights instead), channels_last;
* post-processing of the built-in demo model on synthetic 640x480 frames: full-size mask pasting
  (the reference) against box-only pasting, with the number of detections;
* GroupNorm in bf16 on channels_last against NCHW for the head's grid sizes;
* how many SOLOv2 grid cells the trained demo model sends to Matrix NMS per apple (the benchmark's
  ``CANDIDATES_PER_DETECTION``).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn as nn

from pomona.data.synthetic import SyntheticDataset
from pomona.resources import builtin_model_path as demo_checkpoint_path
from pomona.engine.checkpoint import load_model
from pomona.inference import InferenceConfig, prepare_inference
from pomona.bench import build_pomona_model
from pomona.inference.fusion import FusedConvAct
from pomona.models.solov2.postprocess import point_nms


def interleaved(fns, repeats, warmup=3):
    """Median ms of each callable, run in turn so drift on a shared machine hits all alike."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) * 1e3 for k, v in times.items()}


def undo_activation_fusion(network: nn.Module) -> int:
    undone = 0
    for module in network.modules():
        if not isinstance(module, nn.Sequential):
            continue
        names = list(module._modules)
        for i, name in enumerate(names):
            fused = module._modules[name]
            if isinstance(fused, FusedConvAct):
                module._modules[name] = fused.conv
                slot = next(n for n in names[i + 1:] if isinstance(module._modules[n], nn.Identity))
                module._modules[slot] = fused.act
                undone += 1
    return undone


def network_ab(spec: str, repeats: int) -> None:
    model = build_pomona_model(spec, (640, 480), 30)
    image = torch.rand(3, 480, 640)
    fast = prepare_inference(model, InferenceConfig())
    no_act = prepare_inference(model, InferenceConfig())
    undone = undo_activation_fusion(no_act.network)
    no_rewrite = prepare_inference(model, InferenceConfig(rewrite=False))
    fp32_weights = prepare_inference(model, InferenceConfig(precision="fp32"))
    no_cl = prepare_inference(model, InferenceConfig(channels_last=False))
    x, _, _ = fast.preprocess([image])
    x32, _, _ = fp32_weights.preprocess([image])
    xn, _, _ = no_cl.preprocess([image])

    def autocast():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            fp32_weights.run_network(x32)

    ms = interleaved({
        "fast path": lambda: fast.run_network(x),
        f"without conv+activation fusion ({undone} convs)": lambda: no_act.run_network(x),
        "without the rewrites": lambda: no_rewrite.run_network(x),
        "autocast over fp32 weights instead of the bf16 cast": autocast,
        "without channels_last": lambda: no_cl.run_network(xn),
    }, repeats)
    print(f"\n{spec}: network forward, ms (median of {repeats}, {torch.get_num_threads()} threads)")
    for name, value in ms.items():
        print(f"  {name:<52} {value:8.1f}  ({value / ms['fast path']:.2f}x the fast path)")


def postprocess_ab(repeats: int) -> None:
    model = load_model(demo_checkpoint_path())
    model.transform.min_size, model.transform.max_size = (480,), 640  # the frame's native size
    images = [torch.from_numpy(s.image).permute(2, 0, 1).float() / 255 for s in SyntheticDataset(3, seed=5, size=(640, 480))]
    full = prepare_inference(model, InferenceConfig(fast_postprocess=False))
    box = prepare_inference(model, InferenceConfig())
    print("\nbuilt-in demo model at 640x480: post-processing ms (full-size paste -> box paste)")
    for i, image in enumerate(images):
        x, sizes, originals = box.preprocess([image])
        outputs = box.run_network(x)
        count = len(box.postprocess(outputs, tuple(x.shape[-2:]), sizes, originals)[0]["scores"])
        ms = interleaved({
            "full": lambda: full.postprocess(outputs, tuple(x.shape[-2:]), sizes, originals),
            "box": lambda: box.postprocess(outputs, tuple(x.shape[-2:]), sizes, originals),
        }, repeats)
        print(f"  frame {i}: {count} detections: {ms['full']:.1f} -> {ms['box']:.1f}")


def group_norm_ab(repeats: int) -> None:
    print("\nGroupNorm(32) in bf16, us: channels_last -> NCHW")
    for channels in (128, 256, 512):
        for side in (40, 24, 12):
            norm = nn.GroupNorm(32, channels).to(torch.bfloat16)
            x = torch.randn(1, channels, side, side).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
            xc = x.contiguous()
            with torch.inference_mode():
                ms = interleaved({"cl": lambda: norm(x), "nchw": lambda: norm(xc)}, repeats * 5)
            print(f"  {channels:>3} x {side:>2} x {side:<2}: {ms['cl'] * 1e3:7.0f} -> {ms['nchw'] * 1e3:7.0f}")


def candidates() -> None:
    model = load_model(demo_checkpoint_path())
    model.transform.min_size, model.transform.max_size = (480,), 640
    print("\nbuilt-in demo model at 640x480: grid cells above the 0.1 score threshold (Matrix NMS candidates)")
    for sample in SyntheticDataset(4, seed=5, size=(640, 480)):
        image = torch.from_numpy(sample.image).permute(2, 0, 1).float() / 255
        with torch.inference_mode():
            images, _ = model.transform([image])
            cate, _, _ = model.network(images.tensors)
        count = sum(int((point_nms(level.sigmoid()) > model.test_cfg.score_thr).sum()) for level in cate)
        print(f"  {len(sample.instances):>3} apples: {count:>4} candidates ({count / max(len(sample.instances), 1):.1f} per apple)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", nargs="+", default=["solov2_lite0_att", "solov2_lite0_att@320x240", "solov2_effv2s_att"])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    for spec in args.models:
        network_ab(spec, args.repeats)
    postprocess_ab(max(args.repeats // 2, 3))
    group_norm_ab(args.repeats)
    candidates()


if __name__ == "__main__":
    main()
