"""A/B of the pieces of pomona's fast CPU path, each against the path without it, in one process.

    python benchmarks/bench_inference_paths.py           # edge model at 640x480 and 320x240, the paper model
    python benchmarks/bench_inference_paths.py --models solov2_lite0_att@320x240 --repeats 30
    python benchmarks/bench_inference_paths.py --models solov2_edge_p34_slim solov2_edge_p34_slim@320x240

Prints, with medians of ``--repeats`` interleaved runs (A, B, A, B, ...) after warm-up:
* network forward of the fast path (bf16, channels_last, fused BN + activations, rewrites, channel
  groups where the wide tensor is large) against the same path with one piece taken out: conv+activation
  fusion, the rewrites, the whole-network bf16 cast (autocast over fp32 weights instead), channels_last,
  the channel groups; and with the channel groups at every size;
* the eager forward's transient memory at 1280x720 with and without the channel groups;
* on OpenVINO (where installed), the runner's graph (mask features out channels last) against the same
  graph with them out NCHW, and OpenVINO's own per-node-type profile of the runner's graph;
* post-processing of the built-in demo model on synthetic 640x480 frames: full-size mask pasting
  (the reference) against box-only pasting, with the number of detections;
* GroupNorm in bf16 on channels_last against NCHW for the head's grid sizes;
* how many SOLOv2 grid cells the trained demo model sends to Matrix NMS per apple (the benchmark's
  ``CANDIDATES_PER_DETECTION``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

import torch
import torch.nn as nn

from pomona.data.synthetic import SyntheticDataset
from pomona.resources import builtin_model_path as demo_checkpoint_path
from pomona.engine.checkpoint import load_model
from pomona.inference import InferenceConfig, prepare_inference
from pomona.bench import build_pomona_model
from pomona.bench.common import _has_openvino
from pomona.bench.memory import _peak_rss_mb, _reset_peak_rss
from pomona.inference.fusion import FusedConvAct
from pomona.models.channel_groups import ChannelGroupedMBConv
from pomona.models.export import open_session
from pomona.models.solov2.postprocess import point_nms
from pomona.utils.memory import release_free_heap


def interleaved(fns, repeats, warmup=3):
    """Median ms of each callable, run in turn so drift on a shared machine hits all alike (the order
    reversed every other round, so no callable always runs after the same one)."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {k: [] for k in fns}
    for i in range(repeats):
        for k, fn in (fns.items() if i % 2 == 0 else reversed(list(fns.items()))):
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


def in_turn_alone(fns, repeats, rounds=3, warmup=3):
    """Median ms of each callable timed on its own, ``repeats`` calls in a row, the callables taking
    turns for ``rounds`` rounds (median of the rounds' medians): how one runner in a loop behaves.
    Round-robin timing of many runners (:func:`interleaved`) measures something else for eager
    networks with many convs: with seven runners in turn the fast path took 40 ms instead of 28."""
    times = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            for _ in range(warmup):
                fn()
            runs = []
            for _ in range(repeats):
                t = time.perf_counter()
                fn()
                runs.append(time.perf_counter() - t)
            times[k].append(statistics.median(runs) * 1e3)
    return {k: statistics.median(v) for k, v in times.items()}


def undo_channel_groups(network: nn.Module) -> int:
    """Put back the block every :class:`ChannelGroupedMBConv` keeps (its convs as the runner fused them)."""
    undone = 0
    for module in list(network.modules()):
        for name, child in list(module.named_children()):
            if isinstance(child, ChannelGroupedMBConv):
                setattr(module, name, child.whole)
                undone += 1
    return undone


def groups_at_every_size(network: nn.Module) -> int:
    grouped = [m for m in network.modules() if isinstance(m, ChannelGroupedMBConv)]
    for module in grouped:
        module.min_bytes = 0
    return len(grouped)


def network_ab(spec: str, repeats: int) -> None:
    model = build_pomona_model(spec, (640, 480), 30)
    image = torch.rand(3, 480, 640)
    fast = prepare_inference(model, InferenceConfig())
    no_act = prepare_inference(model, InferenceConfig())
    undone = undo_activation_fusion(no_act.network)
    no_rewrite = prepare_inference(model, InferenceConfig(rewrite=False))
    fp32_weights = prepare_inference(model, InferenceConfig(precision="fp32"))
    no_cl = prepare_inference(model, InferenceConfig(channels_last=False))
    no_groups = prepare_inference(model, InferenceConfig())
    ungrouped = undo_channel_groups(no_groups.network)
    all_groups = prepare_inference(model, InferenceConfig())
    groups_at_every_size(all_groups.network)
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
    groups = in_turn_alone({
        "fast path": lambda: fast.run_network(x),
        f"without the channel groups ({ungrouped} blocks)": lambda: no_groups.run_network(x),
        "with the channel groups at every size": lambda: all_groups.run_network(x),
    }, repeats)
    print(f"  each alone, {repeats} forwards in a row, 3 rounds:")
    for name, value in groups.items():
        print(f"  {name:<52} {value:8.1f}  ({value / groups['fast path']:.2f}x the fast path)")
    fresh = {grouped: fresh_process_forward_ms(spec, grouped, repeats) for grouped in (True, False)}
    print(f"  in a fresh process each (glibc's allocator as a robot process starts), {repeats} forwards:")
    print(f"  {'fast path':<52} {fresh[True]:8.1f}")
    print(f"  {'without the channel groups':<52} {fresh[False]:8.1f}  ({fresh[False] / fresh[True]:.2f}x the fast path)")


def _forward_ms(spec: str, grouped: bool, repeats: int) -> float:
    model = build_pomona_model(spec, (640, 480), 30)
    runner = prepare_inference(model, InferenceConfig())
    if not grouped:
        undo_channel_groups(runner.network)
    x, _, _ = runner.preprocess([torch.rand(3, 480, 640)])
    return in_turn_alone({"run": lambda: runner.run_network(x)}, repeats)["run"]


def fresh_process_forward_ms(spec: str, grouped: bool, repeats: int) -> float:
    """:func:`_forward_ms` in a new Python process: whether a large tensor comes from glibc's heap
    or from a fresh mmap (faulted in again on every forward) depends on the process's history."""
    code = (f"import sys, torch; sys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r}); "
            f"torch.set_num_threads({torch.get_num_threads()}); import bench_inference_paths as b; "
            f"print(b._forward_ms({spec!r}, {grouped!r}, {repeats!r}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return float(out.strip().splitlines()[-1])


def forward_memory_ab(spec: str = "solov2_edge_p34_slim", size=(1280, 720)) -> None:
    """Resident high-water mark of one eager forward over the memory before it (MB), with and without
    the channel groups, each measured after a warm-up forward with the freed heap given back."""
    model = build_pomona_model(spec, size, 30)
    grouped = prepare_inference(model, InferenceConfig())
    plain = prepare_inference(model, InferenceConfig())
    undo_channel_groups(plain.network)
    x, _, _ = grouped.preprocess([torch.rand(3, size[1], size[0])])
    print(f"\n{spec} at {size[0]}x{size[1]}: eager forward's transient resident memory, MB")
    for name, runner in (("without the channel groups", plain), ("with them", grouped)):
        runner.run_network(x)
        release_free_heap()
        with open("/proc/self/statm") as fh:
            before = int(fh.read().split()[1]) * 4096 / 2**20
        if not _reset_peak_rss():
            print("  (needs Linux's /proc/self/clear_refs)")
            return
        runner.run_network(x)
        print(f"  {name:<28} {_peak_rss_mb() - before:6.1f}")


def openvino_ab(spec: str, repeats: int) -> None:
    """The runner's OpenVINO graph (mask features out channels last) against the same network with
    them out NCHW, interleaved; then OpenVINO's time per node type (PERF_COUNT) for the runner's graph."""
    import openvino as ov

    model = build_pomona_model(spec, (640, 480), 30)
    runner = prepare_inference(model, InferenceConfig(backend="openvino"))
    x, _, _ = runner.preprocess([torch.rand(3, 480, 640)])
    batch = x.float().contiguous().numpy()
    nhwc = runner._onnx_bytes(tuple(x.shape))

    class NCHWOutputs(nn.Module):  # the graph's outputs as files exported before the layout was stored
        def __init__(self, network):
            super().__init__()
            self.network = network

        def forward(self, images):
            cate_logits, kernels, mask_feats = self.network(images)
            return (*cate_logits, *kernels, mask_feats)

    import io
    import warnings

    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(NCHWOutputs(runner.network).eval(), (x.float(),), buffer, input_names=["images"],
                          opset_version=17, dynamo=False)
    precision, threads = runner.precision, torch.get_num_threads()
    runs = {"mask features channels last": open_session(nhwc, "openvino", precision, threads),
            "mask features NCHW": open_session(buffer.getvalue(), "openvino", precision, threads)}
    ms = interleaved({k: (lambda run=run: run(batch)) for k, run in runs.items()}, repeats * 2)
    print(f"\n{spec}: OpenVINO {precision} forward, ms (median of {repeats * 2})")
    for name, value in ms.items():
        print(f"  {name:<52} {value:8.1f}")
    import os
    import tempfile

    core = ov.Core()
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "network.onnx")
        with open(path, "wb") as fh:
            fh.write(nhwc)
        compiled = core.compile_model(core.read_model(path), "CPU", {
            "INFERENCE_PRECISION_HINT": "bf16" if precision == "bf16" else "f32", "INFERENCE_NUM_THREADS": threads,
            "PERFORMANCE_HINT": "LATENCY", "PERF_COUNT": True})
    request = compiled.create_infer_request()
    by_type: dict = {}
    for i in range(repeats + 3):
        request.infer({"images": batch})
        if i >= 3:
            for node in request.profiling_info:
                key = f"{node.node_type} ({node.exec_type})"
                by_type[key] = by_type.get(key, 0.0) + node.real_time.total_seconds() * 1e3 / repeats
    print(f"  OpenVINO's profile of that graph, ms per forward by node type (mean of {repeats}):")
    for key, value in sorted(by_type.items(), key=lambda kv: -kv[1])[:6]:
        print(f"    {key:<50} {value:6.2f}")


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
    forward_memory_ab()
    if _has_openvino():
        for spec in args.models:
            openvino_ab(spec, args.repeats)
    postprocess_ab(max(args.repeats // 2, 3))
    group_norm_ab(args.repeats)
    candidates()


if __name__ == "__main__":
    main()
