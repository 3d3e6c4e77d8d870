"""How a model runs at inference time: precision, memory layout, fusion, backend."""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Mapping, Optional

import torch

from pomona.errors import ConfigError

__all__ = ["InferenceConfig", "cpu_bf16_support", "REFERENCE"]

PRECISIONS = ("auto", "fp32", "bf16")
BACKENDS = ("eager", "compile", "onnxruntime", "openvino")


def cpu_bf16_support() -> Dict[str, bool]:
    """Which bf16 units this CPU has: ``{"amx": bool, "avx512_bf16": bool}``.

    bf16 is only fast with one of them; elsewhere it is emulated and slower than fp32.
    """
    def probe(name: str) -> bool:
        fn = getattr(torch.cpu, name, None)
        try:
            return bool(fn()) if fn is not None else False
        except Exception:  # a torch build without the probe
            return False

    return {"amx": probe("_is_amx_tile_supported"), "avx512_bf16": probe("_is_avx512_bf16_supported")}


@dataclasses.dataclass(frozen=True)
class InferenceConfig:
    """An inference path. The default is the fastest correct CPU path measured on this project's
    machine (``benchmarks/latency.py``); :data:`REFERENCE` is plain fp32 eager, what tests compare to.

    Attributes:
        precision: ``fp32``, ``bf16`` (weights and activations; post-processing stays fp32), or
            ``auto`` = bf16 on CPUs with AMX or AVX512-BF16 (and on CUDA), else fp32.
        channels_last: NHWC memory layout (oneDNN's native layout; 1.1-2x faster on CPU).
        fuse_bn: fold inference-mode BatchNorm into the preceding convolution, and run conv +
            ReLU / ReLU6 / SiLU / Hardswish as one oneDNN kernel (:mod:`pomona.inference.fusion`).
        backend: ``eager``; ``compile`` (``torch.compile``, inductor: fastest once compiled, but the
            first frame of every new input size compiles for a minute or more on 2 cores);
            ``onnxruntime`` (fp32 only; exported once per input size); or ``openvino`` (Intel's
            runtime, fp32 or bf16 via its precision hint; exported once per input size; the fastest
            path measured on this project's CPU, see ``benchmarks/README.md``).
        rewrite: SOLOv2's function-preserving inference rewrites (coordinate channels folded into
            cached constants, GroupNorm layout on small grids; :mod:`pomona.inference.rewrite`).
        fast_postprocess: paste masks back only inside their boxes, as binary masks (exact; see
            :func:`pomona.models.solov2.postprocess.paste_masks_in_boxes`).
        score_floor: detections below this score after Matrix NMS are dropped before pasting
            (the predictor sets its score threshold here; evaluation keeps 0).
        onnx_dir: where ONNX exports are cached (default: a temporary folder).
    """

    precision: str = "auto"
    channels_last: bool = True
    fuse_bn: bool = True
    backend: str = "eager"
    rewrite: bool = True
    fast_postprocess: bool = True
    score_floor: float = 0.0
    onnx_dir: Optional[str] = None

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ConfigError(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.backend not in BACKENDS:
            raise ConfigError(f"inference backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.backend == "onnxruntime" and self.precision == "bf16":
            raise ConfigError("the onnxruntime path runs fp32; use precision fp32 (or auto) with it")

    def resolved_precision(self, device: Any = "cpu") -> str:
        """``fp32`` or ``bf16`` for ``device`` (``auto`` decided by the hardware)."""
        if self.precision != "auto":
            return self.precision
        if self.backend == "onnxruntime":
            return "fp32"
        if str(device).startswith("cuda") and self.backend != "openvino":
            return "bf16"
        support = cpu_bf16_support()
        return "bf16" if (support["amx"] or support["avx512_bf16"]) else "fp32"

    def describe(self, device: Any = "cpu") -> Dict[str, Any]:
        """The path as it will run (precision resolved), for logs and result files."""
        out = dataclasses.asdict(self)
        out["precision"] = self.resolved_precision(device)
        out.pop("onnx_dir")
        return out

    def label(self, device: Any = "cpu") -> str:
        """A short name such as ``bf16+cl+fuse/eager`` (``bf16/openvino`` for exported graphs)."""
        if self.backend in ("onnxruntime", "openvino"):
            return f"{self.resolved_precision(device)}/{self.backend}"
        parts = [self.resolved_precision(device)]
        if self.channels_last:
            parts.append("cl")
        if self.fuse_bn:
            parts.append("fuse")
        return "+".join(parts) + "/" + self.backend

    @classmethod
    def from_dict(cls, values: Optional[Mapping[str, Any]]) -> "InferenceConfig":
        values = dict(values or {})
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ConfigError(f"unknown inference option(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
        return cls(**values)


#: plain fp32 eager with the reference post-processing: what every fast path is checked against
REFERENCE = InferenceConfig(precision="fp32", channels_last=False, fuse_bn=False, backend="eager", rewrite=False,
                            fast_postprocess=False)
