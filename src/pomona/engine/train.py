"""The training loop: one process or torch.distributed DDP (launched by torchrun), resumable exactly.

:func:`train` is a plain function (``config -> result dict``) so experiment runners and tests call
it directly; ``pomona train`` is a thin face over it.

Exact resume: the data order of epoch ``e`` is a permutation seeded by ``seed + e`` and the
augmentation of image ``i`` in epoch ``e`` is drawn from a generator seeded by ``(seed, e, i)``;
the data loader gets its own generator so it never draws from the global RNG. A checkpoint
therefore needs only the model, optimizer, scheduler (and AMP scaler) states, the position
``(epoch, iteration within the epoch)`` and the global python / numpy / torch RNG states (one per
process), and a resumed run repeats the uninterrupted one bit for bit on the same hardware.
Mixed training data (:class:`pomona.engine.data.MixedDataset`) keeps this: which part and item
index ``i`` of epoch ``e`` maps to is a pure function of ``(seed, e, i)``, set through
``AugmentedDataset.set_epoch`` before each epoch's loader iterator (and so its workers) is created.
"""

from __future__ import annotations

import contextlib
import copy
import importlib
import json
import logging
import random
import signal
import time
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import DataLoader

from pomona.data.sample import Sample
from pomona.data.transforms import TrainAugmentation
from pomona.engine import checkpoint as ckpt
from pomona.engine import distributed as D
from pomona.engine.config import EvalSettings, dump_config
from pomona.engine.data import (AugmentedDataset, MixedDataset, ShardedBatchSampler, build_dataset,
                                check_dataset_fits, collate, dataset_categories, derived_scale_ranges,
                                format_mixture_summary, take_first)
from pomona.engine.input_size import check_images_fit, find_transform
from pomona.engine.logging import MetricLogger
from pomona.engine.solver import ModelEMA, build_optimizer, build_scheduler, lr_factor
from pomona.errors import CheckpointError, ConfigError, EmptyDatasetError, ModelError
from pomona.utils.io import atomic_write_text, remove_stale_temp_files

__all__ = ["train", "lr_factor", "build_model_from_config", "build_optimizer", "build_scheduler",
           "import_config_modules", "LAST_CHECKPOINT"]

LAST_CHECKPOINT = "checkpoint_last.pt"
logger = logging.getLogger("pomona.engine")


def import_config_modules(config: Mapping[str, Any]) -> None:
    """Import the config's ``imports`` (modules that register custom models or datasets)."""
    for module in config.get("imports", []):
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise ConfigError(f"cannot import module {module!r} listed in imports ({exc})", "imports") from None


def build_model_from_config(config: Mapping[str, Any], train_dataset: Optional[Sequence[Sample]] = None) -> nn.Module:
    """Build ``model.name`` with ``num_classes`` and ``model.kwargs``; record the identity for checkpoints.

    ``model.kwargs.scale_ranges: auto`` derives a SOLOv2's scale ranges from the box sizes of
    ``train_dataset`` at the model's input size (:func:`pomona.engine.data.derived_scale_ranges`); the
    identity stored in checkpoints holds the derived numbers, so the model rebuilds without the data.
    """
    from pomona.models import build_model
    from pomona.models.builder_kwargs import check_model_kwargs

    spec = config["model"]
    if not spec.get("name"):
        raise ConfigError("model.name is not set", "model.name")
    kwargs = {"num_classes": int(spec["num_classes"]), **dict(spec.get("kwargs") or {})}
    check_model_kwargs(spec["name"], kwargs, "model.kwargs")
    auto_ranges = kwargs.get("scale_ranges") == "auto"
    if auto_ranges:
        if train_dataset is None:
            raise ConfigError("scale_ranges: auto needs the training data to derive them from",
                              "model.kwargs.scale_ranges")
        kwargs.pop("scale_ranges")
    try:
        model = build_model(spec["name"], **kwargs)
    except TypeError as exc:
        raise ConfigError(f"bad arguments for model {spec['name']!r}: {exc}", "model.kwargs") from None
    if auto_ranges:
        if not hasattr(model, "scale_ranges"):
            raise ConfigError(f"model {spec['name']!r} has no scale ranges to derive", "model.kwargs.scale_ranges")
        model.scale_ranges = derived_scale_ranges(model, train_dataset)
        kwargs["scale_ranges"] = [list(r) for r in model.scale_ranges]
        logger.info("scale ranges derived from the training boxes: %s", kwargs["scale_ranges"])
    ckpt.attach_identity(model, spec["name"], kwargs)
    if spec.get("weights"):
        state = ckpt.load_checkpoint(spec["weights"])
        ckpt.load_state_into(model, _warm_start_state(model, ckpt.inference_state(state)), spec["weights"])
    return model


#: Buffers that are training progress, not weights (the BoxInst ramp counter): a warm start
#: (``model.weights``) begins a new run, so they keep the new model's initial value, and they may be
#: absent on either side (a run fine-tuned with another mask loss). Resuming (``--resume``) restores them.
TRAINING_PROGRESS_BUFFERS = ("boxinst_iter",)


def _warm_start_state(model: Any, state: Mapping[str, Any]) -> dict[str, Any]:
    own = getattr(model, "module", model).state_dict()
    out = {k: v for k, v in state.items() if k.rsplit(".", 1)[-1] not in TRAINING_PROGRESS_BUFFERS}
    out.update({k: v for k, v in own.items() if k.rsplit(".", 1)[-1] in TRAINING_PROGRESS_BUFFERS})
    return out


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.manual_seed(seed)


def _autocast(amp: str, device: torch.device):
    if amp == "none":
        return contextlib.nullcontext()
    if amp == "fp16" and device.type != "cuda":
        raise ConfigError("solver.amp=fp16 needs a CUDA device; use bf16 on the CPU", "solver.amp")
    dtype = torch.bfloat16 if amp == "bf16" else torch.float16
    return torch.autocast(device_type=device.type, dtype=dtype)


class _StopFlag:
    """First Ctrl-C: finish the current iteration, write a checkpoint, stop. Second: stop at once."""

    def __init__(self) -> None:
        self.requested = False
        self._previous = None

    def __enter__(self) -> "_StopFlag":
        try:
            self._previous = signal.signal(signal.SIGINT, self._handle)
        except ValueError:  # not the main thread: no signal handling
            self._previous = None
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


class _Trainer:
    """State and steps of one run; :func:`train` drives it."""

    def __init__(self, config: Dict[str, Any], info: D.DistInfo, out_dir: Path,
                 train_dataset: Sequence[Sample], resume: bool):
        self.config, self.info, self.out_dir = config, info, out_dir
        self.solver, self.run_cfg = config["solver"], config["train"]
        self.device = torch.device(info.device)
        _autocast(self.solver["amp"], self.device)  # reject an AMP mode the device lacks before building
        seed = int(config["seed"])
        _seed_everything(seed)  # identical initial weights on every process
        self.model = build_model_from_config(config, train_dataset).to(self.device)
        self.transform = find_transform(self.model)
        check_dataset_fits(train_dataset, self.transform, training=True, key="data.train")  # before decoding
        self.identity = ckpt.model_identity(self.model)
        self.sampler = ShardedBatchSampler(len(train_dataset), self.solver["batch_size"], info.rank,
                                           info.world_size, seed=seed, shuffle=True)
        self.data_mixture = train_dataset.summary() if isinstance(train_dataset, MixedDataset) else None
        augment = TrainAugmentation.for_dataset(config["augment"], train_dataset)  # + mosaic / copy-paste when on
        self.dataset = AugmentedDataset(train_dataset, augment, seed)
        self.loader = DataLoader(self.dataset, batch_sampler=self.sampler, collate_fn=collate,
                                 num_workers=config["data"]["num_workers"],
                                 generator=torch.Generator().manual_seed(seed))
        self.iters_per_epoch = self.sampler.iters_per_epoch
        self.total_iters = self.iters_per_epoch * self.solver["epochs"]
        self.optimizer = build_optimizer(self.model, self.solver)
        self.scheduler = build_scheduler(self.optimizer, self.iters_per_epoch, self.solver)
        self.scaler = torch.amp.GradScaler("cuda") if self.solver["amp"] == "fp16" else None
        self.ema = ModelEMA(self.model, self.solver["ema_decay"], self.solver["ema_tau"]) \
            if self.solver["ema_decay"] > 0 else None
        self.epoch, self.epoch_iter, self.iteration = 0, 0, 0
        torch.manual_seed(seed + info.rank)  # per-process stream for model randomness (sampling, dropout)
        if resume:
            self._resume()
        self.ddp_model: nn.Module = self.model
        if info.distributed:
            self.ddp_model = nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=bool(self.run_cfg["find_unused_parameters"]))
        self.categories = dataset_categories(train_dataset, config["model"]["num_classes"])

    # -- checkpoints -------------------------------------------------------------------------
    def checkpoint_path(self) -> Path:
        return self.out_dir / LAST_CHECKPOINT

    def _resume(self) -> None:
        path = self.checkpoint_path()
        data = ckpt.load_checkpoint(path)
        if data.get("model_name") != self.identity[0]:
            raise CheckpointError(f"checkpoint holds model {data.get('model_name')!r}, the config builds "
                                  f"{self.identity[0]!r}", path)
        ckpt.load_state_into(self.model, data["model"], path)
        self.optimizer.load_state_dict(data["optimizer"])
        self.scheduler.load_state_dict(data["scheduler"])
        if self.scaler is not None and data.get("scaler"):
            self.scaler.load_state_dict(data["scaler"])
        if self.ema is not None:
            if "ema" not in data:
                raise CheckpointError("the config keeps a weight EMA (solver.ema_decay > 0) but the checkpoint has "
                                      "none to resume", path)
            self.ema.load_state_dict(data["ema"], data["ema_updates"])
        if data.get("iters_per_epoch") != self.iters_per_epoch:
            raise CheckpointError(f"the checkpoint has {data.get('iters_per_epoch')} iterations per epoch, this run "
                                  f"{self.iters_per_epoch} (dataset or batch size changed)", path)
        saved_mixture = data.get("data_mixture")
        if saved_mixture is not None and _mixture_identity(saved_mixture) != _mixture_identity(self.data_mixture):
            raise CheckpointError("the training data mixture differs from the checkpoint's (part lengths, weights, "
                                  "epoch_size or seed): the resumed run would not repeat the interrupted one", path)
        self.epoch, self.epoch_iter, self.iteration = data["epoch"], data["epoch_iter"], data["iteration"]
        rng_states = data.get("rng") or []
        if len(rng_states) == self.info.world_size:
            ckpt.restore_rng_state(rng_states[self.info.rank])
        else:  # a different number of processes: data order still resumes exactly, model RNG re-seeded
            torch.manual_seed(int(self.config["seed"]) + self.iteration * 1000 + self.info.rank)

    def save(self, name: str = LAST_CHECKPOINT) -> Optional[Path]:
        rng = D.all_gather_object(ckpt.capture_rng_state())  # collective: every rank takes part
        if not self.info.is_main:
            return None
        return ckpt.save_checkpoint(
            self.out_dir / name, self.model, self.optimizer, self.scheduler,
            model_name=self.identity[0], model_kwargs=self.identity[1],
            scaler=self.scaler.state_dict() if self.scaler is not None else None,
            **({"ema": self.ema.state_dict(), "ema_updates": self.ema.updates} if self.ema is not None else {}),
            epoch=self.epoch, epoch_iter=self.epoch_iter, iteration=self.iteration,
            iters_per_epoch=self.iters_per_epoch, world_size=self.info.world_size,
            rng=rng, config=self.config, categories=self.categories,
            **({"data_mixture": self.data_mixture} if self.data_mixture is not None else {}),
        )

    # -- one step ------------------------------------------------------------------------------
    def step(self, images: List[torch.Tensor], targets: List[Dict[str, torch.Tensor]]) -> Dict[str, float]:
        # Datasets without annotation records (the generator) were not checked up front: refuse an image
        # the resize would shrink to nothing here, for every model, not torchvision's RuntimeError.
        check_images_fit(images, self.transform, training=True, source="data.train")
        images = [im.to(self.device, non_blocking=True) for im in images]
        targets = [{k: v.to(self.device, non_blocking=True) for k, v in t.items()} for t in targets]
        with _autocast(self.solver["amp"], self.device):
            losses = self.ddp_model(images, targets)
        if not isinstance(losses, Mapping) or not losses:
            raise ModelError("the model returned no loss dict in training mode", self.identity[0])
        total = sum(v.float() for v in losses.values())
        if not torch.isfinite(total):
            values = ", ".join(f"{k}={float(v):.4g}" for k, v in losses.items())
            raise ModelError(f"non-finite loss at iteration {self.iteration} ({values}); lower solver.base_lr or "
                             f"set solver.clip_grad_norm", self.out_dir)
        self.optimizer.zero_grad(set_to_none=True)
        lr = self.optimizer.param_groups[0]["lr"]  # the lr this iteration uses (before the scheduler steps)
        if self.scaler is not None:
            self.scaler.scale(total).backward()
            self.scaler.unscale_(self.optimizer)
        else:
            total.backward()
        if self.solver["clip_grad_norm"]:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.solver["clip_grad_norm"])
        if self.scaler is not None:
            self.scaler.step(self.optimizer)
            self.scaler.update()
        else:
            self.optimizer.step()
        self.scheduler.step()
        if self.ema is not None:
            self.ema.update(self.model)
        out = {k: float(v.detach()) for k, v in losses.items()}
        out["loss"] = float(total.detach())
        out["lr"] = lr
        return out


def _mixture_identity(summary: Optional[Mapping[str, Any]]) -> Any:
    """What must not change for a mixture to resume exactly (not the names: paths may move)."""
    if summary is None:
        return None
    return (summary["epoch_size"], summary["seed"], [(p["length"], p["weight"]) for p in summary["parts"]])


def _progress(trainer: _Trainer):
    if not (trainer.info.is_main and trainer.run_cfg["progress"]):
        return None
    from tqdm import tqdm

    return tqdm(total=trainer.total_iters, initial=trainer.iteration, unit="it", dynamic_ncols=True,
                desc="train", leave=True)


class _Reporter:
    """Loss averaging over ``log_every`` iterations, JSONL/CSV records and the progress bar."""

    def __init__(self, trainer: _Trainer, logger: MetricLogger):
        self.trainer, self.logger = trainer, logger
        self.bar = _progress(trainer)
        self.window: Dict[str, List[float]] = {}
        self.last: Dict[str, float] = {}
        self.t_start = time.perf_counter()

    def after_step(self, losses: Mapping[str, float], lr: float) -> None:
        tr = self.trainer
        for k, v in losses.items():
            self.window.setdefault(k, []).append(v)
        if tr.iteration % tr.run_cfg["log_every"] == 0 or tr.epoch_iter == tr.iters_per_epoch:
            means = {k: float(np.mean(v)) for k, v in self.window.items()}
            self.last = D.all_reduce_mean(means, str(tr.device))  # on the device: NCCL reduces CUDA tensors only
            self.window = {}
            self.logger.log({"iteration": tr.iteration, "epoch": tr.epoch, "lr": lr,
                             "time_s": time.perf_counter() - self.t_start, **self.last})
            if self.bar is not None:
                self.bar.set_postfix({**{k: f"{v:.3f}" for k, v in self.last.items()}, "lr": f"{lr:.2e}"})
        if self.bar is not None:
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _run_epochs(trainer: _Trainer, logger: MetricLogger, stop: _StopFlag) -> Dict[str, Any]:
    cfg = trainer.run_cfg
    stop_after, every = cfg["stop_after_iters"], cfg["checkpoint_every_iters"]
    reporter = _Reporter(trainer, logger)
    images_seen, stopped = 0, False
    try:
        while trainer.epoch < trainer.solver["epochs"] and not stopped:
            trainer.sampler.set_epoch(trainer.epoch, trainer.epoch_iter)
            # Before `iter(loader)`: workers (not persistent) get a copy of the dataset with this epoch
            # set, its augmentation streams and a mixture's draw included.
            trainer.dataset.set_epoch(trainer.epoch)
            trainer.model.train()
            for images, targets in trainer.loader:
                losses = trainer.step(images, targets)
                lr = losses.pop("lr")
                trainer.iteration += 1
                trainer.epoch_iter += 1
                images_seen += len(images) * trainer.info.world_size
                reporter.after_step(losses, lr)
                if every and trainer.iteration % every == 0 and trainer.epoch_iter < trainer.iters_per_epoch:
                    trainer.save()
                # Ctrl-C may reach the processes at different iterations: agree before stopping.
                if (stop_after is not None and trainer.iteration >= stop_after) or D.any_rank(
                        stop.requested, str(trainer.device)):
                    stopped = True
                    break
            if trainer.epoch_iter >= trainer.iters_per_epoch:
                trainer.epoch += 1
                trainer.epoch_iter = 0
                trainer.save()
                if cfg["keep_epoch_checkpoints"]:
                    trainer.save(f"checkpoint_epoch{trainer.epoch:03d}.pt")
            elif stopped:
                trainer.save()  # mid-epoch: iteration-level resume point
            D.barrier()
    finally:
        reporter.close()
    elapsed = time.perf_counter() - reporter.t_start
    return {"stopped_early": stopped, "train_time_s": elapsed,
            "images_per_s": images_seen / elapsed if elapsed > 0 else None, "last_losses": reporter.last}


def train(
    config: Dict[str, Any],
    *,
    train_dataset: Optional[Sequence[Sample]] = None,
    val_dataset: Optional[Sequence[Sample]] = None,
    resume: bool = False,
    out_dir: Optional[Any] = None,
) -> Dict[str, Any]:
    """Train the model a validated config describes (see :func:`pomona.engine.config.load_config`).

    Args:
        config: the complete config.
        train_dataset, val_dataset: datasets to use instead of ``data.train`` / ``data.val``.
        resume: continue from ``<out_dir>/checkpoint_last.pt``.
        out_dir: the run folder (default ``config["output_dir"]``). Temporary files that writes cut
            off by a killed run left there (``.<name>.<random>.tmp``) are removed when it starts.

    Returns:
        ``output_dir``, ``checkpoint`` (last), ``epoch``, ``iteration``, ``total_iterations``,
        ``stopped_early``, ``train_time_s``, ``images_per_s``, ``last_losses``, ``world_size``,
        ``data_mixture`` (:meth:`MixedDataset.summary` of mixed training data, also written to
        ``<out_dir>/data_mixture.json`` and stored in the checkpoints; else None) and ``metrics``
        (evaluation on the validation set, or None).
    """
    import_config_modules(config)
    info = D.init_distributed(config["train"]["device"])
    out = Path(out_dir if out_dir is not None else config["output_dir"])
    if resume and not (out / LAST_CHECKPOINT).is_file():
        raise CheckpointError("--resume: no checkpoint to resume from", out / LAST_CHECKPOINT)
    if train_dataset is None:
        train_dataset = build_dataset(config["data"]["train"], seed=int(config["seed"]))
    if train_dataset is None:
        raise ConfigError("no training data: set data.train.source", "data.train")
    if len(train_dataset) == 0:
        raise EmptyDatasetError("the training set is empty", "data.train")
    if out.exists() and not out.is_dir():
        raise ConfigError("the run folder exists and is not a folder", out)
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        # a run killed outright (kill -9) leaves the temporary files of its unfinished writes behind
        removed = remove_stale_temp_files(out)
        if removed:
            logger.info("removed %d temporary file(s) of interrupted writes from %s", removed, out)
        atomic_write_text(out / "config.yaml", dump_config(config))
    trainer = _Trainer(config, info, out, train_dataset, resume)
    if info.is_main and trainer.data_mixture is not None:
        _record_mixture(trainer.data_mixture, out)
    metric_logger = MetricLogger(out, enabled=info.is_main, tensorboard=config["train"]["tensorboard"],
                                 resume_iteration=trainer.iteration if resume else None)
    try:
        with _StopFlag() as stop:
            summary = _run_epochs(trainer, metric_logger, stop)
    finally:
        metric_logger.close()
    result = {"output_dir": str(out), "checkpoint": str(trainer.checkpoint_path()), "epoch": trainer.epoch,
              "iteration": trainer.iteration, "total_iterations": trainer.total_iters,
              "world_size": info.world_size, "data_mixture": trainer.data_mixture, "metrics": None, **summary}
    finished = trainer.iteration >= trainer.total_iters
    if finished and config["train"]["evaluate"]:
        result["metrics"] = _final_evaluation(config, trainer, val_dataset, out)
    D.barrier()
    return result


def _record_mixture(mixture: Mapping[str, Any], out: Path) -> None:
    """Log the mixture once and keep it beside the run's config (for a model card)."""
    logger.info("training data: %s", format_mixture_summary(mixture))
    atomic_write_text(out / "data_mixture.json", json.dumps(mixture, indent=2) + "\n")


def _final_evaluation(config: Dict[str, Any], trainer: _Trainer, val_dataset, out: Path):
    val = val_dataset if val_dataset is not None else build_dataset(config["data"]["val"], "data.val")
    if val is None or not trainer.info.is_main:
        return None
    ev = EvalSettings.from_config(config)
    val = take_first(val, ev.limit)
    from pomona.engine.evaluate import evaluate

    model = trainer.model
    if trainer.ema is not None:  # evaluate what prediction will use: the averaged weights
        model = copy.deepcopy(trainer.model)
        model.load_state_dict(trainer.ema.state_dict())
    metrics = evaluate(model, val, device=trainer.device, categories=trainer.categories, out_dir=out / "eval",
                       **ev.evaluate_kwargs())
    return metrics
