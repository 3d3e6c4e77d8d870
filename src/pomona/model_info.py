"""What a model is and what it costs: its role, parameters, FLOPs, latency (``pomona model list/info``).

An application module (nothing in the library imports it): the CLI verb ``pomona model`` prints
what :func:`model_info` returns, and ``benchmarks/bench_model.py`` uses the same counters.

FLOPs are counted by :func:`pomona.engine.flops.count_flops` (torch's ``FlopCounterMode``: 2 x
multiply-adds of convolutions and matrix products), the counter evaluation and the benchmark use;
MACs = FLOPs / 2 are printed beside it (mmcv-style counters, which many papers use, report MACs
under the name "FLOPs").
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import torch
import torch.nn as nn

from pomona.engine.flops import FLOP_COUNTER, count_flops as count_call_flops
from pomona.errors import ConfigError

__all__ = ["parse_size", "count_params", "count_flops", "measure_latency", "model_info", "resized_size",
           "ROLES", "MODEL_ROLES", "model_catalog"]

#: The groups ``pomona model list`` sorts the registered models into, in its order: role -> heading.
ROLES: Dict[str, str] = {
    "paper": "the paper's model (the segmentation paper's improved SOLOv2)",
    "default": "the default edge model (the built-in weights of pomona demo and pomona predict are this model)",
    "edge": "the default edge design: pomona's SOLOv2 built for CPUs (no built-in weights yet: train it with a recipe)",
    "ablation": "the segmentation paper's ablation rows (Table 3)",
    "baseline": "baselines: the models the two papers compare against, and detection peers",
    "variant": "other CPU / edge variants",
    "test": "for tests and smoke runs only",
}
#: The role of each model pomona ships; a model not named here is a "test" model when its name ends
#: in ``_tiny``, else a "variant".
MODEL_ROLES: Dict[str, str] = {
    "solov2_effv2s_att": "paper",
    "solov2_lite0_att": "default",
    "solov2_edge_p34_slim": "edge",
    **dict.fromkeys(("solov2_edge_p34", "solov2_edge_p34_att", "solov2_edge_p345"), "variant"),
    **dict.fromkeys(("solov2_effv2s", "solov2_effv2s_att_mask", "solov2_effv2s_att_kernel"), "ablation"),
    **dict.fromkeys(("solov2_r50", "mask_rcnn_r50_fpn", "mask_scoring_rcnn_r50_fpn", "yolact_r50_fpn",
                     "faster_rcnn_vgg16", "faster_rcnn_zf", "faster_rcnn_r50_fpn", "faster_rcnn_lite0_fpn"),
                    "baseline"),
}


def parse_size(text: str) -> Tuple[int, int]:
    """``"WxH"`` -> ``(H, W)``."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"input size must look like WIDTHxHEIGHT (e.g. 640x480), got {text!r}", "--input")
    if width < 32 or height < 32:
        raise ConfigError(f"input size must be at least 32x32, got {text!r}", "--input")
    return height, width


def count_params(model: nn.Module) -> Dict[str, int]:
    """Total and trainable parameters, plus one entry per top-level part of a ``network`` (SOLOv2,
    YOLACT) and SOLOv2's kernel and category branches."""
    counts = {"total": sum(p.numel() for p in model.parameters()),
              "trainable": sum(p.numel() for p in model.parameters() if p.requires_grad)}
    network = getattr(model, "network", None)
    if network is not None:
        for name, part in network.named_children():
            counts[name] = sum(p.numel() for p in part.parameters())
        head = network.head
        if not hasattr(head, "kernel_tower"):  # not SOLOv2's two-branch head
            return counts
        counts["head.kernel_branch"] = sum(p.numel() for m in (head.kernel_tower, head.kernel_out) for p in m.parameters())
        counts["head.category_branch"] = sum(p.numel() for m in (head.cate_tower, head.cate_out) for p in m.parameters())
    return counts


def _padded(size: Tuple[int, int], divisor: int) -> Tuple[int, int]:
    return tuple(-(-v // divisor) * divisor for v in size)  # type: ignore[return-value]


def _forward_fn(model: nn.Module, size: Tuple[int, int], resize: bool = False):
    """A no-argument callable running the model's network once at ``size`` (H, W); ``resize``:
    ``size`` is the frame, resized by the model's transform first (its input size)."""
    network = getattr(model, "network", None)
    if network is not None:  # SOLOv2: the exportable network on the padded input, no post-processing
        if resize:
            size = resized_size(model, size)
        x = torch.zeros(1, 3, *_padded(size, network.backbone.size_divisibility))
        return lambda: network(x)
    # Other detectors (torchvision R-CNNs): the whole eval forward on one image of that size,
    # with the transform's resize set so that the image keeps its size (unless ``resize``).
    transform = getattr(model, "transform", None)
    if transform is not None and hasattr(transform, "min_size") and not resize:
        transform.min_size, transform.max_size = (min(size),), max(size)
    image = [torch.rand(3, *size)]
    return lambda: model(image)


def resized_size(model: nn.Module, size: Tuple[int, int]) -> Tuple[int, int]:
    """(H, W) the model's transform resizes a ``size`` frame to (before padding)."""
    model.eval()
    with torch.no_grad():
        image_list, _ = model.transform([torch.zeros(3, *size)])
    return tuple(int(v) for v in image_list.image_sizes[0])  # type: ignore[return-value]


def count_flops(model: nn.Module, size: Tuple[int, int], resize: bool = False) -> int:
    """FLOPs (2 x MACs of convs/matmuls) of one forward at ``size`` (H, W) (``resize``: of a ``size``
    frame resized by the model's transform)."""
    model.eval()
    return count_call_flops(_forward_fn(model, size, resize))


def measure_latency(model: nn.Module, size: Tuple[int, int], *, repeats: int = 5, warmup: int = 2,
                    resize: bool = False) -> List[float]:
    """Seconds per forward (after ``warmup`` runs), one entry per repeat."""
    model.eval()
    fn = _forward_fn(model, size, resize)
    times = []
    with torch.no_grad():
        for index in range(warmup + repeats):
            start = time.perf_counter()
            fn()
            if index >= warmup:
                times.append(time.perf_counter() - start)
    return times


def _summary(doc: Optional[str], limit: int = 110) -> str:
    """The first sentence of a builder's docstring as plain text (no reST markup)."""
    import re

    paragraph = " ".join(line.strip() for line in (doc or "").strip().split("\n\n")[0].splitlines())
    paragraph = re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", paragraph).replace("``", "")
    sentence = re.split(r"(?<=\.)\s", paragraph, maxsplit=1)[0]
    return sentence if len(sentence) <= limit else sentence[: limit - 3].rstrip() + "..."


def model_catalog() -> List[Dict[str, str]]:
    """Every registered model with its role (:data:`ROLES`) and one line from its builder, in the order
    of :data:`ROLES` (then by name)."""
    from pomona.models import get_builder, list_models

    def role(name: str) -> str:
        return MODEL_ROLES.get(name) or ("test" if name.endswith("_tiny") else "variant")

    order = list(ROLES)
    entries = [{"name": n, "role": role(n), "summary": _summary(get_builder(n).__doc__)} for n in list_models()]
    return sorted(entries, key=lambda e: (order.index(e["role"]), e["name"]))


def _is_checkpoint(name: str) -> bool:
    return Path(name).suffix.lower() in (".pt", ".pth", ".ckpt")


def model_info(name: str, size: Tuple[int, int], *, num_classes: int = 1, latency: bool = True,
               repeats: int = 5, threads: int = 2, input_size: Optional[Tuple[int, int]] = None) -> dict:
    """Parameters, FLOPs and latency of a registered model, or of the model in a checkpoint file.

    Without ``input_size`` and for a model name, ``size`` (H, W) is the network input; with
    ``input_size`` ``(min_size, max_size)`` or a checkpoint, ``size`` is a frame, resized as the
    model resizes it (at its input size: the flag's, else the checkpoint's).
    """
    from pomona.engine.checkpoint import load_checkpoint, model_from_checkpoint
    from pomona.engine.input_size import input_size_of, set_input_size
    from pomona.models import build_model

    torch.set_num_threads(threads)
    if _is_checkpoint(name):
        data = load_checkpoint(name)
        model = model_from_checkpoint(data, name)
        model_name, source = data.get("model_name"), "the checkpoint"
        num_classes = int((data.get("model_kwargs") or {}).get("num_classes", num_classes))
    else:
        model = build_model(name, num_classes=num_classes)
        model_name, source = name, "the model's defaults"
    if input_size is not None:
        set_input_size(model, *input_size)
        source = "--input-size"
    resize = source != "the model's defaults"
    runs_at = input_size_of(model)
    flops = count_flops(model, size, resize)
    info = {
        "model": model_name,
        **({"checkpoint": name} if _is_checkpoint(name) else {}),
        "num_classes": num_classes,
        "input": {"width": size[1], "height": size[0]},
        "input_size": None if runs_at is None else {**runs_at, "source": source},
        "params": count_params(model),
        "flops": flops,
        "gflops": round(flops / 1e9, 2),
        "gmacs": round(flops / 2e9, 2),
        "flop_counter": FLOP_COUNTER,
    }
    network = getattr(model, "network", None)
    if network is not None:
        padded = _padded(resized_size(model, size) if resize else size, network.backbone.size_divisibility)
        info["network_input"] = {"width": padded[1], "height": padded[0]}
        info["measured"] = "network forward (backbone, neck, heads), no pre/post-processing"
    else:
        info["measured"] = "full eval forward (transform, network, post-processing; random weights)"
    if latency:
        times = measure_latency(model, size, repeats=repeats, resize=resize)
        info["latency_s"] = {"median": round(statistics.median(times), 4), "min": round(min(times), 4),
                             "repeats": repeats, "warmup": 2, "threads": threads}
    return info
