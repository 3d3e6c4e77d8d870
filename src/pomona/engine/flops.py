"""The one FLOP counter: torch's ``FlopCounterMode`` around one call, for every model alike.

``torch.utils.flop_counter.FlopCounterMode`` counts convolutions and matrix products as
2 x multiply-adds (FLOPs, not MACs) and ignores element-wise ops, norms and resampling. Many
papers (and mmcv's ``get_flops``) report multiply-adds under the name "FLOPs", so callers print
``flops / 2`` beside it as MACs. Evaluation (``metrics.json``), ``pomona model info`` and the
benchmark all count through :func:`count_flops`, so their numbers agree for the same forward.
"""

from __future__ import annotations

from typing import Any, Callable, Dict

import torch

__all__ = ["FLOP_COUNTER", "count_flops", "count_flops_by_module"]

#: How the numbers are counted, for reports that say so beside them.
FLOP_COUNTER = "torch.utils.flop_counter.FlopCounterMode: FLOPs = 2 x multiply-adds of convs/matmuls"


def count_flops(fn: Callable[[], Any]) -> int:
    """FLOPs of one call of ``fn`` (no arguments; e.g. ``lambda: model([image])``), without autograd."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def count_flops_by_module(fn: Callable[[], Any], depth: int = 2) -> Dict[str, int]:
    """FLOPs of one call of ``fn`` per module, down to ``depth`` levels of the module tree.

    Keys are torch's module names: ``"Global"`` (everything) and dotted paths from the root
    module's class name (``"SOLOv2Network.backbone"``).
    """
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False, depth=depth) as counter:
        fn()
    return {name: int(sum(per_op.values())) for name, per_op in counter.get_flop_counts().items()}
