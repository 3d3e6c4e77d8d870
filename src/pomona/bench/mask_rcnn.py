"""The Mask R-CNN R50-FPN peer (torchvision's model, random weights), timed on every CPU path installed.

Paths, each a candidate for the row's ``model`` stage, the fastest winning (as for pomona's own rows):

* ``fp32 eager`` and, where the CPU has bf16 units, ``bf16+cl/eager (autocast)``: PyTorch;
* ``fp32/onnxruntime`` and ``fp32/openvino`` (``bf16/openvino`` on CPUs with bf16 units): the
  network exported to ONNX by :func:`export_mask_rcnn` and run by :func:`pomona.models.export.open_session`,
  the reader pomona's own exported paths use.

What the exported graph holds (:class:`MaskRCNNNetwork`) is exactly what the eager ``model`` stage
times, so the stages compare one to one across paths and with the other rows:

* **in the graph**: the ResNet-50 + FPN backbone; the RPN (anchors, objectness top-k per level, box
  decoding, clipping, small-box removal, NMS); the ROI heads (MultiScaleRoIAlign, the two-layer box
  head, box decoding, score threshold, batched NMS, the top ``detections``), the mask RoIAlign, the
  mask head and its sigmoid: outputs ``boxes`` [N, 4] in network-input pixels, ``labels`` [N],
  ``scores`` [N] and ``masks`` [N, 1, 28, 28] probabilities, N decided in the graph;
* **outside it, in PyTorch on every path**: ``preprocess`` = ``GeneralizedRCNNTransform``
  (normalise, resize, pad to a multiple of 32) and ``postprocess`` = its ``postprocess`` (boxes
  scaled back to the frame, the 28x28 masks pasted into it by ``paste_masks_in_image``, as pomona's
  rows paste theirs outside their graphs).

The graph is exported for the run's one input size: the transform's image size (before padding) is
a constant in it, as torchvision documents for Mask R-CNN's ONNX export (opset >= 11, fixed input
size). It uses the TorchScript-based exporter (``dynamo=False``, opset 17), as pomona's own paths
do. The dynamo-based one cannot export it: it needs the ``onnxscript`` package (not a pomona
dependency), and with it (onnxscript 0.7.2, torch 2.14) ``torch.export`` stops in torchvision's
``batched_nms`` on a data-dependent shape (``GuardOnDataDependentSymNode: 4*u1 > 4000``, the
``boxes.numel() > 4000`` choice of NMS implementation on the boxes left after score filtering).
A path that cannot run (a runtime not installed, an export or conversion failure) is left out of
the timing and its reason kept in ``ModelRow.path_errors``, never skipped silently.
"""

from __future__ import annotations

import io
import warnings
from typing import Callable, Dict, List, Optional, Tuple

import torch
from torch import Tensor, nn

from pomona.engine.flops import count_flops
from pomona.bench.common import (
    BenchConfig, ModelRow, _bf16_fast, _eager_paths, _has_openvino, _masks_to_numpy, _median_ms, parse_spec,
    _to_tensor, _transformed,
)

#: the exported graph's outputs, in this order
OUTPUT_NAMES = ("boxes", "labels", "scores", "masks")
Detections = List[Dict[str, Tensor]]


def build_mask_rcnn(width: int, height: int, detections: int) -> nn.Module:
    """torchvision's Mask R-CNN R50-FPN (random weights, 2 classes) for ``width x height`` inputs,
    made to return its top ``detections`` instances (score threshold 0: equal work for every model)."""
    import torchvision

    return torchvision.models.detection.maskrcnn_resnet50_fpn(
        weights=None, weights_backbone=None, num_classes=2, min_size=min(width, height), max_size=max(width, height),
        box_score_thresh=0.0, box_detections_per_img=detections,
    ).eval()


class MaskRCNNNetwork(nn.Module):
    """A torchvision Mask R-CNN between its transform and its paste-back, for one input size:
    ``x`` [1, 3, H, W] (the transform's normalised, padded batch) -> ``(boxes, labels, scores,
    masks)`` of the one image, ``masks`` the mask head's 28x28 probabilities. The module the
    ONNX export traces; the eager paths time the same calls."""

    def __init__(self, model: nn.Module, image_size: Tuple[int, int]):
        super().__init__()
        self.model = model
        self.image_size = (int(image_size[0]), int(image_size[1]))  # (height, width) before padding

    def forward(self, x: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        from torchvision.models.detection.image_list import ImageList

        images = ImageList(x, [self.image_size])
        features = self.model.backbone(x)
        proposals, _ = self.model.rpn(images, features)
        detections, _ = self.model.roi_heads(features, proposals, images.image_sizes)
        d = detections[0]
        return d["boxes"], d["labels"], d["scores"], d["masks"]


def export_mask_rcnn(model: nn.Module, x: Tensor, image_size: Tuple[int, int]) -> bytes:
    """The ONNX graph (bytes) of :class:`MaskRCNNNetwork` for inputs shaped like ``x`` (fp32 NCHW)."""
    network = MaskRCNNNetwork(model, image_size).eval()
    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer notes on shapes that are constant at a fixed size
        torch.onnx.export(network, (x.float().contiguous(),), buffer, input_names=["images"],
                          output_names=list(OUTPUT_NAMES), opset_version=17, dynamo=False)
    return buffer.getvalue()


def exported_runner(graph: bytes, backend: str, precision: str = "fp32") -> Callable[[Tensor], Detections]:
    """``run(x) -> [{"boxes", "labels", "scores", "masks"}]`` (tensors, like the eager network's
    detections) for ``graph`` from :func:`export_mask_rcnn` on ``backend`` (onnxruntime or openvino)."""
    from pomona.models.export import open_session

    session = open_session(graph, backend, precision, torch.get_num_threads(), output_names=OUTPUT_NAMES)

    def run(x: Tensor) -> Detections:
        outs = session(x.detach().float().contiguous().numpy())
        return [{name: torch.from_numpy(out) for name, out in zip(OUTPUT_NAMES, outs)}]

    return run


def _exported_paths() -> Tuple[Dict[str, Tuple[str, str]], Dict[str, str]]:
    """``({label: (backend, precision)}, {label: why it is not tried})`` for the exported paths."""
    import importlib.util

    paths: Dict[str, Tuple[str, str]] = {}
    missing: Dict[str, str] = {}
    if importlib.util.find_spec("onnxruntime") is not None:
        paths["fp32/onnxruntime"] = ("onnxruntime", "fp32")
    else:
        missing["fp32/onnxruntime"] = "onnxruntime is not installed (pip install onnx onnxruntime)"
    precision = "bf16" if _bf16_fast() else "fp32"
    if _has_openvino():
        paths[f"{precision}/openvino"] = ("openvino", precision)
    else:
        missing[f"{precision}/openvino"] = "openvino is not installed (pip install openvino)"
    return paths, missing


def _reason(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:300]}" + ("..." if len(text) > 300 else "")


def peer_mask_rcnn(spec: str, cfg: BenchConfig, frame, localize_ms: float,
                   build: Optional[Callable[[int, int, int], nn.Module]] = None) -> ModelRow:
    """The Mask R-CNN row: every path of the module docstring timed, the fastest kept
    (``row.path``), the others' forward times in ``row.forward_ms`` and the paths that could not
    run in ``row.path_errors``. ``build(width, height, detections)`` makes the model (default
    :func:`build_mask_rcnn`)."""

    _, (width, height) = parse_spec(spec, cfg.size)
    model = (build or build_mask_rcnn)(width, height, cfg.detections)
    row = ModelRow(spec, "peer", params=sum(p.numel() for p in model.parameters()))
    image = _to_tensor(frame.rgb)
    original = [tuple(image.shape[-2:])]
    with torch.inference_mode():
        images, _ = model.transform([image])
    image_size = images.image_sizes[0]
    network = MaskRCNNNetwork(model, image_size).eval()

    def eager(x: Tensor, bf16: bool) -> Detections:
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            boxes, labels, scores, masks = network(x)
        out = {"boxes": boxes, "labels": labels, "scores": scores, "masks": masks}
        return [{k: (v.float() if v.is_floating_point() else v) for k, v in out.items()}]

    # label -> (run(x), channels_last input, dtype)
    runs: Dict[str, Tuple[Callable[[Tensor], Detections], bool, str]] = {}
    for label, (bf16, channels_last) in _eager_paths(cfg, "bf16+cl/eager (autocast)").items():
        runs[label] = (lambda x, bf16=bf16: eager(x, bf16), channels_last, "bf16" if bf16 else "fp32")
    exported, row.path_errors = _exported_paths()
    graph: Optional[bytes] = None
    if exported:
        model.to(memory_format=torch.contiguous_format)
        try:
            graph = export_mask_rcnn(model, images.tensors, image_size)
        except Exception as exc:  # recorded in the row, not raised: the other paths still time
            for label in exported:
                row.path_errors[label] = f"ONNX export failed: {_reason(exc)}"
    for label, (backend, precision) in exported.items() if graph is not None else ():
        try:
            run = exported_runner(graph, backend, precision)
            run(images.tensors)  # a runtime may only fail on its first inference
        except Exception as exc:
            row.path_errors[label] = f"{backend} could not run the exported graph: {_reason(exc)}"
            continue
        runs[label] = (run, False, precision)

    def pre(channels_last: bool):
        return _transformed(model, image, channels_last)

    results = {}
    for label, (run, channels_last, _) in runs.items():
        model.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
        x = pre(channels_last).tensors
        ms, dets = _median_ms(lambda: run(x), cfg.repeats, cfg.warmup)
        row.forward_ms[label] = ms
        results[label] = dets
    best = min(results, key=lambda k: row.forward_ms[k])
    _, channels_last, row.dtype = runs[best]
    row.path = best
    model.to(memory_format=torch.contiguous_format)
    row.gflops = count_flops(lambda: model([image])) / 1e9
    model.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    pre_ms, _ = _median_ms(lambda: pre(channels_last), cfg.repeats, cfg.warmup)
    dets = results[best]

    def post():
        with torch.inference_mode():
            out = model.transform.postprocess([dict(d) for d in dets], images.image_sizes, original)[0]
        return _masks_to_numpy(out["masks"])

    post_ms, masks = _median_ms(post, cfg.repeats, cfg.warmup)
    row.detections = len(masks)
    row.stages_ms = {"preprocess": pre_ms, "model": row.forward_ms[best], "postprocess": post_ms, "localize": localize_ms}
    return row

