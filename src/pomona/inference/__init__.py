"""Inference paths: the fast CPU path (bf16, channels_last, fused BatchNorm and activations,
function-preserving rewrites, box-only mask pasting), torch.compile, onnxruntime and OpenVINO,
each checked against the fp32 eager reference (``tests/test_inference.py``) and timed end to end
by :mod:`pomona.bench` (``pomona bench``)."""

from pomona.inference.config import REFERENCE, InferenceConfig, cpu_bf16_support
from pomona.inference.fusion import fuse_conv_bn
from pomona.inference.runner import GenericInference, SOLOv2Inference, prepare_inference

__all__ = ["InferenceConfig", "REFERENCE", "cpu_bf16_support", "fuse_conv_bn", "prepare_inference",
           "SOLOv2Inference", "GenericInference"]
