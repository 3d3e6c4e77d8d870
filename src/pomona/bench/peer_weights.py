"""Trained weights for the benchmark's Ultralytics YOLO peers, built once and cached outside the repository.

With random weights a YOLO segmenter's boxes are nearly all full-frame, so its NMS and mask time
depend on the initialisation (24-48 ms by seed), not on what a deployed model does. The benchmark
therefore times YOLO rows with weights that Ultralytics itself trained, briefly, on pomona's
synthetic orchard scenes (exact visible-apple masks, written as YOLO polygons by
:func:`pomona.data.formats.yolo.write_yolo`): ``YOLO("<model>.yaml").train(...)`` from random
initialisation, no hub weights, no network access. The scenes use another data seed than the
benchmark frame (scene 0 of seed 0), so the frame timed is not a training image.

The weights are stored as a plain state dict (``torch.load(weights_only=True)``; no pickled
Ultralytics objects) in :func:`cache_dir` as ``<model>-<key>.pt``, where the key hashes everything
that determines the file: the model yaml as Ultralytics parses it, the :class:`YoloRecipe`, the
Ultralytics and pomona versions and :data:`RECIPE_VERSION`. A missing file is trained (the log says
so and roughly for how long); an unreadable or mismatched one is trained again; files are written
atomically. Ultralytics is a benchmark-only dependency; nothing else in pomona imports this module.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib.util
import json
import os
import shutil
import sys
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Any, Callable, Dict, Mapping, Optional, Sequence, Tuple

import torch

from pomona.errors import CheckpointError, ModelError

#: bump when the way the weights are made changes (data writing, training call, stored fields)
RECIPE_VERSION = 1
FORMAT = "pomona-bench-peer-weights"
#: training seconds per image-epoch of YOLOv8n-seg at imgsz 640 on 2 threads (about 1 CPU-second
#: an image measured on this project's 2-core AVX-512 VM); the estimate scales it by FLOPs, imgsz^2, threads
_SECONDS_PER_IMAGE_640_N = 0.55
_YOLOV8N_SEG_GFLOPS_640 = 12.6
#: seconds to render one synthetic 640x480 scene on one core
_RENDER_SECONDS_640x480 = 0.3


@dataclasses.dataclass(frozen=True)
class YoloRecipe:
    """How the peer weights are trained (every field is part of the cache key).

    The default is sized for a 2-core CPU: roughly 20 min for YOLOv8n-seg (YOLOv8s-seg about 4x
    that), 500 optimizer steps of batch 4 from random init, meant to give confident detections of
    apple size (not the near-full-frame boxes of random weights); it is not a tuned model. With
    ``epochs`` <= 10 Ultralytics' ``close_mosaic=10`` leaves mosaic off throughout: the model trains
    on whole letterboxed scenes, as the benchmark runs it.
    """

    scenes: int = 200  # training scenes (pomona.data.synthetic.SyntheticDataset)
    val_scenes: int = 16  # scenes Ultralytics validates on after the last epoch (the mask AP50 reported)
    scene_size: Tuple[int, int] = (640, 480)  # rendered width, height
    data_seed: int = 1  # the benchmark frame is scene 0 of seed 0: not a training image
    imgsz: int = 640
    epochs: int = 10
    batch: int = 4
    nbs: int = 4  # nominal batch: one optimizer step per batch (Ultralytics' 64 would accumulate 16 batches)
    seed: int = 0  # Ultralytics' training seed

    def describe(self) -> str:
        w, h = self.scene_size
        return (f"{self.scenes} synthetic {w}x{h} scenes (data seed {self.data_seed}), {self.epochs} epochs "
                f"at imgsz {self.imgsz}, batch {self.batch}")


DEFAULT_RECIPE = YoloRecipe()


def cache_dir() -> Path:
    """``$POMONA_CACHE/bench``, else ``$XDG_CACHE_HOME/pomona/bench``, else ``~/.cache/pomona/bench``."""
    root = os.environ.get("POMONA_CACHE")
    if root:
        return Path(root).expanduser() / "bench"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "pomona" / "bench"


def ultralytics_env() -> None:
    """Ultralytics offline and quiet, its settings file out of the home directory."""
    os.environ.setdefault("YOLO_OFFLINE", "1")
    os.environ.setdefault("YOLO_VERBOSE", "False")
    os.environ.setdefault("YOLO_CONFIG_DIR", os.path.join(tempfile.gettempdir(), "pomona-ultralytics"))


def _ultralytics_version() -> str:
    ultralytics_env()
    try:
        import ultralytics
    except ImportError:
        raise ModelError("trained YOLO peer weights need the benchmark-only package ultralytics "
                         "(or pass --peer-weights random)") from None
    return str(ultralytics.__version__)


def _model_yaml(model: str) -> Dict[str, Any]:
    ultralytics_env()
    from ultralytics.nn.tasks import yaml_model_load

    try:
        return dict(yaml_model_load(f"{model}.yaml"))
    except (FileNotFoundError, OSError) as exc:
        raise ModelError(f"Ultralytics has no model yaml {model}.yaml ({exc})") from None


def cache_key(model: str, recipe: YoloRecipe = DEFAULT_RECIPE) -> str:
    """16 hex digits of SHA-256 over the model yaml, the recipe and the versions that make the weights."""
    import pomona

    spec = {"model": model, "model_yaml": _model_yaml(model), "recipe": dataclasses.asdict(recipe),
            "ultralytics": _ultralytics_version(), "pomona": pomona.__version__, "recipe_version": RECIPE_VERSION}
    text = json.dumps(spec, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def cache_path(model: str, recipe: YoloRecipe = DEFAULT_RECIPE, folder: Optional[Path] = None) -> Path:
    return Path(folder or cache_dir()) / f"{model}-{cache_key(model, recipe)}.pt"


def estimate_minutes(model: str, recipe: YoloRecipe, threads: Optional[int] = None) -> float:
    """A rough training time: rendering plus image-epochs scaled from YOLOv8n-seg at 640 on 2 threads."""
    threads = threads or torch.get_num_threads()
    gflops = _YOLOV8N_SEG_GFLOPS_640 * _scale_factor(model)
    per_image = _SECONDS_PER_IMAGE_640_N * gflops / _YOLOV8N_SEG_GFLOPS_640 * (recipe.imgsz / 640) ** 2 * 2 / threads
    w, h = recipe.scene_size
    render = (recipe.scenes + recipe.val_scenes) * _RENDER_SECONDS_640x480 * (w * h) / (640 * 480)
    return (recipe.scenes * recipe.epochs * per_image + render) / 60.0


def _scale_factor(model: str) -> float:
    """FLOPs of an Ultralytics scale relative to its ``n`` (from the ``scales`` of its yaml)."""
    data = _model_yaml(model)
    scales, scale = data.get("scales") or {}, data.get("scale")
    if scale not in scales or "n" not in scales:
        return 1.0
    depth, width = scales[scale][0], scales[scale][1]
    return (depth / scales["n"][0]) * (width / scales["n"][1]) ** 2


def load_weights(path: Path, model: str, key: Optional[str]) -> Dict[str, Any]:
    """The stored entry (``state_dict``, ``description``, ...) at ``path``.

    Raises:
        CheckpointError: naming the file when it is missing, unreadable, not peer weights or for another key.
    """
    from pomona.utils.io import torch_load_refusal

    if not path.is_file():
        raise CheckpointError("peer weights file not found", path)
    if not zipfile.is_zipfile(path):
        raise CheckpointError("truncated or not a torch file (no zip archive directory)", path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # (pickle, zip, EOF and torch's own errors all mean: not usable)
        raise CheckpointError(f"cannot read the peer weights ({torch_load_refusal(exc)})", path) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT or not isinstance(data.get("state_dict"), Mapping):
        raise CheckpointError(f"not benchmark peer weights (no 'format: {FORMAT}' entry)", path)
    if data.get("model") != model or (key is not None and data.get("key") != key):
        raise CheckpointError(f"peer weights for {data.get('model')!r} key {data.get('key')!r}, "
                              f"not {model!r} key {key!r}", path)
    return data


def trained_yolo_weights(model: str, recipe: YoloRecipe = DEFAULT_RECIPE, folder: Optional[Path] = None,
                         log: Callable[[str], None] = lambda s: None) -> Tuple[Dict[str, Any], Path]:
    """The cached weights of ``model`` trained with ``recipe``, trained first when absent or unreadable.

    Returns ``(entry, path)``: ``entry`` holds ``state_dict`` (float32 tensors), ``description`` (one
    line for the report), ``recipe``, ``ultralytics``, ``metrics`` and ``train_s``.
    """
    key = cache_key(model, recipe)
    path = Path(folder or cache_dir()) / f"{model}-{key}.pt"
    if path.exists():
        try:
            return load_weights(path, model, key), path
        except CheckpointError as exc:
            log(f"{exc}; training them again")
    log(f"training {model} peer weights with Ultralytics {_ultralytics_version()} on {recipe.describe()} "
        f"(once, roughly {estimate_minutes(model, recipe):.0f} min on {torch.get_num_threads()} threads; "
        f"cached at {path})")
    entry = _train(model, recipe, path.parent)
    entry.update(format=FORMAT, model=model, key=key)
    from pomona.utils.io import atomic_open

    with atomic_open(path, "wb") as fh:
        torch.save(entry, fh)
    log(f"trained {model} in {entry['train_s'] / 60:.1f} min: {entry['description']}")
    if not detects_apples(entry.get("check") or {}):
        log(f"warning: the trained {model} weights do not yet find apples on the held-out scene (no confident "
            f"apple-sized boxes); its rows time post-processing of poor detections. Try a longer recipe with "
            f"python -m pomona.bench.peer_weights {model} --epochs {2 * recipe.epochs} and make it DEFAULT_RECIPE "
            f"in pomona/bench/peer_weights.py")
    return load_weights(path, model, key), path


def prepare_peer_weights(models: Sequence[str], recipe: Optional[YoloRecipe] = None, folder: Optional[str] = None,
                         log: Callable[[str], None] = lambda s: None) -> None:
    """Train the missing weights of the Ultralytics ``models`` among ``models`` (others are ignored;
    nothing happens where Ultralytics is not installed: those rows say they were skipped)."""
    ultralytics_env()
    if importlib.util.find_spec("ultralytics") is None:
        return
    for name in dict.fromkeys(m for m in models if m.startswith("yolo")):
        trained_yolo_weights(name, recipe or DEFAULT_RECIPE, Path(folder) if folder else None, log)


def load_trained_yolo(model: torch.nn.Module, name: str, recipe: Optional[YoloRecipe] = None,
                      folder: Optional[str] = None, log: Callable[[str], None] = lambda s: None) -> Tuple[str, str]:
    """Load the trained weights of ``name`` (trained first when not cached) into the Ultralytics
    ``model``; ``(description, file)`` for the benchmark row."""
    entry, path = trained_yolo_weights(name, recipe or DEFAULT_RECIPE, Path(folder) if folder else None, log)
    _load_state(model, entry["state_dict"], path)
    return str(entry["description"]), str(path)


def load_weights_file(model: torch.nn.Module, name: str, path: "os.PathLike[str] | str") -> str:
    """Load stored peer weights of ``name`` from ``path`` into ``model``; their description."""
    entry = load_weights(Path(path), name, None)
    _load_state(model, entry["state_dict"], path)
    return str(entry["description"])


def _load_state(model: torch.nn.Module, state: Mapping[str, torch.Tensor], path: Any) -> None:
    from pomona.engine.checkpoint import load_state_into

    dtype = next(model.parameters()).dtype
    load_state_into(model, state, path)  # a CheckpointError naming the file when they do not fit
    model.to(dtype)


def detects_apples(check: Mapping[str, Any]) -> bool:
    """Whether a :func:`_detection_check` shows a model that finds apples: at least a quarter of the
    scene's apples boxed at the confidence threshold, the benchmark's top boxes at most twice the
    apples' median side (random weights: ~0.01 scores, top boxes the size of the frame)."""
    apples, side = int(check.get("apples", 0)), float(check.get("apple_median_side_px", 0.0))
    return (apples > 0 and check.get("detections", 0) >= max(1, apples // 4)
            and 0 < check.get("top_median_side_px", float("inf")) <= 2 * side)


def _write_scenes(root: Path, recipe: YoloRecipe) -> Path:
    from pomona.data.formats.yolo import write_yolo, write_yolo_yaml
    from pomona.data.synthetic import SyntheticDataset

    train = SyntheticDataset(recipe.scenes, seed=recipe.data_seed, size=recipe.scene_size)
    # validation scenes: the next seed, so they are neither training scenes nor the benchmark frame
    val = SyntheticDataset(recipe.val_scenes, seed=recipe.data_seed + 1, size=recipe.scene_size)
    write_yolo(train, root, "train")
    write_yolo(val, root, "val")
    return write_yolo_yaml(root, train.categories, ["train", "val"])


def _train(model: str, recipe: YoloRecipe, folder: Path) -> Dict[str, Any]:
    """Train ``model`` with Ultralytics in a scratch folder under ``folder``; the entry to store."""
    version = _ultralytics_version()
    from ultralytics import YOLO
    from ultralytics.nn.tasks import load_checkpoint

    from ultralytics.utils import torch_utils

    folder.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".train-{model}-", dir=folder))
    # Ultralytics' select_device sets torch's threads to min(8, cores - 1) for CPU training (1 on a
    # 2-core machine) and leaves them so: train on the caller's threads, and give them back after
    threads, ultralytics_threads = torch.get_num_threads(), torch_utils.NUM_THREADS
    torch_utils.NUM_THREADS = threads
    t0 = time.perf_counter()
    try:
        data_yaml = _write_scenes(work / "data", recipe)
        yolo = YOLO(f"{model}.yaml")
        # Ultralytics prints to stdout; `pomona bench --json` keeps stdout for its result
        with contextlib.redirect_stdout(sys.stderr):
            yolo.train(data=str(data_yaml), epochs=recipe.epochs, imgsz=recipe.imgsz, batch=recipe.batch,
                       nbs=recipe.nbs, workers=0, device="cpu", plots=False, val=False, project=str(work),
                       name="run", exist_ok=True, pretrained=False, amp=False, seed=recipe.seed,
                       deterministic=False, verbose=False)
        trainer = yolo.trainer
        last = Path(trainer.last)
        if not last.is_file():
            raise ModelError(f"Ultralytics training of {model} wrote no weights", last)
        trained, _ = load_checkpoint(str(last))  # Ultralytics' own file, just written here: its loader
        metrics = {k: float(v) for k, v in (getattr(trainer, "metrics", None) or {}).items()
                   if isinstance(v, (int, float))}
    except ModelError:
        raise
    except Exception as exc:  # Ultralytics raises whatever it raises; say what failed, in one line
        raise ModelError(f"Ultralytics could not train the {model} peer weights: {type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''}") from exc
    finally:
        torch_utils.NUM_THREADS = ultralytics_threads
        torch.set_num_threads(threads)
        shutil.rmtree(work, ignore_errors=True)
    train_s = time.perf_counter() - t0
    state = {k: v.detach().float().clone() if v.is_floating_point() else v.detach().clone()
             for k, v in trained.float().state_dict().items()}
    check = _detection_check(trained.eval(), recipe)
    ap50 = metrics.get("metrics/mAP50(M)")
    description = (f"trained: Ultralytics {version} on {recipe.describe()}"
                   + (f", val mask AP50 {ap50:.2f}" if ap50 is not None else "")
                   + f"; held-out scene of {check['apples']} apples (median side {check['apple_median_side_px']:.0f} px): "
                     f"{check['detections']} boxes >= {check['conf']}, top {check['top_k']} median side "
                     f"{check['top_median_side_px']:.0f} px, best score {check['best_score']:.2f}")
    return {"state_dict": state, "description": description, "recipe": dataclasses.asdict(recipe),
            "ultralytics": version, "metrics": metrics, "check": check, "train_s": train_s}


def _detection_check(model: torch.nn.Module, recipe: YoloRecipe, conf: float = 0.25, top_k: int = 30) -> Dict[str, Any]:
    """What the model finds on a validation scene, beside the scene's apples: boxes at Ultralytics'
    predict default ``conf`` and the ``top_k`` the benchmark keeps (score threshold 0), their median
    side in frame pixels and the best score. Random weights score ~0.01 with top boxes far larger
    than apples; a trained model gives confident apple-sized ones."""
    import numpy as np
    from ultralytics.utils import nms

    from pomona.data.synthetic import SyntheticDataset

    sample = SyntheticDataset(1, seed=recipe.data_seed + 1, size=recipe.scene_size)[0]
    frame_h, frame_w = sample.image.shape[:2]
    scale = recipe.imgsz / max(frame_w, frame_h)
    height, width = int(round(frame_h * scale)), int(round(frame_w * scale))
    x = torch.from_numpy(np.ascontiguousarray(sample.image)).permute(2, 0, 1).float().div_(255.0)[None]
    x = torch.nn.functional.interpolate(x, size=(height, width), mode="bilinear", align_corners=False)
    x = torch.nn.functional.pad(x, (0, -(-width // 32) * 32 - width, 0, -(-height // 32) * 32 - height), value=114 / 255)
    with torch.inference_mode():
        pred = model.float()(x)[0]
        pred = pred[0] if isinstance(pred, (tuple, list)) else pred
        top = nms.non_max_suppression(pred, 0.0, 0.7, max_det=top_k, nc=1)[0]  # as the benchmark times it

    def median_side(det: torch.Tensor) -> float:
        b = det[:, :4].numpy() / scale
        sides = np.sqrt(np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None))
        return float(np.median(sides)) if len(sides) else 0.0

    gt = np.asarray(sample.instances.boxes, dtype=float).reshape(-1, 4)
    gt_sides = np.sqrt((gt[:, 2] - gt[:, 0]) * (gt[:, 3] - gt[:, 1]))
    confident = top[top[:, 4] >= conf]
    return {"conf": conf, "detections": int(len(confident)), "apples": int(len(gt)), "top_k": top_k,
            "median_side_px": median_side(confident), "top_median_side_px": median_side(top),
            "best_score": float(top[:, 4].max()) if len(top) else 0.0,
            "apple_median_side_px": float(np.median(gt_sides)) if len(gt_sides) else 0.0}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m pomona.bench.peer_weights [MODEL ...]``: build (or show) the cached peer weights
    that ``pomona bench --weights trained`` uses; recipe options try other recipes (their own cache
    files, which ``pomona bench`` does not use)."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m pomona.bench.peer_weights", description=main.__doc__)
    parser.add_argument("models", nargs="*", default=["yolov8n-seg"], help="Ultralytics *-seg models (default yolov8n-seg)")
    for field in dataclasses.fields(YoloRecipe):
        if field.type in ("int", int):
            parser.add_argument(f"--{field.name.replace('_', '-')}", type=int, default=field.default)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    recipe = YoloRecipe(**{f.name: getattr(args, f.name) for f in dataclasses.fields(YoloRecipe) if hasattr(args, f.name)})
    try:
        for model in args.models:
            entry, path = trained_yolo_weights(model, recipe, log=lambda s: print(s, file=sys.stderr, flush=True))
            print(f"{model}: {entry['description']}, cached at {path}")
    except (ModelError, CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
