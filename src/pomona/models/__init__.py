"""Models: SOLOv2 (+ the paper's Att-Blocks), backbones, the R-CNN baselines, Mask Scoring R-CNN and YOLACT.

Every model follows torchvision's detection contract: ``model(images, targets)`` returns a
dict of losses in training mode and, in eval mode, one dict per image with ``boxes``
(float32[N, 4] xyxy), ``labels`` (int64[N], 1-based), ``scores`` (float32[N]) and, for mask
models, ``masks`` (float32[N, 1, H, W] in 0..1) at the original image size.
"""

from pomona.models.registry import build_model, get_builder, list_models, register_model

__all__ = ["build_model", "get_builder", "list_models", "register_model"]
