"""Params, FLOPs and network latency of SOLOv2 variants against a peer measured in the same run.

    python benchmarks/bench_model.py --models solov2_r50 solov2_effv2s_att --sizes 640x480 1333x800
    python benchmarks/bench_model.py --models solov2_r18_lite solov2_mbv3_att --sizes 640x480 --peer mask_rcnn_r50_fpn

FLOPs: pomona.engine.flops (torch's FlopCounterMode, 2 x multiply-adds of convs/matmuls). Latency: median of
``--repeats`` network forwards after 2 warm-up runs, ``--threads`` torch threads (SOLOv2:
backbone+neck+heads on the padded input, no post-processing; the peer's figure is its full eval
forward). Ratios are against the peer (``--peer``, default the first model) at the same size.
Also prints the Att-Block's strip-attention cost per branch (params and FLOPs).
"""

from __future__ import annotations

import argparse
import statistics

import torch

from pomona.engine.flops import count_flops
from pomona.model_info import count_flops as model_flops, measure_latency, parse_size
from pomona.models import build_model
from pomona.models.attention import StripSpatialAttention


def _attention_cost(model, size):
    """Params and FLOPs of the StripSpatialAttention modules alone, per branch."""
    network = model.network
    rows = {}
    for branch_name, branch in (("mask_feature", network.mask_branch), ("kernel", network.head.kernel_tower)):
        modules = [m for m in branch.modules() if isinstance(m, StripSpatialAttention)]
        if not modules:
            continue
        params = sum(p.numel() for m in modules for p in m.parameters())
        flops = [0]
        hooks = []

        def hook(module, inputs, output, flops=flops):
            flops[0] += count_flops(lambda: module.attention_map(inputs[0]))

        for m in modules:
            hooks.append(m.register_forward_hook(hook))
        pad = [-(-v // 32) * 32 for v in size]
        with torch.no_grad():
            network(torch.zeros(1, 3, *pad))
        for h in hooks:
            h.remove()
        rows[branch_name] = (len(modules), params, flops[0])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", nargs="+", default=["solov2_r50", "solov2_effv2s", "solov2_effv2s_att"])
    parser.add_argument("--sizes", nargs="+", default=["640x480"], help="WIDTHxHEIGHT")
    parser.add_argument("--peer", default=None, help="model the ratios refer to (default: the first)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-latency", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    names = list(dict.fromkeys(([args.peer] if args.peer else []) + args.models))
    peer = names[0]
    print(f"threads={args.threads}  FLOPs = 2 x MACs (torch FlopCounterMode)  peer={peer}")
    print(f"{'model':<26}{'size':>10}{'params M':>10}{'GFLOPs':>9}{'GMACs':>8}{'median s':>10}{'x peer':>8}")
    for size_text in args.sizes:
        size = parse_size(size_text)
        peer_time = None
        for name in names:
            torch.manual_seed(0)
            model = build_model(name).eval()
            params = sum(p.numel() for p in model.parameters()) / 1e6
            flops = model_flops(model, size)
            median = float("nan")
            if not args.no_latency:
                median = statistics.median(measure_latency(model, size, repeats=args.repeats))
                peer_time = median if name == peer else peer_time
            ratio = median / peer_time if peer_time else float("nan")
            print(f"{name:<26}{size_text:>10}{params:>10.3f}{flops / 1e9:>9.1f}{flops / 2e9:>8.1f}"
                  f"{median:>10.3f}{ratio:>8.2f}")
            if hasattr(model, "network"):
                for branch, (count, aparams, aflops) in _attention_cost(model, size).items():
                    print(f"    strip attention in {branch} branch: {count} modules, {aparams} params, "
                          f"{aflops / 1e6:.2f} MFLOPs")


if __name__ == "__main__":
    main()
