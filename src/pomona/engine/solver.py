"""Optimisers, learning-rate schedules and the weight EMA of a training run.

Everything here reads the ``solver`` section of a config (see :data:`pomona.engine.config.DEFAULTS`):

- ``optimizer``: ``sgd`` (the segmentation paper's Table 1: momentum, weight decay on every
  parameter) or ``adamw`` (decoupled weight decay on conv / linear weights only; biases and
  normalisation parameters are not decayed, as timm and Ultralytics do). ``backbone_lr_factor``
  scales the learning rate of the parameters under ``backbone`` (pretrained trunks often
  prefer a smaller one).
- ``schedule``: ``step`` (x ``gamma`` at each milestone epoch) or ``cosine`` (from 1 to
  ``min_lr_factor`` over the whole run), both after a linear warm-up of ``warmup_iters``.
- ``ema_decay`` > 0 keeps an exponential moving average of the weights (and buffers), with the
  warm-up of Ultralytics' ``ModelEMA``: ``d = ema_decay * (1 - exp(-updates / ema_tau))``, so
  early updates move the average fast. The average is what evaluation and export use.
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Mapping

import torch
import torch.nn as nn

from pomona.engine.config import OPTIMIZERS, SCHEDULES

__all__ = ["OPTIMIZERS", "SCHEDULES", "build_optimizer", "lr_factor", "build_scheduler", "ModelEMA",
           "parameter_groups"]

_NORM_TYPES = (nn.BatchNorm2d, nn.GroupNorm, nn.LayerNorm, nn.BatchNorm1d, nn.SyncBatchNorm)


def _no_decay_names(model: nn.Module) -> set:
    """Names of biases and of every parameter of a normalisation layer."""
    names = set()
    for module_name, module in model.named_modules():
        for param_name, param in module.named_parameters(recurse=False):
            full = f"{module_name}.{param_name}" if module_name else param_name
            if param_name == "bias" or isinstance(module, _NORM_TYPES) or param.ndim <= 1:
                names.add(full)
    return names


def parameter_groups(model: nn.Module, solver: Mapping[str, Any]) -> List[Dict[str, Any]]:
    """Trainable parameters grouped by their (lr, weight decay), in the model's parameter order.

    The backbone's lr is ``base_lr * backbone_lr_factor``; SGD decays every parameter (the paper's
    set-up), AdamW only conv / linear weights. Parameters that share both settings form one group,
    so plain SGD has a single group.
    """
    module = getattr(model, "module", model)
    decay_all = solver.get("optimizer", "sgd") == "sgd"
    no_decay = set() if decay_all else _no_decay_names(module)
    base_lr = float(solver["base_lr"])
    backbone_factor = float(solver.get("backbone_lr_factor", 1.0))
    groups: Dict[tuple, List[nn.Parameter]] = {}  # insertion order = the model's parameter order
    for name, param in module.named_parameters():
        if not param.requires_grad:
            continue
        in_backbone = name.startswith("backbone.") or ".backbone." in name
        key = (base_lr * (backbone_factor if in_backbone else 1.0),
               float(solver["weight_decay"]) if name not in no_decay else 0.0)
        groups.setdefault(key, []).append(param)
    return [{"params": params, "lr": lr, "weight_decay": wd} for (lr, wd), params in groups.items()]


def build_optimizer(model: nn.Module, solver: Mapping[str, Any]) -> torch.optim.Optimizer:
    """SGD with momentum or AdamW over :func:`parameter_groups`."""
    groups = parameter_groups(model, solver)
    if solver.get("optimizer", "sgd") == "adamw":
        return torch.optim.AdamW(groups, lr=solver["base_lr"], betas=(float(solver["momentum"]), 0.999))
    return torch.optim.SGD(groups, lr=solver["base_lr"], momentum=solver["momentum"])


def lr_factor(iteration: int, iters_per_epoch: int, solver: Mapping[str, Any], total_iters: int | None = None) -> float:
    """Multiplier of ``base_lr`` at a (0-based) iteration: linear warm-up x the schedule.

    Warm-up rises linearly from ``warmup_factor`` at iteration 0 to 1 at ``warmup_iters``. ``step``
    multiplies by ``gamma`` once for every milestone epoch already reached; ``cosine`` falls from 1
    at iteration 0 to ``min_lr_factor`` at ``total_iters`` (default ``epochs * iters_per_epoch``).
    """
    if solver.get("schedule", "step") == "cosine":
        total = total_iters if total_iters is not None else int(solver["epochs"]) * max(1, iters_per_epoch)
        progress = min(1.0, iteration / max(1, total))
        floor = float(solver.get("min_lr_factor", 0.01))
        decay = floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))
    else:
        epoch = iteration // max(1, iters_per_epoch)
        decay = solver["gamma"] ** sum(1 for m in solver["milestones"] if epoch >= m)
    warmup_iters = solver["warmup_iters"]
    if iteration >= warmup_iters or warmup_iters == 0:
        return decay
    alpha = iteration / warmup_iters
    return decay * (solver["warmup_factor"] * (1 - alpha) + alpha)


def build_scheduler(optimizer: torch.optim.Optimizer, iters_per_epoch: int, solver: Mapping[str, Any]):
    """A per-iteration ``LambdaLR`` following :func:`lr_factor` (every group keeps its own base lr)."""
    solver = dict(solver)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda it: lr_factor(it, iters_per_epoch, solver))


class ModelEMA:
    """Exponential moving average of a model's floating-point state (parameters and buffers).

    ``update(model)`` after every optimiser step; ``state_dict()`` is a plain ``{name: tensor}``
    dict with the model's keys (integer buffers such as BatchNorm's counter are copied), so it
    loads into the model with ``load_state_dict``.
    """

    def __init__(self, model: nn.Module, decay: float, tau: float = 2000.0, updates: int = 0):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"EMA decay must be in (0, 1), got {decay}")
        module = getattr(model, "module", model)
        self.decay, self.tau, self.updates = float(decay), float(tau), int(updates)
        self.shadow = {k: v.detach().clone() for k, v in module.state_dict().items()}

    def current_decay(self) -> float:
        return self.decay * (1.0 - math.exp(-self.updates / self.tau)) if self.tau > 0 else self.decay

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = self.current_decay()
        module = getattr(model, "module", model)
        for name, value in module.state_dict().items():
            shadow = self.shadow[name]
            if value.dtype.is_floating_point:
                shadow.mul_(d).add_(value.detach(), alpha=1.0 - d)
            else:
                shadow.copy_(value)

    def state_dict(self) -> Dict[str, torch.Tensor]:
        return {k: v.detach().cpu() for k, v in self.shadow.items()}

    def load_state_dict(self, state: Mapping[str, torch.Tensor], updates: int) -> None:
        for name, value in state.items():
            self.shadow[name].copy_(value)
        self.updates = int(updates)
