"""SOLOv2 post-processing settings and test input sizes on AppleBBCH81 val, for one checkpoint.

    python benchmarks/bench_postprocess_val.py runs/demo_512/checkpoint_last.pt --sizes 512 \
        --cfg '{"mask_thr": 0.4}' --cfg '{"sigma": 1.0}' --cfg '{"kernel": "linear"}'
    python benchmarks/bench_postprocess_val.py runs/demo_512/checkpoint_last.pt --sizes 448,576
    python benchmarks/bench_postprocess_val.py runs/demo_640/checkpoint_last.pt --sizes 640,704 \
        --data data/applebbch76/val.json --limit 200   # sizes on a set no run was tuned on

For every input size the network runs once per val crop; its raw outputs are cached, so each
post-processing setting (``--cfg``: fields of :class:`PostprocessConfig` over the checkpoint's own
test settings) costs only the post-processing and the pycocotools evaluation. Prints one JSON line per
(size, setting) with box AP / AP50 / AP75 / AP small / AR100. This is a check of how much the test-time
settings matter, not a tuning tool: the val set is the one the model's targets are stated on.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "src"))

from pomona.engine.checkpoint import load_model  # noqa: E402
from pomona.engine.data import build_dataset  # noqa: E402
from pomona.engine.evaluate import evaluate  # noqa: E402
from pomona.engine.input_size import set_input_size  # noqa: E402
from pomona.experiments.real_data import default_shared_data  # noqa: E402


class CachedNetwork(torch.nn.Module):
    """The model's network, run once per distinct input tensor (keyed by shape and two sums)."""

    def __init__(self, network: torch.nn.Module):
        super().__init__()
        self.network = network
        self.cache: dict = {}

    def __getattr__(self, name: str):  # the model reads the head's attributes through its network
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(self._modules["network"], name)

    def forward(self, x: torch.Tensor):
        key = (tuple(x.shape), round(float(x.double().sum()), 3), round(float(x[..., ::5, ::3].double().abs().sum()), 3))
        if key not in self.cache:
            with torch.no_grad():
                self.cache[key] = self.network(x)
        return self.cache[key]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--sizes", default="512", help="comma-separated network input sizes (square)")
    parser.add_argument("--cfg", action="append", default=[], help="JSON object of PostprocessConfig fields")
    parser.add_argument("--data", default=None, help="AppleBBCH81 val.json (default: ../shared/data's)")
    parser.add_argument("--limit", type=int, default=None, help="score a random subset of this many images")
    parser.add_argument("--subset-seed", type=int, default=0, help="seed of that subset")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    path = args.data or str(default_shared_data() / "applebbch81" / "val.json")
    spec = {"source": "folder", "path": path, "kwargs": {}}
    if args.limit is not None:
        spec.update(limit=args.limit, subset_seed=args.subset_seed)
    data = build_dataset(spec, "--data")
    model = load_model(args.checkpoint)
    base = model.test_cfg
    model.network = CachedNetwork(model.network)
    settings = [{}] + [json.loads(c) for c in args.cfg]
    for size in (int(s) for s in args.sizes.split(",")):
        set_input_size(model, size, size)
        model.network.cache.clear()  # outputs of one size are not reused at the next; keeps memory to one size
        for setting in settings:
            model.test_cfg = dataclasses.replace(base, **setting)
            box = evaluate(model, data, flops=False, max_overlays=0)["bbox"]
            print(json.dumps({"size": size, "setting": setting, **{k: round(box[k], 4) for k in
                              ("AP", "AP50", "AP75", "AP_small", "AR100")}}), flush=True)


if __name__ == "__main__":
    main()
