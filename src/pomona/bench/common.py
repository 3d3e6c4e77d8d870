"""What every part of the benchmark shares: settings, result rows, timing and small helpers."""

from __future__ import annotations

import dataclasses
import statistics
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from pomona.errors import ConfigError

PAPER_MODEL = "solov2_effv2s_att"
#: the built-in model's architecture (the weights of ``pomona demo`` / ``predict``, trained at 640 px)
EDGE_MODEL = "solov2_lite0_att"
#: the built-in model at 320x240 network input: its fast setting (``--input-size 320``)
EDGE_SHIPPED = EDGE_MODEL + "@320x240"
#: pomona's edge design for CPUs (``pomona model list``: "the default edge design")
EDGE_DESIGN = "solov2_edge_p34_slim"
DEFAULT_MODELS = (PAPER_MODEL, "solov2_r50", EDGE_MODEL, EDGE_SHIPPED, EDGE_DESIGN, EDGE_DESIGN + "@320x240")
#: YOLOv8s-seg is not a default peer: its trained weights take over an hour to build on 2 cores
#: (``--peers ... yolov8s-seg`` adds it, and the paper model's target against it)
DEFAULT_PEERS = ("mask_rcnn_r50_fpn", "yolact_r50_fpn", "yolov8n-seg", "yolov8n-seg@320x240")
#: (ours, peer, required ratio peer_total / ours_total, required ratio peer_forward / ours_forward or
#: None): "at least this many times faster", end to end and forward alone
TARGETS = (
    (PAPER_MODEL, "mask_rcnn_r50_fpn", 3.0, None),
    (PAPER_MODEL, "yolov8s-seg", 1.0, None),
    (EDGE_MODEL, "yolov8n-seg", 1.0, None),
    (EDGE_SHIPPED, "yolov8n-seg", 1.0, None),
    (EDGE_SHIPPED, "yolov8n-seg@320x240", 1.0, None),
    # the edge design: end to end <= 0.8x YOLOv8n-seg's time, forward alone <= 1.0x, at both input sizes
    (EDGE_DESIGN, "yolov8n-seg", 1.25, 1.0),
    (EDGE_DESIGN + "@320x240", "yolov8n-seg@320x240", 1.25, 1.0),
)
#: (ours, peer, frame size): ours needs less peak resident memory than the peer at that size
MEMORY_TARGETS = ((EDGE_DESIGN, "yolov8n-seg", "1280x720"),)
PEAK_FRACTION_TARGET = 0.5
STAGES = ("preprocess", "model", "postprocess", "localize")
#: SOLOv2 grid cells that reach Matrix NMS per returned instance: the upper end of what the trained
#: demo model gives on synthetic frames (2.1-3.0 cells above the 0.1 threshold per apple at 640x480,
#: 2.6-3.7 at its 320x240 input; ``benchmarks/bench_inference_paths.py`` prints the 640x480 counts).
CANDIDATES_PER_DETECTION = 4


@dataclasses.dataclass
class BenchConfig:
    """What to measure (see the module docstring)."""

    models: Sequence[str] = DEFAULT_MODELS
    peers: Sequence[str] = DEFAULT_PEERS
    size: Tuple[int, int] = (640, 480)  # width, height of the frame and of every network input
    repeats: int = 10
    warmup: int = 2
    threads: Optional[int] = None  # None: torch's default (the machine's cores)
    detections: int = 30
    fast_only: bool = False  # skip the fp32 eager reference timing
    compile: bool = False  # also time torch.compile (slow to compile on small CPUs)
    memory_sizes: Sequence[Tuple[int, int]] = ((640, 480), (1280, 720))
    seed: int = 0
    #: "trained": YOLO peers with weights Ultralytics trained on synthetic scenes (cached, built when
    #: absent: pomona.bench.peer_weights) and pomona rows of the built-in model's architecture with
    #: the built-in weights; "random": every row randomly initialised
    weights: str = "trained"
    peer_recipe: Any = None  # a pomona.bench.peer_weights.YoloRecipe; None: its DEFAULT_RECIPE
    peer_cache: Optional[str] = None  # folder of the trained peer weights; None: peer_weights.cache_dir()
    #: model name (without @WxH) -> a trained checkpoint of it, for pomona rows (``--checkpoint``)
    checkpoints: Optional[Dict[str, str]] = None


@dataclasses.dataclass
class ModelRow:
    name: str
    family: str  # "pomona" or "peer"
    path: str = ""
    stages_ms: Dict[str, float] = dataclasses.field(default_factory=dict)
    forward_ms: Dict[str, float] = dataclasses.field(default_factory=dict)  # per path tried
    #: paths that were meant to be tried but could not run, and why (not installed, export failed, ...)
    path_errors: Dict[str, str] = dataclasses.field(default_factory=dict)
    detections: int = 0
    params: int = 0
    gflops: Optional[float] = None
    dtype: str = "fp32"
    profile: List[Dict[str, Any]] = dataclasses.field(default_factory=list)
    memory_mb: Dict[str, Dict[str, float]] = dataclasses.field(default_factory=dict)
    skipped: Optional[str] = None
    #: which weights the row ran with: "random", "built-in weights (demo_model.pt)",
    #: "trained checkpoint (<path>)" (with weights_file) or
    #: "trained: Ultralytics <version> on <recipe>, val mask AP50 <x>" (with weights_file)
    weights: str = "random"
    weights_file: Optional[str] = None

    @property
    def total_ms(self) -> float:
        return float(sum(self.stages_ms.get(s, 0.0) for s in STAGES))


# ----------------------------------------------------------------------------- helpers
def parse_spec(spec: str, frame_size: Tuple[int, int]) -> Tuple[str, Tuple[int, int]]:
    """``"name"`` or ``"name@WxH"`` -> (name, network input (width, height)); without ``@`` the
    network takes the frame at its native size, with it the frame is resized to fit WxH."""
    name, _, size = spec.partition("@")
    if not size:
        return name, (int(frame_size[0]), int(frame_size[1]))
    try:
        width, height = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise ConfigError(f"model spec {spec!r}: the input size after @ must look like 320x240") from None
    if width < 32 or height < 32:
        raise ConfigError(f"model spec {spec!r}: input size must be at least 32x32")
    return name, (width, height)


def _median_ms(fn: Callable[[], Any], repeats: int, warmup: int) -> Tuple[float, Any]:
    out = None
    for _ in range(max(warmup, 0)):
        out = fn()
    times = []
    for _ in range(max(repeats, 1)):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3, out


def matmul_peak(dtype: torch.dtype, n: int = 2048, repeats: int = 5) -> float:
    """Median GFLOP/s of an ``n x n`` by ``n x n`` matmul in ``dtype`` with the current threads."""
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    ms, _ = _median_ms(lambda: torch.mm(a, b), repeats, 2)
    return 2 * n**3 / (ms * 1e-3) / 1e9


def _bench_frame(size: Tuple[int, int], seed: int):
    """A synthetic RGB-D frame and its ground-truth visible apple masks."""
    from pomona.data.frame import RGBDFrame
    from pomona.data.synthetic import SyntheticDataset

    sample = SyntheticDataset(1, seed=seed, size=size)[0]
    masks = sample.instances.masks if sample.instances.masks is not None else np.zeros((0,) + size[::-1], bool)
    return RGBDFrame(sample.image, sample.depth, sample.intrinsics, frame_id="bench"), masks.astype(bool)


def _to_tensor(rgb: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255.0)


def _masks_to_numpy(masks: torch.Tensor) -> np.ndarray:
    if masks.ndim == 4:
        masks = masks[:, 0]
    return (masks if masks.dtype == torch.bool else masks > 0.5).cpu().numpy()


def _fast_config(precision: str = "auto", backend: str = "eager"):
    from pomona.inference.config import InferenceConfig

    return InferenceConfig(precision=precision, backend=backend)


def _has_openvino() -> bool:
    import importlib.util

    return importlib.util.find_spec("openvino") is not None


def _bf16_fast() -> bool:
    from pomona.inference.config import cpu_bf16_support

    return any(cpu_bf16_support().values())


def cpu_description() -> str:
    """The CPU the benchmark ran on, e.g. ``"AMD EPYC, 2 cores, bf16 units: none"`` (numbers from one
    machine do not carry over to another)."""
    import os
    import platform

    name = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    units = [unit for unit, present in cpu_flags().items() if present]
    return f"{name or 'unknown CPU'}, {os.cpu_count()} cores, bf16 units: {', '.join(units) or 'none'}"


def cpu_flags() -> Dict[str, bool]:
    from pomona.inference.config import cpu_bf16_support

    return cpu_bf16_support()


def _eager_paths(cfg: BenchConfig, bf16_label: str) -> Dict[str, Tuple[bool, bool]]:
    """The PyTorch set-ups a peer is timed in: ``{label: (bf16, channels_last)}``; bf16 only where
    the CPU has bf16 units, fp32 eager left out with ``fast_only`` when there is another."""
    paths = {"fp32 eager": (False, False)}
    if _bf16_fast():
        paths[bf16_label] = (True, True)
    if cfg.fast_only and len(paths) > 1:
        paths.pop("fp32 eager")
    return paths


def _transformed(model: torch.nn.Module, image: torch.Tensor, channels_last: bool):
    """``model.transform([image])``'s ImageList (a torchvision-style resize-normalise-pad transform),
    its tensor made channels_last when asked: the pre-processing stage of the R-CNN-style peers."""
    with torch.inference_mode():
        images, _ = model.transform([image])
    if channels_last:
        images.tensors = images.tensors.contiguous(memory_format=torch.channels_last)
    return images
