"""`pomona val CONFIG_OR_CKPT [key=value ...] [--data PATH] [--input-size N|WxH] [--json] [--out DIR]`.

The model is the checkpoint's, rebuilt from its ``model_name`` and ``model_kwargs`` at the input
size it was trained at. ``--input-size`` (or ``model.kwargs.min_size=/max_size=``) runs it at
another size; any other ``model.*`` override is refused rather than ignored.

A checkpoint target's stored config is data only (:func:`pomona.engine.checkpoint.stored_config`):
its ``imports`` and factory datasets are never used; where the evaluation data would have come from
a stored factory, the checkpoint is refused unless ``--data`` or ``data.val.*`` overrides replace it.

Outputs go to ``--out``, else to ``eval/`` in the run's ``output_dir`` (a YAML target) or in the current
folder (a checkpoint target) -- never beside the checkpoint, which may lie inside the installed package.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Dict, List

from pomona.cli._common import (add_inference_flags, add_input_size_flag, add_json_flag, add_overrides_argument,
                                add_threads_flag, apply_threads, emit, inference_config, to_json)
from pomona.errors import CheckpointError, ConfigError

ORDER = 41

_CHECKPOINT_SUFFIXES = (".pt", ".pth", ".ckpt")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "val",
        help="evaluate a checkpoint: COCO AP/AR, P/R/F1/mIoU, sizes, Params, FLOPs, FPS",
        description="Evaluate a trained model. Give a checkpoint (.pt) or the YAML config of a run "
                    "(its eval.checkpoint, else OUTPUT_DIR/checkpoint_last.pt is used).",
    )
    parser.add_argument("target", metavar="CONFIG_OR_CKPT", help="checkpoint file or YAML config")
    add_overrides_argument(parser, "config overrides (eval.*, data.val.*; of model.* only "
                                   "model.kwargs.min_size/max_size), also after the options")
    _add_options(parser)
    parser.set_defaults(func=run)


def _add_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", metavar="PATH", help="dataset to evaluate on (any format pomona reads)")
    parser.add_argument("--out", metavar="DIR",
                        help="where to write metrics.json, predictions.json, plots (default: eval/ in the run's "
                             "output_dir for a YAML config, eval/ in the current folder for a checkpoint)")
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: the config's train.device)")
    add_input_size_flag(parser, "evaluate at this network input size (default: the size the checkpoint was trained at)")
    add_inference_flags(parser, default="reference")
    add_threads_flag(parser)
    add_json_flag(parser)


def _fmt(value: Any, pct: bool = True) -> str:
    if value is None:
        return "-"
    return f"{100 * value:.1f}" if pct else f"{value:.3g}"


def summary_lines(m: Dict[str, Any]) -> List[str]:
    """Human-readable lines of an :func:`pomona.engine.evaluate.evaluate` result."""
    paper = m["paper"]
    lines = [f"images {m['num_images']}, ground truth {m['num_gt']}, predictions {m['num_predictions']}"]
    if m.get("input_size"):
        from pomona.engine.input_size import describe_input_size

        lines.append(f"input size: {describe_input_size(m['input_size'])}")
    if m.get("threads"):
        lines.append(f"threads: {m['threads']}")
    if m.get("inference"):
        path = m["inference"]
        lines.append(f"inference path: {path['precision']} {path['backend']}"
                     f"{' channels_last' if path['channels_last'] else ''}"
                     f"{' fused-BN' if path['fuse_bn'] else ''}"
                     f"{' box-paste' if path['fast_postprocess'] else ' full-paste'} (the AP below is this path's)")
    for kind in ("segm", "bbox"):
        s = m.get(kind)
        if s:
            lines.append(f"{'mask' if kind == 'segm' else 'box '} AP {_fmt(s['AP'])}  AP50 {_fmt(s['AP50'])}  "
                         f"AP75 {_fmt(s['AP75'])}  APs/m/l {_fmt(s['AP_small'])}/{_fmt(s['AP_medium'])}/"
                         f"{_fmt(s['AP_large'])}  AR100 {_fmt(s['AR100'])}")
    lines.append(
        f"paper ({m['iou_type']}, IoU>={paper['iou_threshold']}, score>={paper['score_threshold']:.3f} "
        f"[{paper['threshold_source']}]): AP {_fmt(paper['ap'])}  P {_fmt(paper['precision'])}  R {_fmt(paper['recall'])}  "
        f"F1 {_fmt(paper['f1'])}  mIoU(TP/(TP+FP+FN)) {_fmt(paper['miou_paper'])}  "
        f"mean matched IoU {_fmt(paper['mean_matched_iou'])}  (TP {paper['tp']}, FP {paper['fp']}, FN {paper['fn']})")
    for size, c in paper["per_size"].items():
        lines.append(f"  {size:<6} gt {c['num_gt']:>4}  P {_fmt(c['precision'])}  R {_fmt(c['recall'])}  "
                     f"F1 {_fmt(c['f1'])}")
    flops = m.get("flops") or {}
    t = m["timing"]
    lines.append(f"params {m['params'] / 1e6:.3f} M   GFLOPs {_fmt(flops.get('gflops'), False)} "
                 f"(GMACs {_fmt(flops.get('gmacs'), False)}) at {flops.get('input_hw')}")
    if t.get("images_timed"):
        lines.append(f"time per image: model {t['model_ms_per_image']:.1f} ms + post-processing "
                     f"{t['postprocess_ms_per_image']:.1f} ms -> FPS {t['fps_model']:.2f} (model) / "
                     f"{t['fps_total']:.2f} (total), {t['images_timed']} images timed")
    if m.get("files"):
        lines.append(f"written: {m['files']['metrics']}")
    return lines


def _resolve(args: argparse.Namespace):
    """-> (config, checkpoint path, checkpoint dict, what the config left out as code: key -> value).

    A checkpoint target's config is the one it stores, as data only (no imports, no factories) with
    the command line's overrides on top; a YAML target's is the user's file, trusted as it is.
    """
    from pomona.engine.checkpoint import load_checkpoint, stored_config
    from pomona.engine.config import EvalSettings, load_config
    from pomona.engine.train import LAST_CHECKPOINT

    target = Path(args.target)
    if target.suffix.lower() in _CHECKPOINT_SUFFIXES:
        data = load_checkpoint(target)
        base, left_out = stored_config(data)
        config = load_config(None, args.overrides, base=base)
        return config, target, data, left_out
    config = load_config(target, args.overrides)
    ckpt = EvalSettings.from_config(config).checkpoint or str(Path(config["output_dir"]) / LAST_CHECKPOINT)
    if not Path(ckpt).is_file():
        raise CheckpointError("no checkpoint to evaluate (set eval.checkpoint=PATH or train first)", ckpt)
    return config, Path(ckpt), load_checkpoint(ckpt), {}


def _out_dir(args: argparse.Namespace, config: Dict[str, Any]) -> Path:
    """``--out``; else a YAML run's ``output_dir/eval``; else ``eval/`` in the current folder.

    Never the checkpoint's folder: a checkpoint may lie inside an installed package (the built-in
    model in site-packages), a read-only mount or someone else's run.
    """
    if args.out:
        return Path(args.out)
    if Path(args.target).suffix.lower() not in _CHECKPOINT_SUFFIXES:
        return Path(config["output_dir"]) / "eval"
    return Path.cwd() / "eval"


def run(args: argparse.Namespace) -> int:
    from pomona.engine.checkpoint import check_stored_imports, model_from_checkpoint, refuse_code
    from pomona.engine.config import EvalSettings
    from pomona.engine.data import build_dataset, take_first
    from pomona.engine.evaluate import evaluate
    from pomona.engine.input_size import input_size_of, input_size_overrides, set_input_size
    from pomona.engine.train import import_config_modules
    from pomona.inference import prepare_inference

    threads = apply_threads(args)
    # The model comes from the checkpoint: a model.* override must take effect or be refused.
    size_request, size_source, args.overrides = input_size_overrides(args.overrides, args.input_size)
    config, ckpt_path, ckpt_data, left_out = _resolve(args)
    import_config_modules(config)  # the user's (file or overrides), never the checkpoint's
    check_stored_imports(ckpt_data, ckpt_path)  # before the data is read: refuse early
    if args.data:
        dataset = build_dataset({"source": "folder", "path": args.data, "kwargs": {}}, "--data")
    else:
        dataset = build_dataset(config["data"]["val"], "data.val")
    if dataset is None:
        stored_val = {k: v for k, v in left_out.items() if k.startswith("data.val.")}
        if stored_val:
            raise refuse_code(stored_val, ckpt_path, "pass --data PATH or data.val.* overrides, or evaluate with "
                                                     "the run's config file (pomona val CONFIG.yaml)")
        raise ConfigError("no evaluation data: pass --data PATH or set data.val.source", "data.val")
    ev = EvalSettings.from_config(config)
    dataset = take_first(dataset, ev.limit)
    device = args.device or config["train"]["device"]
    if device == "auto":
        import torch

        device = "cuda" if torch.cuda.is_available() else "cpu"
    model = model_from_checkpoint(ckpt_data, ckpt_path, device=device)
    if size_request is not None:
        set_input_size(model, *size_request)
    # Always through an inference path, so metrics.json says which one produced the AP.
    model = prepare_inference(model, inference_config(args), device)
    input_size = input_size_of(model)  # read off the model that runs, not off the request
    categories = ckpt_data.get("categories")
    out_dir = _out_dir(args, config)
    metrics = evaluate(model, dataset, device=device, categories=categories, out_dir=out_dir,
                       **ev.evaluate_kwargs())
    metrics["checkpoint"] = str(ckpt_path)
    metrics["threads"] = threads
    if input_size is not None:
        metrics["input_size"] = {**input_size, "source": size_source or "the checkpoint"}
    if metrics.get("files"):  # metrics.json, too, says which checkpoint at which size gave these numbers
        from pomona.utils.io import atomic_write_text

        atomic_write_text(metrics["files"]["metrics"], to_json(metrics) + "\n")
    emit(args, metrics, lambda m: "\n".join(summary_lines(m)))
    return 0
