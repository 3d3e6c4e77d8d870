"""The papers' tables and figures as thin runners over :func:`~pomona.engine.train.train` and
:func:`~pomona.engine.evaluate.evaluate`.

* ``ablation`` -- the segmentation paper's Table 3 (baseline, +EfficientNetV2, +Att in the mask-feature
  branch, +Att in the kernel branch, both): F1 and mAP per row.
* ``compare`` -- its Table 2: models x F1 / mAP / mIoU / FLOPs / Params / FPS.
* ``learning-curve`` -- the detection paper's Fig. 5: AP on the validation data vs training-set size,
  repeated on random subsets (mean +- std).
* ``foreground`` -- the detection paper's Original-RGB vs Foreground-RGB (depth-based background removal).

An experiment is a YAML file (``configs/experiments/*.yaml``)::

    experiment: compare                  # the runner it is for
    base_config: ../cpu_synthetic.yaml   # a training config (relative to this file)
    overrides: [solver.epochs=1]         # applied to the base config (then the command line's)
    output_dir: runs/experiments/compare_cpu
    rows:                                # one trained and evaluated model each
      - {name: SOLOv2, model: solov2_r50, kwargs: {}, overrides: [], paper: {f1: 86.1, ...}}

Each row trains in ``OUT/rows/<row>/`` (resuming an interrupted training), is evaluated with the
config's ``eval`` settings on the validation data, and writes ``OUT/rows/<row>/result.json``
atomically as soon as it is done; a rerun skips rows whose result exists (``force`` redoes them) and
refuses to mix in a row that was run with a different config. ``checkpoints`` maps row names to
checkpoints to evaluate instead of training.

"mAP" in the tables is AP at IoU 0.5 by pycocotools (mask AP50 for models with masks, box AP50 for
box-only models), the COCO AP (0.5:0.95) is given beside it; F1 and mIoU (= TP / (TP + FP + FN), as
the segmentation paper writes it) are at IoU ``eval.iou_threshold`` and the score threshold
``eval.score_threshold`` or, when that is null, the one maximising F1 on the validation data itself
(recorded per row with how it was chosen).
"""

from __future__ import annotations

import copy
import dataclasses
import io
import json
import math
import re
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import numpy as np
import yaml

from pomona.data.sample import Sample
from pomona.engine.config import EvalSettings, apply_overrides, load_config, merge_config, validate_config
from pomona.errors import ConfigError
from pomona.utils.io import atomic_write_bytes, atomic_write_text

__all__ = [
    "EXPERIMENT_KINDS",
    "PAPER_TABLE2",
    "PAPER_TABLE3",
    "PAPER_FOREGROUND",
    "DETECTION_PAPER_SIZES",
    "Row",
    "load_experiment",
    "run_rows",
    "row_summary",
    "run_ablation",
    "run_compare",
    "compare_bar_chart",
    "compare_pr_plot",
    "run_learning_curve",
    "run_foreground",
    "ForegroundSamples",
    "training_subset",
]

EXPERIMENT_KINDS = ("ablation", "compare", "learning-curve", "foreground")

#: The segmentation paper's Table 2 (its own orchard data, RTX 3090), in %, GFLOPs, M params, FPS, in its
#: row order. (The differences its text quotes, e.g. +7.9 mIoU over YOLACT, agree with every cell.)
PAPER_TABLE2: Dict[str, Dict[str, float]] = {
    "mask_rcnn_r50_fpn": {"f1": 88.3, "map": 87.8, "miou": 82.1, "gflops": 186.0, "params_m": 43.97, "fps": 28.2},
    "mask_scoring_rcnn_r50_fpn": {"f1": 87.9, "map": 88.0, "miou": 80.5, "gflops": 225.0, "params_m": 60.23,
                                  "fps": 26.7},
    "yolact_r50_fpn": {"f1": 86.2, "map": 85.7, "miou": 75.3, "gflops": 61.427, "params_m": 34.73, "fps": 51.4},
    "solov2_r50": {"f1": 86.1, "map": 86.5, "miou": 79.4, "gflops": 178.0, "params_m": 46.23, "fps": 30.2},
    "solov2_effv2s_att": {"f1": 88.5, "map": 90.1, "miou": 83.2, "gflops": 147.0, "params_m": 44.29, "fps": 29.5},
}
#: Its Table 3 (F1, mAP in %), keyed by the row names of ``configs/experiments/ablation_*.yaml``.
PAPER_TABLE3: Dict[str, Dict[str, float]] = {
    "baseline": {"f1": 86.1, "map": 86.5},
    "+EfficientNetV2": {"f1": 86.6, "map": 86.7},
    "+Att mask-feature": {"f1": 86.6, "map": 87.7},
    "+Att kernel": {"f1": 87.8, "map": 89.0},
    "both": {"f1": 88.5, "map": 90.1},
}
#: The detection paper's AP (Kinect V2 orchard data, TP at IoU >= 0.7), Original-RGB / Foreground-RGB.
PAPER_FOREGROUND: Dict[str, Dict[str, float]] = {
    "faster_rcnn_zf": {"original": 0.787, "foreground": 0.805},
    "faster_rcnn_vgg16": {"original": 0.871, "foreground": 0.893},
}
#: The detection paper's training-set sizes (Fig. 5), each repeated 5 times.
DETECTION_PAPER_SIZES = (10, 20, 50, 100, 200, 300, 400, 560)

_EXPERIMENT_KEYS = {"experiment", "base_config", "overrides", "output_dir", "rows", "sizes", "repeats",
                    "subset_seed", "equal_iterations", "max_depth", "keep_missing", "min_visible", "description"}
_ROW_KEYS = {"name", "model", "kwargs", "overrides", "paper", "checkpoint"}
RESULT_FILE = "result.json"


# ---------------------------------------------------------------------------------------- rows
@dataclasses.dataclass
class Row:
    """One trained-and-evaluated model of a table.

    ``kwargs`` are merged over the base config's ``model.kwargs``; ``overrides`` are ``key=value``
    strings applied after the experiment's; ``paper`` holds the paper's numbers for this row.
    """

    name: str
    model: Optional[str] = None  # None: the base config's model
    kwargs: Dict[str, Any] = dataclasses.field(default_factory=dict)
    overrides: List[str] = dataclasses.field(default_factory=list)
    paper: Dict[str, Any] = dataclasses.field(default_factory=dict)
    checkpoint: Optional[str] = None  # evaluate this checkpoint instead of training

    @classmethod
    def from_dict(cls, data: Any, source: Any) -> "Row":
        if isinstance(data, str):
            data = {"name": data, "model": data}
        if not isinstance(data, Mapping) or not data.get("name"):
            raise ConfigError(f"each row must be a mapping with a name, got {data!r}", source)
        unknown = set(data) - _ROW_KEYS
        if unknown:
            raise ConfigError(f"row {data['name']!r}: unknown keys {sorted(unknown)} (known: {sorted(_ROW_KEYS)})",
                              source)
        overrides = data.get("overrides") or []
        if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
            raise ConfigError(f"row {data['name']!r}: overrides must be a list of 'key=value' strings", source)
        return cls(name=str(data["name"]), model=data.get("model"), kwargs=dict(data.get("kwargs") or {}),
                   overrides=list(overrides), paper=dict(data.get("paper") or {}), checkpoint=data.get("checkpoint"))


def row_slug(name: str) -> str:
    """A folder name for a row: ``+Att kernel`` -> ``Att_kernel``."""
    slug = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_.")
    return slug or "row"


def row_config(base: Mapping[str, Any], row: Row, source: Any = None) -> Dict[str, Any]:
    """The complete training config of one row: the base, the row's model and kwargs, its overrides.

    A row naming another model than the base config's keeps only the input size (``min_size``,
    ``max_size``) of the base ``model.kwargs``: the other options belong to the base model's builder.
    """
    config = copy.deepcopy(dict(base))
    if row.model:
        if row.model != config["model"]["name"]:
            config["model"]["kwargs"] = {k: v for k, v in (config["model"].get("kwargs") or {}).items()
                                         if k in ("min_size", "max_size")}  # input size carries over
        config["model"]["name"] = row.model
    config = merge_config(config, {"model": {"kwargs": row.kwargs}})
    config = apply_overrides(config, row.overrides)
    return validate_config(config, source or f"row {row.name!r}")


# ----------------------------------------------------------------------------------- experiments
def load_experiment(path: Any, overrides: Sequence[str] = (), kind: Optional[str] = None) -> Dict[str, Any]:
    """Read an experiment YAML: returns its keys with ``base`` (the complete base training config,
    the experiment's then the given ``overrides`` applied) and ``rows`` as :class:`Row`.

    Raises:
        ConfigError: unknown keys, a runner mismatch or a bad base config, naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError("experiment file not found", path)
    try:
        spec = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"not valid YAML ({str(exc).splitlines()[0]})", path) from None
    if not isinstance(spec, dict):
        raise ConfigError("an experiment file must be a mapping", path)
    unknown = set(spec) - _EXPERIMENT_KEYS
    if unknown:
        raise ConfigError(f"unknown keys {sorted(unknown)} (known: {sorted(_EXPERIMENT_KEYS)})", path)
    if kind is not None and spec.get("experiment", kind) != kind:
        raise ConfigError(f"this file defines a {spec['experiment']!r} experiment, not {kind!r}", path)
    base_path = spec.get("base_config")
    base_path = (path.parent / base_path).resolve() if base_path else None
    all_overrides = list(spec.get("overrides") or []) + list(overrides)
    spec["base"] = load_config(base_path, all_overrides)
    spec["base_config"] = str(base_path) if base_path else None
    spec["overrides"] = all_overrides
    spec["rows"] = [Row.from_dict(r, path) for r in spec.get("rows") or []]
    names = [r.name for r in spec["rows"]]
    if len(set(map(row_slug, names))) != len(names):
        raise ConfigError(f"row names must be distinct (as folder names): {names}", path)
    return spec


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=_json_default))


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    return str(obj)


def _device(config: Mapping[str, Any]) -> str:
    device = config["train"]["device"]
    if device == "auto":
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def _eval_kwargs(config: Mapping[str, Any]) -> Dict[str, Any]:
    return EvalSettings.from_config(config).evaluate_kwargs()


def _val_dataset(config: Mapping[str, Any], given: Optional[Sequence[Sample]]) -> Sequence[Sample]:
    from pomona.engine.data import build_dataset, take_first

    val = given if given is not None else build_dataset(config["data"]["val"], "data.val")
    if val is None:
        raise ConfigError("an experiment needs validation data: set data.val.source", "data.val")
    return take_first(val, EvalSettings.from_config(config).limit)


def row_summary(metrics: Mapping[str, Any]) -> Dict[str, Any]:
    """The table's numbers from an :func:`~pomona.engine.evaluate.evaluate` result (fractions, not %).

    ``map`` is AP50 by pycocotools on masks (``segm``) when the model and data have masks, else on
    boxes; ``coco_ap`` is AP at IoU 0.5:0.95 of the same kind; ``ap_iou`` is the area under the
    P-R curve at ``iou_threshold`` (the detection paper's AP when that is 0.7).
    """
    kind = metrics["iou_type"]
    coco = metrics["segm"] if kind == "segm" else metrics["bbox"]
    paper, flops, timing = metrics["paper"], metrics.get("flops") or {}, metrics["timing"]
    return {
        "map_metric": "mask AP50" if kind == "segm" else "box AP50",
        "map": coco["AP50"], "coco_ap": coco["AP"], "ap75": coco["AP75"], "box_ap50": metrics["bbox"]["AP50"],
        "ap_iou": paper.get("ap"), "iou_threshold": paper["iou_threshold"],
        "f1": paper["f1"], "precision": paper["precision"], "recall": paper["recall"],
        "miou": paper["miou_paper"], "mean_matched_iou": paper["mean_matched_iou"],
        "score_threshold": paper["score_threshold"], "threshold_source": paper["threshold_source"],
        "params_m": metrics["params"] / 1e6, "gflops": flops.get("gflops"), "gmacs": flops.get("gmacs"),
        "flops_input_hw": flops.get("input_hw"), "fps": timing.get("fps_total"), "fps_model": timing.get("fps_model"),
        "num_images": metrics["num_images"], "num_gt": metrics["num_gt"],
    }


def _threshold_note(config: Mapping[str, Any]) -> str:
    threshold = EvalSettings.from_config(config).score_threshold
    if threshold is None:
        return ("score threshold chosen per row to maximise F1 on the validation data itself (optimistic; set "
                "eval.score_threshold to use a fixed one)")
    return f"score threshold fixed by eval.score_threshold = {threshold}"


#: Settings that do not change a row's numbers: a rerun may differ in them and still reuse the result.
_RUN_ONLY = {"train": ("progress", "log_every", "tensorboard", "device"), "data": ("num_workers",),
             "eval": ("max_overlays",)}


def _comparable(config: Optional[Mapping[str, Any]]) -> Optional[Dict[str, Any]]:
    if config is None:
        return None
    out = copy.deepcopy(dict(config))
    for section, keys in _RUN_ONLY.items():
        for key in keys:
            (out.get(section) or {}).pop(key, None)
    return out


def run_row(row: Row, config: Dict[str, Any], out_dir: Path, *, train_dataset: Optional[Sequence[Sample]] = None,
            val_dataset: Optional[Sequence[Sample]] = None, force: bool = False,
            extra: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
    """Train (or load ``row.checkpoint``) and evaluate one row; write ``<out_dir>/result.json``.

    Returns the result dict (``skipped`` True when an earlier result was reused).
    """
    from pomona.engine.checkpoint import load_model
    from pomona.engine.evaluate import evaluate
    from pomona.engine.train import LAST_CHECKPOINT, train

    result_path = out_dir / RESULT_FILE
    config = merge_config(config, {"output_dir": str(out_dir), "train": {"evaluate": False}})
    stored_config = _jsonable(config)
    if result_path.is_file() and not force:
        done = json.loads(result_path.read_text(encoding="utf-8"))
        if _comparable(done.get("config")) != _comparable(stored_config) or \
                done.get("checkpoint_given") != row.checkpoint:
            raise ConfigError(f"row {row.name!r} was run with a different config or checkpoint; pass --force to "
                              f"redo it or choose another output folder", result_path)
        return dict(done, skipped=True)
    training = None
    checkpoint = row.checkpoint
    if checkpoint is None:
        resume = not force and (out_dir / LAST_CHECKPOINT).is_file()  # an interrupted row continues
        training = train(config, train_dataset=train_dataset, resume=resume, out_dir=out_dir)
        budget = config["train"]["stop_after_iters"]
        if training["stopped_early"] and not (budget is not None and training["iteration"] >= budget):
            # interrupted (Ctrl-C): the checkpoint is saved; no result, so a rerun resumes this row
            raise KeyboardInterrupt(f"row {row.name!r} interrupted at iteration {training['iteration']}; "
                                    f"rerun the experiment to resume it from {out_dir / LAST_CHECKPOINT}")
        training = {k: training[k] for k in ("epoch", "iteration", "total_iterations", "stopped_early",
                                             "train_time_s", "images_per_s", "last_losses")}
        training["resumed"] = resume
        checkpoint = str(out_dir / LAST_CHECKPOINT)
    device = _device(config)
    model = load_model(checkpoint, device=device)
    metrics = evaluate(model, _val_dataset(config, val_dataset), device=device, out_dir=out_dir / "eval",
                       **_eval_kwargs(config))
    result = {
        "name": row.name, "model": config["model"]["name"], "kwargs": config["model"]["kwargs"],
        "checkpoint": checkpoint, "checkpoint_given": row.checkpoint, "trained": training is not None,
        "result_file": str(result_path),
        "training": training, "config": stored_config, "paper": row.paper,
        "threshold": {"score_threshold": metrics["paper"]["score_threshold"],
                      "source": metrics["paper"]["threshold_source"], "how": _threshold_note(config)},
        "summary": row_summary(metrics), "metrics": _jsonable(metrics), **dict(extra or {}),
    }
    atomic_write_text(result_path, json.dumps(result, indent=2, default=_json_default))
    return dict(result, skipped=False)


def run_rows(rows: Sequence[Row], base: Mapping[str, Any], out_dir: Any, *,
             train_dataset: Optional[Sequence[Sample]] = None, val_dataset: Optional[Sequence[Sample]] = None,
             checkpoints: Optional[Mapping[str, str]] = None, force: bool = False,
             log: Optional[Callable[[str], None]] = None) -> List[Dict[str, Any]]:
    """:func:`run_row` for each row, in order, in ``out_dir/rows/<row>/``."""
    checkpoints = dict(checkpoints or {})
    unknown = set(checkpoints) - {r.name for r in rows}
    if unknown:
        raise ConfigError(f"--checkpoints names rows that do not exist: {sorted(unknown)} "
                          f"(rows: {[r.name for r in rows]})", "--checkpoints")
    results = []
    for row in rows:
        if row.name in checkpoints:
            row = dataclasses.replace(row, checkpoint=checkpoints[row.name])
        config = row_config(base, row)
        result = run_row(row, config, Path(out_dir) / "rows" / row_slug(row.name), train_dataset=train_dataset,
                         val_dataset=val_dataset, force=force)
        if log is not None:
            s = result["summary"]
            log(f"{row.name}: {'skipped (done)' if result['skipped'] else 'done'}  F1 {_pct(s['f1'])}  "
                f"{s['map_metric']} {_pct(s['map'])}")
        results.append(result)
    return results


# ------------------------------------------------------------------------------------ formatting
def _pct(value: Optional[float]) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{100 * value:.1f}"


def _num(value: Optional[float], fmt: str = "{:.2f}") -> str:
    if value is None:
        return "-"
    return fmt.format(value) if abs(value) >= 1 or value == 0 else f"{value:.2g}"  # keep tiny models readable


def _paper(row: Mapping[str, Any], key: str, fmt: str = "{:.1f}") -> str:
    value = (row.get("paper") or {}).get(key)
    return "-" if value is None else fmt.format(value)


def _map_note(results: Sequence[Mapping[str, Any]]) -> str:
    kinds = sorted({r["summary"]["map_metric"] for r in results})
    return (f"mAP = AP at IoU 0.5 by pycocotools (here: {' / '.join(kinds)}; mask AP50 for models with masks, box "
            f"AP50 for box-only models; mean over classes); COCO AP = AP at IoU 0.5:0.95 of the same "
            f"kind. F1 and mIoU (= TP/(TP+FP+FN), the segmentation paper's definition) at IoU "
            f"{results[0]['summary']['iou_threshold']}.")


def _header(title: str, results: Sequence[Mapping[str, Any]]) -> List[str]:
    first = results[0]
    lines = [f"# {title}", "",
             f"Validation data: {first['summary']['num_images']} images, {first['summary']['num_gt']} instances. "
             + _map_note(results), "",
             f"Threshold: {first['threshold']['how']}.", ""]
    return lines


_PAPER_NOTE = ("Columns marked *paper* are the paper's own numbers on its real orchard data and hardware "
               "(not measured here); the other columns are measured on this run's data and machine.")


def compare_markdown(results: Sequence[Mapping[str, Any]], title: str = "Model comparison (Table 2)") -> str:
    """Table 2 layout: Model | F1 | mAP | mIoU | GFLOPs | Params | FPS (+ COCO AP, the paper's numbers)."""
    lines = _header(title, results)
    lines += ["| Model | F1 | mAP | COCO AP | mIoU | GFLOPs | Params (M) | FPS | paper F1 | paper mAP | paper mIoU | "
              "paper GFLOPs | paper Params (M) | paper FPS |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        s = r["summary"]
        box_only = " (box)" if s["map_metric"] == "box AP50" else ""
        lines.append(f"| {r['name']} (`{r['model']}`) | {_pct(s['f1'])} | {_pct(s['map'])}{box_only} | "
                     f"{_pct(s['coco_ap'])} | "
                     f"{_pct(s['miou'])} | {_num(s['gflops'], '{:.1f}')} | {_num(s['params_m'])} | "
                     f"{_num(s['fps'], '{:.2f}')} | {_paper(r, 'f1')} | {_paper(r, 'map')} | {_paper(r, 'miou')} | "
                     f"{_paper(r, 'gflops', '{:.0f}')} | {_paper(r, 'params_m', '{:.2f}')} | "
                     f"{_paper(r, 'fps')} |")
    hw = results[0]["summary"].get("flops_input_hw")
    lines += ["", f"GFLOPs by torch's counter (2 FLOPs per multiply-add) at input {hw}; FPS = 1 / (model + "
                  "post-processing time) per image on the machine that ran this experiment, batch 1, I/O excluded, the first eval.fps_warmup images not "
                  "timed (- when none was left). (box): a box-only model, its mAP and mIoU are on boxes.", "",
              "Figures: `compare.png` (the paper's Fig. 8: F1, mAP and mIoU per model, ours beside the paper's) "
              "and `compare_pr.png` (its Fig. 9: the P-R curves of all models on one plot, each operating "
              "point marked).", "",
              _PAPER_NOTE]
    return "\n".join(lines) + "\n"


def ablation_markdown(results: Sequence[Mapping[str, Any]], title: str = "Ablation (Table 3)") -> str:
    """Table 3 layout: Row | model and options | F1 | mAP (+ COCO AP, the paper's F1 / mAP)."""
    lines = _header(title, results)
    lines += ["| Row | Model | F1 | mAP | COCO AP | Params (M) | paper F1 | paper mAP |",
              "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        s = r["summary"]
        options = ", ".join(f"{k}={v}" for k, v in r["kwargs"].items() if k not in ("min_size", "max_size"))
        lines.append(f"| {r['name']} | `{r['model']}`{' (' + options + ')' if options else ''} | {_pct(s['f1'])} | "
                     f"{_pct(s['map'])} | {_pct(s['coco_ap'])} | {_num(s['params_m'])} | {_paper(r, 'f1')} | "
                     f"{_paper(r, 'map')} |")
    lines += ["", _PAPER_NOTE]
    return "\n".join(lines) + "\n"


def _png(fig) -> bytes:
    buffer = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buffer, format="png")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buffer.getvalue()


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def bar_chart(results: Sequence[Mapping[str, Any]], title: str) -> bytes:
    """Grouped bars of F1, mAP, COCO AP (and mIoU) per row, as PNG bytes."""
    plt = _pyplot()
    keys = [("f1", "F1"), ("map", "mAP (AP50)"), ("coco_ap", "COCO AP"), ("miou", "mIoU")]
    x = np.arange(len(results))
    width = 0.8 / len(keys)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(results) + 2), 4), dpi=100)
    for i, (key, label) in enumerate(keys):
        values = [100 * (r["summary"][key] or 0.0) for r in results]
        offset = x + (i - (len(keys) - 1) / 2) * width
        ax.bar(offset, values, width, label=label, color=f"C{i}")
        paper = [(r.get("paper") or {}).get(key) for r in results]
        if any(v is not None for v in paper):  # the paper's numbers on its own data, for orientation
            ax.plot(offset, [np.nan if v is None else v for v in paper], "_", ms=12, mew=2, color=f"C{i}",
                    label=f"paper {label} (its data)")
    ax.set_xticks(x, [r["name"] for r in results], rotation=20, ha="right", fontsize=8)
    ax.set(ylabel="%", ylim=(0, 100), title=title)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)


_FIG8_METRICS = (("f1", "F1"), ("map", "mAP"), ("miou", "mIoU"))


def compare_bar_chart(results: Sequence[Mapping[str, Any]], title: str) -> bytes:
    """The segmentation paper's Fig. 8: F1, mAP and mIoU per model as bars, each measured bar (solid)
    beside the paper's (hatched, labelled "paper") where the row has the paper's number; PNG bytes."""
    plt = _pyplot()
    x = np.arange(len(results))
    has_paper = any((r.get("paper") or {}).get(k) is not None for r in results for k, _ in _FIG8_METRICS)
    sources = ("ours", "paper") if has_paper else ("ours",)
    bars = [(key, label, source) for key, label in _FIG8_METRICS for source in sources]
    width = 0.84 / len(bars)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.7 * len(results) + 2), 4.2), dpi=100)
    for i, (key, label, source) in enumerate(bars):
        colour = f"C{[k for k, _ in _FIG8_METRICS].index(key)}"
        if source == "ours":
            values = [100 * (r["summary"][key] or 0.0) for r in results]
            style = dict(color=colour, label=f"{label} (ours)")
        else:
            values = [np.nan if (r.get("paper") or {}).get(key) is None else r["paper"][key] for r in results]
            style = dict(color=colour, alpha=0.45, hatch="//", edgecolor=colour, label=f"{label} (paper, its data)")
        offset = x + (i - (len(bars) - 1) / 2) * width
        ax.bar(offset, values, width, **style)
        for xi, v in zip(offset, values):
            if not np.isnan(v):
                ax.text(xi, v + 0.8, f"{v:.1f}", ha="center", va="bottom", fontsize=5.5, rotation=90)
    ax.set_xticks(x, [r["name"] for r in results], rotation=15, ha="right", fontsize=8)
    ax.set(ylabel="%", ylim=(0, 110), title=f"{title}: F1, mAP, mIoU (Fig. 8)")
    ax.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.22))
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)


def compare_pr_plot(results: Sequence[Mapping[str, Any]], title: str) -> bytes:
    """The segmentation paper's Fig. 9: the P-R curve of every model on one plot (at the evaluation's
    IoU threshold), each row's operating point (its score threshold) marked; PNG bytes. Rows whose
    result has no curve (written before curves were recorded) are listed as such in the legend."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.5), dpi=100)
    for i, r in enumerate(results):
        curve = (r.get("metrics") or {}).get("pr_curve")
        s = r["summary"]
        if not curve or not curve["recall"]:
            ax.plot([], [], color=f"C{i}", label=f"{r['name']} (no curve recorded)")
            continue
        ap = "" if s.get("ap_iou") is None else f", AP {100 * s['ap_iou']:.1f}"
        ax.plot(curve["recall"], curve["precision"], color=f"C{i}", lw=1.5, label=f"{r['name']}{ap}")
        ax.plot([s["recall"]], [s["precision"]], "o", color=f"C{i}", ms=4)
    iou = results[0]["summary"]["iou_threshold"] if results else 0.5
    ax.set(xlabel="Recall", ylabel="Precision", xlim=(0, 1.02), ylim=(0, 1.02),
           title=f"{title}: P-R at IoU {iou} (Fig. 9)")
    ax.legend(fontsize=7, loc="lower left")
    ax.grid(alpha=0.3)
    return _png(fig)


def _write_outputs(out_dir: Path, name: str, markdown: str, payload: Mapping[str, Any], png: bytes) -> Dict[str, str]:
    files = {"markdown": str(out_dir / f"{name}.md"), "json": str(out_dir / f"{name}.json"),
             "plot": str(out_dir / f"{name}.png")}
    atomic_write_text(out_dir / f"{name}.md", markdown)
    atomic_write_text(out_dir / f"{name}.json", json.dumps(dict(payload, files=files), indent=2,
                                                           default=_json_default))
    atomic_write_bytes(out_dir / f"{name}.png", png)
    return files


def _slim(result: Mapping[str, Any]) -> Dict[str, Any]:
    """A row for the experiment JSON: everything but the per-row evaluation details (in its result.json)."""
    return {k: v for k, v in result.items() if k != "metrics"}


def _payload(kind: str, spec: Mapping[str, Any], results: Sequence[Mapping[str, Any]], **more: Any) -> Dict[str, Any]:
    return {"experiment": kind, "base_config": spec.get("base_config"), "overrides": spec.get("overrides", []),
            "threshold_policy": results[0]["threshold"]["how"] if results else None,
            "map_metric": sorted({r["summary"]["map_metric"] for r in results}),
            "paper_numbers": "the 'paper' entries are the papers' own results on their real data, not measured here",
            "rows": [dict(_slim(r), metrics=r["metrics"]) for r in results], **more}


def _base_spec(base: Optional[Mapping[str, Any]], spec: Optional[Mapping[str, Any]]) -> Dict[str, Any]:
    spec = dict(spec or {})
    if base is not None:
        spec["base"] = base
    if "base" not in spec:
        raise ConfigError("an experiment needs a base training config", "experiment")
    return spec


def run_ablation(spec: Mapping[str, Any], out_dir: Any, **kwargs: Any) -> Dict[str, Any]:
    """Table 3: train and evaluate ``spec["rows"]``; write ``ablation.{md,json,png}`` in ``out_dir``.

    ``kwargs`` go to :func:`run_rows` (datasets, ``checkpoints``, ``force``, ``log``).
    """
    return _table_experiment("ablation", spec, out_dir, ablation_markdown, PAPER_TABLE3, **kwargs)


def run_compare(spec: Mapping[str, Any], out_dir: Any, **kwargs: Any) -> Dict[str, Any]:
    """Table 2: train and evaluate each model row; write ``compare.{md,json,png}`` in ``out_dir``."""
    return _table_experiment("compare", spec, out_dir, compare_markdown, PAPER_TABLE2, **kwargs)


def _table_experiment(kind: str, spec: Mapping[str, Any], out_dir: Any, markdown: Callable, paper_defaults,
                      **kwargs: Any) -> Dict[str, Any]:
    spec = _base_spec(None, spec)
    rows = [r if r.paper else dataclasses.replace(r, paper=dict(paper_defaults.get(r.name if kind == "ablation"
                                                                                   else (r.model or ""), {})))
            for r in spec["rows"]]
    if not rows:
        raise ConfigError("the experiment has no rows", "rows")
    out = Path(out_dir)
    results = run_rows(rows, spec["base"], out, **kwargs)
    if kind == "ablation":
        title = "Ablation (segmentation paper, Table 3 rows)"
        files = _write_outputs(out, kind, markdown(results, title), _payload(kind, spec, results),
                               bar_chart(results, title))
        return {"experiment": kind, "rows": [_slim(r) for r in results], "files": files}
    title = "Model comparison (segmentation paper, Table 2 columns)"
    files = _write_outputs(out, kind, markdown(results, title), _payload(kind, spec, results),
                           compare_bar_chart(results, "Model comparison"))
    files["pr_plot"] = str(out / f"{kind}_pr.png")
    atomic_write_bytes(out / f"{kind}_pr.png", compare_pr_plot(results, "Model comparison"))
    return {"experiment": kind, "rows": [_slim(r) for r in results], "files": files}


# ------------------------------------------------------------------------------- learning curve
def training_subset(dataset: Sequence[Sample], size: int, subset_seed: int) -> Sequence[Sample]:
    """``size`` images drawn at random (seeded) from ``dataset``, exactly as ``data.train.limit=size``
    with ``data.train.subset_seed`` does in a training config (the subsets of one seed are nested)."""
    from pomona.engine.data import _limit  # the engine's own rule, so a row's config reproduces its subset

    return _limit(dataset, int(size), int(subset_seed), "data.train")


def learning_curve_rows(models: Sequence[Row], sizes: Sequence[int], repeats: int, subset_seed: int
                        ) -> List[Dict[str, Any]]:
    """The runs of a learning curve: one per (model, size, repeat), with ``data.train`` limit and seed."""
    runs = []
    for row in models:
        for size in sizes:
            for repeat in range(repeats):
                seed = int(subset_seed) + repeat  # repeat r uses permutation r for every size
                name = f"{row.name}@n{size}#r{repeat}"
                runs.append({"row": dataclasses.replace(
                    row, name=name, overrides=[*row.overrides, f"data.train.limit={size}",
                                               f"data.train.subset_seed={seed}"]),
                    "model_row": row.name, "size": int(size), "repeat": repeat, "subset_seed": seed})
    return runs


def run_learning_curve(spec: Mapping[str, Any], out_dir: Any, *, train_dataset: Optional[Sequence[Sample]] = None,
                       val_dataset: Optional[Sequence[Sample]] = None, checkpoints: Optional[Mapping[str, str]] = None,
                       force: bool = False, log: Optional[Callable[[str], None]] = None) -> Dict[str, Any]:
    """AP on the validation data vs training-set size (detection paper Fig. 5), mean +- std over repeats.

    ``spec`` keys: ``base``, ``rows`` (models; default the base config's), ``sizes`` (default
    :data:`DETECTION_PAPER_SIZES`, capped to the training-set size), ``repeats`` (default 5),
    ``subset_seed`` (default 0), ``equal_iterations`` (default False: every size trains the base
    config's epochs; True: epochs and milestones stretched so that every size trains about as many
    iterations as the full set, see :func:`scale_schedule`). Writes ``learning_curve.{md,json,png}``.
    """
    from pomona.engine.data import build_dataset

    spec = _base_spec(None, spec)
    base = spec["base"]
    full = train_dataset if train_dataset is not None else build_dataset(
        {**base["data"]["train"], "limit": None, "subset_seed": None})
    if full is None:
        raise ConfigError("no training data: set data.train.source", "data.train")
    sizes = _capped_sizes(spec.get("sizes") or DETECTION_PAPER_SIZES, len(full))
    repeats = int(spec.get("repeats") or 5)
    models = spec["rows"] or [Row(name=base["model"]["name"])]
    checkpoints = dict(checkpoints or {})
    results = []
    for run in learning_curve_rows(models, sizes, repeats, int(spec.get("subset_seed") or 0)):
        row = run["row"]
        if row.name in checkpoints:
            row = dataclasses.replace(row, checkpoint=checkpoints.pop(row.name))
        config = row_config(base, row)
        # a subset smaller than a batch still trains: the batch shrinks to the subset (recorded in the config)
        full_iters_per_epoch = len(full) // config["solver"]["batch_size"]
        config["solver"]["batch_size"] = min(config["solver"]["batch_size"], run["size"])
        if spec.get("equal_iterations"):
            scale_schedule(config["solver"], run["size"], full_iters_per_epoch)
        subset = training_subset(full, run["size"], run["subset_seed"])
        extra = {k: run[k] for k in ("model_row", "size", "repeat", "subset_seed")}
        extra["subset_image_ids"] = [int(subset[i].image_id) for i in range(len(subset))] if len(subset) <= 2000 \
            else None
        result = run_row(row, config, Path(out_dir) / "rows" / row_slug(row.name), train_dataset=subset,
                         val_dataset=val_dataset, force=force, extra=extra)
        if log is not None:
            log(f"{row.name}: {'skipped (done)' if result['skipped'] else 'done'}  "
                f"{result['summary']['map_metric']} {_pct(result['summary']['map'])}")
        results.append(result)
    if checkpoints:
        raise ConfigError(f"--checkpoints names runs that do not exist: {sorted(checkpoints)}", "--checkpoints")
    curve = aggregate_curve(results)
    out = Path(out_dir)
    files = _write_outputs(out, "learning_curve", learning_curve_markdown(curve, results, len(full),
                                                                   bool(spec.get("equal_iterations"))),
                           _payload("learning-curve", spec, results, sizes=sizes, repeats=repeats,
                                    train_set_size=len(full), equal_iterations=bool(spec.get("equal_iterations")),
                                    curve=curve),
                           learning_curve_plot(curve))
    return {"experiment": "learning-curve", "curve": curve, "rows": [_slim(r) for r in results], "files": files}


def scale_schedule(solver: Dict[str, Any], size: int, full_iters_per_epoch: int) -> None:
    """Stretch ``epochs`` and ``milestones`` (in place) so that training on ``size`` images takes about as
    many iterations as the schedule on the full training set (``full_iters_per_epoch`` x ``epochs``)."""
    factor = max(1, full_iters_per_epoch) / max(1, size // solver["batch_size"])
    solver["epochs"] = max(1, int(round(solver["epochs"] * factor)))
    solver["milestones"] = [int(round(m * factor)) for m in solver["milestones"]]


def _capped_sizes(sizes: Sequence[int], available: int) -> List[int]:
    if any(int(s) < 1 for s in sizes):
        raise ConfigError(f"training-set sizes must be >= 1, got {list(sizes)}", "sizes")
    capped = sorted({min(int(s), available) for s in sizes})
    return capped


_CURVE_KEYS = ("map", "coco_ap", "ap_iou", "f1")


def aggregate_curve(results: Sequence[Mapping[str, Any]]) -> List[Dict[str, Any]]:
    """Mean and (sample, ddof=1) std over repeats of each metric, per (model, size)."""
    groups: Dict[tuple, List[Mapping[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["model_row"], r["size"]), []).append(r)
    curve = []
    for (model, size), group in groups.items():
        point: Dict[str, Any] = {"model": model, "size": size, "repeats": len(group)}
        for key in _CURVE_KEYS:
            values = np.array([np.nan if g["summary"][key] is None else g["summary"][key] for g in group], float)
            point[key] = {"mean": float(np.nanmean(values)) if np.isfinite(values).any() else None,
                          "std": float(np.nanstd(values, ddof=1)) if np.isfinite(values).sum() > 1 else 0.0,
                          "values": [None if np.isnan(v) else float(v) for v in values]}
        curve.append(point)
    return curve


def learning_curve_markdown(curve: Sequence[Mapping[str, Any]], results: Sequence[Mapping[str, Any]],
                            train_set_size: int, equal_iterations: bool = False) -> str:
    lines = _header("Learning curve (detection paper, Fig. 5)", results)
    iou = results[0]["summary"]["iou_threshold"]
    lines += [f"Training subsets drawn at random from {train_set_size} images (seeded; repeat r uses the same "
              f"permutation for every size). Mean +- std (ddof 1) over repeats. Schedule: "
              + ("epochs stretched so every size trains as many iterations as the full set." if equal_iterations
                 else "the same number of epochs for every size (fewer iterations for smaller sets)."), "",
              f"| Model | Train images | Repeats | mAP (AP50) | COCO AP | AP at IoU {iou} | F1 |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for p in curve:
        cells = [f"{_pct(p[k]['mean'])} +- {_pct(p[k]['std'])}" for k in ("map", "coco_ap", "ap_iou", "f1")]
        lines.append(f"| {p['model']} | {p['size']} | {p['repeats']} | " + " | ".join(cells) + " |")
    lines += ["", "The detection paper's Fig. 5 (its own Kinect V2 data, Faster R-CNN) is a plot only; its reported "
                  "APs (full training set) are 0.787 (ZF) / 0.871 (VGG16) on Original-RGB at IoU 0.7."]
    return "\n".join(lines) + "\n"


def learning_curve_plot(curve: Sequence[Mapping[str, Any]]) -> bytes:
    """AP50 (mean +- std over repeats) vs training-set size per model, as PNG bytes."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4), dpi=100)
    for model in dict.fromkeys(p["model"] for p in curve):
        points = sorted((p for p in curve if p["model"] == model), key=lambda p: p["size"])
        x = [p["size"] for p in points]
        y = [100 * (p["map"]["mean"] or 0.0) for p in points]
        err = [100 * (p["map"]["std"] or 0.0) for p in points]
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=model)
    ax.set(xlabel="training images", ylabel="AP50 on validation (%)", ylim=(0, 100),
           title="AP vs training-set size (mean +- std)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _png(fig)


# ------------------------------------------------------------------------------------ foreground
class ForegroundSamples(Sequence):
    """A dataset wrapper for the foreground experiment, applied lazily to each sample.

    ``foreground=True``: the image becomes the Foreground-RGB of
    :func:`pomona.data.foreground.remove_background` (pixels with depth 0 or > ``max_depth``
    black, unless ``keep_missing``). Both arms (``foreground`` True and False) keep the same
    ground truth: the instances with at least ``min_visible`` of their mask (or box) inside the
    foreground, so that both are scored on the same apples (0 keeps every instance).
    """

    def __init__(self, samples: Sequence[Sample], *, foreground: bool, max_depth: float = 1.2,
                 keep_missing: bool = False, min_visible: float = 0.0):
        self.samples, self.foreground = samples, bool(foreground)
        self.max_depth, self.keep_missing, self.min_visible = float(max_depth), bool(keep_missing), float(min_visible)
        self.categories = getattr(samples, "categories", None)

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> Sample:
        from pomona.data.foreground import foreground_dataset

        if index < 0 or index >= len(self):
            raise IndexError(index)
        sample = self.samples[index]
        processed = next(foreground_dataset([sample], self.max_depth, keep_missing=self.keep_missing,
                                            min_visible=self.min_visible))
        if self.foreground:
            return processed
        return dataclasses.replace(sample, instances=processed.instances)


def run_foreground(spec: Mapping[str, Any], out_dir: Any, *, train_dataset: Optional[Sequence[Sample]] = None,
                   val_dataset: Optional[Sequence[Sample]] = None, checkpoints: Optional[Mapping[str, str]] = None,
                   force: bool = False, log: Optional[Callable[[str], None]] = None) -> Dict[str, Any]:
    """Original-RGB vs Foreground-RGB for each model row, trained and evaluated on the matching data.

    ``spec`` keys: ``base``, ``rows`` (models; default the base config's), ``max_depth`` (1.2 m),
    ``keep_missing`` (False), ``min_visible`` (0.0). Writes ``foreground.{md,json,png}``.
    """
    from pomona.engine.data import build_dataset

    spec = _base_spec(None, spec)
    base = spec["base"]
    options = {"max_depth": float(spec.get("max_depth") or 1.2), "keep_missing": bool(spec.get("keep_missing", False)),
               "min_visible": float(spec.get("min_visible") or 0.0)}
    train_data = train_dataset if train_dataset is not None else build_dataset(base["data"]["train"])
    val_data = _val_dataset(base, val_dataset)
    if train_data is None:
        raise ConfigError("no training data: set data.train.source", "data.train")
    checkpoints = dict(checkpoints or {})
    models = spec["rows"] or [Row(name=base["model"]["name"])]
    results = []
    for model_row in models:
        for arm in ("original", "foreground"):
            row = dataclasses.replace(model_row, name=f"{model_row.name}@{arm}",
                                      checkpoint=checkpoints.pop(f"{model_row.name}@{arm}", None))
            wrap = lambda d: ForegroundSamples(d, foreground=arm == "foreground", **options)  # noqa: E731
            paper = PAPER_FOREGROUND.get(model_row.model or base["model"]["name"], {})
            result = run_row(row, row_config(base, row), Path(out_dir) / "rows" / row_slug(row.name),
                             train_dataset=wrap(train_data), val_dataset=wrap(val_data), force=force,
                             extra={"model_row": model_row.name, "input": arm, "foreground_options": options,
                                    "paper": model_row.paper or ({"ap": paper[arm]} if arm in paper else {})})
            if log is not None:
                log(f"{row.name}: {'skipped (done)' if result['skipped'] else 'done'}  "
                    f"{result['summary']['map_metric']} {_pct(result['summary']['map'])}")
            results.append(result)
    if checkpoints:
        raise ConfigError(f"--checkpoints names runs that do not exist: {sorted(checkpoints)}", "--checkpoints")
    out = Path(out_dir)
    files = _write_outputs(out, "foreground", foreground_markdown(results, options),
                           _payload("foreground", spec, results, foreground_options=options),
                           foreground_plot(results))
    return {"experiment": "foreground", "rows": [_slim(r) for r in results], "files": files}


def foreground_markdown(results: Sequence[Mapping[str, Any]], options: Mapping[str, Any]) -> str:
    lines = _header("Original-RGB vs Foreground-RGB (detection paper)", results)
    iou = results[0]["summary"]["iou_threshold"]
    lines += [f"Foreground-RGB: pixels with depth > {options['max_depth']} m"
              f"{'' if options['keep_missing'] else ' or without depth (0)'} set to black, in training and "
              f"validation images. Both inputs are scored on the same ground truth (instances with >= "
              f"{options['min_visible']} of their pixels in the foreground).", "",
              f"| Model | Input | mAP (AP50) | COCO AP | AP at IoU {iou} | F1 | paper AP (IoU 0.7) |",
              "|---|---|---:|---:|---:|---:|---:|"]
    for r in results:
        s = r["summary"]
        ap = (r.get("paper") or {}).get("ap")
        paper_ap = "-" if ap is None else f"{ap:.3f}"
        arm = "Foreground-RGB" if r["input"] == "foreground" else "Original-RGB"
        lines.append(f"| {r['model_row']} (`{r['model']}`) | {arm} | {_pct(s['map'])} | {_pct(s['coco_ap'])} | "
                     f"{_pct(s['ap_iou'])} | {_pct(s['f1'])} | {paper_ap} |")
    lines += ["", "The paper's AP column: the detection paper's own results (Kinect V2 orchard data, Faster R-CNN, "
                  "TP at IoU >= 0.7), not measured here."]
    return "\n".join(lines) + "\n"


def foreground_plot(results: Sequence[Mapping[str, Any]]) -> bytes:
    """Grouped bars: per model, AP50 and F1 on Original-RGB vs Foreground-RGB, as PNG bytes."""
    plt = _pyplot()
    models = list(dict.fromkeys(r["model_row"] for r in results))
    groups = [("original", "map"), ("foreground", "map"), ("original", "f1"), ("foreground", "f1")]
    x = np.arange(len(models))
    width = 0.8 / len(groups)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * len(models) + 2), 4), dpi=100)
    for i, (arm, key) in enumerate(groups):
        values = [100 * (next((r["summary"][key] for r in results if r["model_row"] == m and r["input"] == arm), 0.0)
                         or 0.0) for m in models]
        ax.bar(x + (i - (len(groups) - 1) / 2) * width, values, width,
               label=f"{'Foreground' if arm == 'foreground' else 'Original'}-RGB {'AP50' if key == 'map' else 'F1'}",
               hatch="//" if key == "f1" else None, color="C1" if arm == "foreground" else "C0",
               alpha=1.0 if key == "map" else 0.6)
    ax.set_xticks(x, models, fontsize=8)
    ax.set(ylabel="%", ylim=(0, 100), title="Original-RGB vs Foreground-RGB")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)
