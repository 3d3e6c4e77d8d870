"""The localization experiment: the paper's picking-point method vs the robust one, with exact truth.

Two parts:

1. Synthetic scenes (:mod:`pomona.data.synthetic`, exact 3D truth per apple) with ground-truth
   masks or a model's: per-axis absolute error of the picking point and of the fruit centre,
   box plots in the style of the paper's Fig. 11, medians and maxima, diameter error, and
   precision / recall of the pickable decision.
2. The real check: the diameters of the two reference spheres (60 and 120 mm) of the Azure
   Kinect orchard frame in ``shared/data``, with the factory focal length, the data authors'
   (1040 px) and the one that makes both spheres right (self-calibration).

Truth used (keys of the generator's ``Instances.attributes``): ``picking_point_m`` (first surface
point on the ray through the fruit centre; the paper's "centre of the bounding rectangle at its
depth"), ``centre_m``, ``radius_m`` (mean semi-axis; fruit are ellipsoids), ``visible_fraction``,
``picking_point_visible``, ``truncated``, ``pickable`` (the paper's rule applied to the exact visible
mask). Pickable decisions are scored against two truths: ``rule`` = that attribute, and ``physical`` =
the true picking point is visible (not hidden by a leaf or branch), at least half of the fruit's
silhouette is visible, the fruit is not cut by the image border, and it lies within ``max_depth_m``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from pomona.camera import Intrinsics
from pomona.data.frame import RGBDFrame
from pomona.localize import Apple, LocalizeConfig, localize

__all__ = [
    "METHOD_CONFIGS",
    "run_localization",
    "synthetic_localization",
    "reference_spheres",
    "match_masks",
    "write_report",
]

#: The benchmark's working range: the synthetic scenes' far "next row" apples lie beyond it
#: (LocalizeConfig has no working range by default; this keeps the benchmark's apples as before).
BENCHMARK_RANGE_M = 1.2
#: The compared variants: the paper's method exactly (fruit size from the circle), the robust
#: method with its default silhouette sizing (:mod:`pomona.sizing`), and the robust depth with the
#: cone-constrained and the free RANSAC sphere fits.
METHOD_CONFIGS: Dict[str, LocalizeConfig] = {
    "paper": LocalizeConfig(method="paper", max_depth_m=BENCHMARK_RANGE_M),
    "robust": LocalizeConfig(method="robust", max_depth_m=BENCHMARK_RANGE_M),
    "robust_cone_sphere": LocalizeConfig(method="robust", sphere_fit=True, sphere_model="cone",
                                         max_depth_m=BENCHMARK_RANGE_M),
    "robust_free_sphere": LocalizeConfig(method="robust", sphere_fit=True, sphere_model="free",
                                         max_depth_m=BENCHMARK_RANGE_M),
}
AXES = ("x", "y", "z")


# ---------------------------------------------------------------------------- synthetic part
def match_masks(pred: np.ndarray, truth: np.ndarray, iou_threshold: float = 0.5) -> np.ndarray:
    """Greedy one-to-one matching by mask IoU. ``bool[P, H, W]``, ``bool[G, H, W]`` -> ``int64[P]``
    index of the matched truth or -1."""
    from pycocotools import mask as mask_utils

    match = np.full(len(pred), -1, np.int64)
    if len(pred) == 0 or len(truth) == 0:
        return match
    enc = lambda m: mask_utils.encode(np.asfortranarray(m.astype(np.uint8).transpose(1, 2, 0)))  # noqa: E731
    ious = np.asarray(mask_utils.iou(enc(pred), enc(truth), [0] * len(truth))).reshape(len(pred), len(truth))
    taken = np.zeros(len(truth), bool)
    for flat in np.argsort(-ious, axis=None):
        p, g = divmod(int(flat), len(truth))
        if ious[p, g] < iou_threshold:
            break
        if match[p] < 0 and not taken[g]:
            match[p], taken[g] = g, True
    return match


def _physical_pickable(attrs: Dict[str, Any], max_depth_m: Optional[float]) -> bool:
    in_range = max_depth_m is None or attrs["picking_point_m"][2] <= max_depth_m
    # a fruit cut by the image border (``truncated``) cannot be localized from this view: the
    # centre of its cut silhouette is not the fruit's
    return bool(
        attrs["picking_point_visible"] and attrs["visible_fraction"] >= 0.5 and not attrs["truncated"] and in_range
    )


def _rule_pickable(attrs: Dict[str, Any], max_depth_m: Optional[float]) -> bool:
    return bool(attrs["pickable"]) and (max_depth_m is None or attrs["picking_point_m"][2] <= max_depth_m)


def _apple_record(apple: Apple, attrs: Optional[Dict[str, Any]], max_depth_m: Optional[float]) -> Dict[str, Any]:
    rec: Dict[str, Any] = {"pickable": apple.pickable, "reason": apple.reason, "matched": attrs is not None}
    if attrs is None:
        return rec
    rec["truth_rule"] = _rule_pickable(attrs, max_depth_m)
    rec["truth_physical"] = _physical_pickable(attrs, max_depth_m)
    if apple.picking_point is not None:
        rec["point_error"] = np.abs(np.subtract(apple.picking_point, attrs["picking_point_m"])).tolist()
    if apple.fruit_centre is not None:
        rec["centre_error"] = np.abs(np.subtract(apple.fruit_centre, attrs["centre_m"])).tolist()
        rec["diameter_error"] = float(apple.diameter_m - 2.0 * attrs["radius_m"])
        rec["size_source"] = apple.size_source
    return rec


def synthetic_localization(
    num: int,
    seed: int = 0,
    masks: str = "gt",
    camera: str = "realsense-d435",
    size: Any = (640, 480),
    preset: str = "default",
    methods: Optional[Dict[str, LocalizeConfig]] = None,
    device: str = "cpu",
    score_threshold: float = 0.5,
    progress: bool = False,
) -> Dict[str, Any]:
    """Run every method over ``num`` synthetic scenes; per-apple records per method.

    ``masks`` is ``"gt"`` (the generator's visible masks) or a checkpoint path (a model's masks,
    matched to the truth by mask IoU >= 0.5; unmatched predictions count as false positives
    when declared pickable).
    """
    from pomona.data.synthetic import SyntheticConfig, SyntheticOrchard

    methods = methods or METHOD_CONFIGS
    orchard = SyntheticOrchard(SyntheticConfig(camera=camera, size=size, preset=preset))
    predictor = None
    if masks != "gt":
        from pomona.predict import load_predictor

        predictor = load_predictor(masks, device=device, score_threshold=score_threshold)
    records: Dict[str, List[Dict[str, Any]]] = {name: [] for name in methods}
    missed = {name: {"physical": 0, "rule": 0} for name in methods}
    truth_counts = {"rule": 0, "physical": 0, "apples": 0}
    for index in range(num):
        sample = orchard.generate(index, seed)
        frame = RGBDFrame(sample.image, sample.depth, sample.intrinsics, frame_id=f"{index:06d}")
        attrs = sample.instances.attributes
        if predictor is None:
            pred_masks, scores, match = sample.instances.masks, None, np.arange(len(attrs))
        else:
            pred_masks, scores, _ = predictor.segment(sample.image)
            match = match_masks(pred_masks, sample.instances.masks)
        for name, cfg in methods.items():
            apples = localize(pred_masks, frame, scores, cfg)
            for apple, g in zip(apples, match):
                records[name].append(_apple_record(apple, attrs[g] if g >= 0 else None, cfg.max_depth_m))
            # truth apples the masks never found (model masks only) count as missed pickable ones
            found = set(int(g) for g in match if g >= 0)
            for g, a in enumerate(attrs):
                if g not in found:
                    missed[name]["physical"] += _physical_pickable(a, cfg.max_depth_m)
                    missed[name]["rule"] += _rule_pickable(a, cfg.max_depth_m)
        max_depth = next(iter(methods.values())).max_depth_m
        truth_counts["apples"] += len(attrs)
        truth_counts["rule"] += sum(1 for a in attrs if _rule_pickable(a, max_depth))
        truth_counts["physical"] += sum(1 for a in attrs if _physical_pickable(a, max_depth))
        if progress:
            print(f"scene {index + 1}/{num}: {len(attrs)} apples", flush=True)
    summary = {name: _summarise(recs, missed[name]) for name, recs in records.items()}
    return {
        "scenes": num,
        "seed": seed,
        "masks": masks,
        "camera": camera,
        "size": list(size) if size is not None else None,
        "preset": preset,
        "truth_counts": truth_counts,
        "methods": {name: dataclasses.asdict(cfg) for name, cfg in methods.items()},
        "summary": summary,
        "records": records,
    }


def _stats(values: np.ndarray) -> Dict[str, Any]:
    if values.size == 0:
        return {"n": 0, "median_mm": None, "mean_mm": None, "p90_mm": None, "max_mm": None}
    mm = 1000.0 * values
    return {
        "n": int(values.size),
        "median_mm": float(np.median(mm)),
        "mean_mm": float(np.mean(mm)),
        "p90_mm": float(np.percentile(mm, 90)),
        "max_mm": float(np.max(mm)),
    }


def _summarise(recs: List[Dict[str, Any]], missed: Dict[str, int]) -> Dict[str, Any]:
    """Errors over the apples the method declares pickable *and* that are truly pickable
    (physical truth): what a robot acting on the output would meet."""
    chosen = [r for r in recs if r["pickable"] and r.get("truth_physical")]
    out: Dict[str, Any] = {"evaluated_apples": len(chosen)}
    for key in ("point_error", "centre_error"):
        errors = np.array([r[key] for r in chosen if key in r]).reshape(-1, 3)
        out[key] = {axis: _stats(errors[:, i]) for i, axis in enumerate(AXES)}
        out[key]["norm"] = _stats(np.linalg.norm(errors, axis=1))
    diameters = np.array([r["diameter_error"] for r in chosen if "diameter_error" in r])
    out["diameter_abs_error"] = _stats(np.abs(diameters))
    out["diameter_bias_mm"] = float(1000.0 * diameters.mean()) if diameters.size else None
    for truth in ("physical", "rule"):
        tp = sum(1 for r in recs if r["pickable"] and r.get(f"truth_{truth}"))
        fp = sum(1 for r in recs if r["pickable"] and not r.get(f"truth_{truth}"))
        fn = sum(1 for r in recs if not r["pickable"] and r.get(f"truth_{truth}")) + missed[truth]
        out[f"pickable_vs_{truth}"] = {
            "tp": tp,
            "fp": fp,
            "fn": fn,
            "precision": tp / (tp + fp) if tp + fp else None,
            "recall": tp / (tp + fn) if tp + fn else None,
        }
    reasons: Dict[str, int] = {}
    for r in recs:
        key = r["reason"] or "pickable"
        reasons[key] = reasons.get(key, 0) + 1
    out["reasons"] = reasons
    return out


# ---------------------------------------------------------------------------- real reference spheres
ORCHARD_FOLDER = "azure-kinect-orchard"
REFERENCE_TAGS = {"BALL_060": 0.060, "BALL_120": 0.120}
AUTHORS_FOCAL_PX = 1040.0


def reference_spheres(data_dir: "os.PathLike[str] | str") -> Dict[str, Any]:
    """Diameters of the two reference spheres of the real Azure Kinect frame.

    For each focal length (factory ``intrinsics.json``, the data authors' 1040 px, and the
    self-calibrated one that makes the cone-fit diameters right on average in the least-squares
    sense of relative errors), the cone-constrained sphere fit, the free RANSAC fit and the
    circle model, all with the robust depth.
    """
    from pomona.data.formats._common import read_label_image
    from pomona.data.io import load_frame

    folder = Path(data_dir) / ORCHARD_FOLDER
    stem = next(folder.glob("*_instances.json")).name[: -len("_instances.json")]
    tag_of = json.loads((folder / f"{stem}_instances.json").read_text())["labels"]
    label_of = {tag: int(k) for k, tag in tag_of.items()}
    labels = read_label_image(folder / f"{stem}_instances.png")
    factory = Intrinsics.load(folder / "intrinsics.json")
    frame = load_frame(folder / f"{stem}_color.png", folder / f"{stem}_depth_mm.png", factory)
    tags = list(REFERENCE_TAGS)
    masks = np.stack([labels == label_of[t] for t in tags])
    base = dict(max_depth_m=2.5, radius_range_m=(0.015, 0.09), sphere_fit=True)
    variants = {
        "cone": LocalizeConfig(sphere_model="cone", **base),
        "free": LocalizeConfig(sphere_model="free", **base),
        "circle": LocalizeConfig(max_depth_m=2.5, sphere_fit=False),
    }

    def diameters(focal: float, only: Sequence[str] = tuple(variants)) -> Dict[str, Dict[str, Optional[float]]]:
        intr = dataclasses.replace(factory, fx=focal, fy=focal * factory.fy / factory.fx)
        f = dataclasses.replace(frame, intrinsics=intr)
        out = {}
        for name in only:
            cfg = variants[name]
            apples = localize(masks, f, config=cfg)
            wanted = "circle" if name == "circle" else "sphere_fit"  # a failed fit falls back to the circle
            out[name] = {t: (a.diameter_m if a.size_source == wanted else None) for t, a in zip(tags, apples)}
        return out

    grid = np.arange(850.0, 1200.0, 2.0)
    truth = np.array([REFERENCE_TAGS[t] for t in tags])
    cost = []
    for focal in grid:
        d = diameters(focal, only=("cone",))["cone"]
        got = np.array([d[t] if d[t] is not None else np.nan for t in tags])
        cost.append(np.nansum(((got - truth) / truth) ** 2) if np.isfinite(got).all() else np.inf)
    best = float(grid[int(np.argmin(cost))])
    focals = {"factory": factory.fx, "authors": AUTHORS_FOCAL_PX, "self_calibrated": best}
    return {
        "frame": stem,
        "tagged_objects": _tagged_object_decisions(labels, frame),
        "truth_diameter_m": REFERENCE_TAGS,
        "depth_m": {t: a.depth_m for t, a in zip(tags, localize(masks, frame, config=variants["cone"]))},
        "focal_px": focals,
        "diameters_m": {name: diameters(f) for name, f in focals.items()},
    }


def _tagged_object_decisions(labels: np.ndarray, frame: RGBDFrame) -> Dict[str, Any]:
    """Paper vs robust on all tagged objects of the real frame (sparse Kinect depth: ~25 % valid)."""
    ids = [int(i) for i in np.unique(labels) if i != 0]
    masks = np.stack([labels == i for i in ids])
    out: Dict[str, Any] = {"objects": len(ids)}
    depths = {}
    for name in ("paper", "robust"):
        apples = localize(masks, frame, config=LocalizeConfig(method=name, max_depth_m=2.5))
        reasons: Dict[str, int] = {}
        for a in apples:
            reasons[a.reason or "pickable"] = reasons.get(a.reason or "pickable", 0) + 1
        out[name] = reasons
        depths[name] = np.array([np.nan if a.depth_m is None else a.depth_m for a in apples])
    both = np.isfinite(depths["paper"]) & np.isfinite(depths["robust"])
    diff = np.abs(depths["paper"][both] - depths["robust"][both]) * 1000.0
    out["paper_vs_robust_depth_mm"] = {
        "n": int(both.sum()),
        "median": float(np.median(diff)) if diff.size else None,
        "max": float(np.max(diff)) if diff.size else None,
    }
    return out


# ---------------------------------------------------------------------------- orchestration and report
def run_localization(
    out: "os.PathLike[str] | str",
    num: int = 20,
    seed: int = 0,
    masks: str = "gt",
    data_dir: Optional["os.PathLike[str] | str"] = None,
    **synthetic_kwargs: Any,
) -> Dict[str, Any]:
    """Both parts; writes ``localization.json``, ``localization.md`` and ``localization_errors.png``
    under ``out`` and returns the JSON dict. ``num=0`` skips the synthetic part; ``data_dir=None``
    (or a folder without the orchard frame) skips the real check."""
    result: Dict[str, Any] = {"experiment": "localization"}
    if num > 0:
        result["synthetic"] = synthetic_localization(num, seed, masks, **synthetic_kwargs)
    if data_dir is not None and (Path(data_dir) / ORCHARD_FOLDER).is_dir():
        result["reference_spheres"] = reference_spheres(data_dir)
    write_report(result, out)
    return result


def write_report(result: Dict[str, Any], out: "os.PathLike[str] | str") -> Dict[str, str]:
    from pomona.utils.io import atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "localization.json", "markdown": out / "localization.md"}
    atomic_write_text(paths["json"], json.dumps(result, indent=1, default=_jsonable) + "\n")
    if "synthetic" in result:
        paths["plot"] = out / "localization_errors.png"
        _box_plots(result["synthetic"], paths["plot"])
    atomic_write_text(paths["markdown"], markdown_report(result))
    return {k: os.fspath(v) for k, v in paths.items()}


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def _reasons_text(reasons: Dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(reasons.items()))


def _fmt(x: Optional[float], nd: int = 2) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def markdown_report(result: Dict[str, Any]) -> str:
    lines = ["# Localization experiment", ""]
    syn = result.get("synthetic")
    if syn:
        lines += [
            f"Synthetic scenes: {syn['scenes']} (seed {syn['seed']}, camera {syn['camera']}, preset {syn['preset']}), "
            f"masks: {syn['masks']}; {syn['truth_counts']['apples']} apples, "
            f"{syn['truth_counts']['physical']} truly pickable (physical truth).",
            "",
            "Methods: paper = single centre-pixel depth, size from the circle; robust = median depth of the "
            "central disc, border rule, perspective silhouette sizing; robust_cone_sphere / robust_free_sphere = "
            "the same with the cone-constrained / free RANSAC sphere fit. Working range "
            f"{BENCHMARK_RANGE_M} m. Picking-point truth: first surface point on the ray through the fruit centre.",
            "",
            "Errors over apples declared pickable that are truly pickable; mm, median / max.",
            "",
            "| method | n | pick X | pick Y | pick Z | pick 3D | centre X | centre Y | centre Z "
            "| diameter abs (bias) |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, s in syn["summary"].items():
            pe, ce, de = s["point_error"], s["centre_error"], s["diameter_abs_error"]
            cells = [f"{_fmt(pe[a]['median_mm'])} / {_fmt(pe[a]['max_mm'])}" for a in (*AXES, "norm")]
            cells += [f"{_fmt(ce[a]['median_mm'])} / {_fmt(ce[a]['max_mm'])}" for a in AXES]
            cells.append(f"{_fmt(de['median_mm'])} / {_fmt(de['max_mm'])} ({_fmt(s['diameter_bias_mm'])})")
            lines.append(f"| {name} | {s['evaluated_apples']} | " + " | ".join(cells) + " |")
        lines += [
            "",
            "| method | precision (physical) | recall (physical) | precision (rule) | recall (rule) | reasons |",
            "|---|---|---|---|---|---|",
        ]
        for name, s in syn["summary"].items():
            ph, ru = s["pickable_vs_physical"], s["pickable_vs_rule"]
            reasons = _reasons_text(s["reasons"])
            lines.append(
                f"| {name} | {_fmt(ph['precision'], 3)} | {_fmt(ph['recall'], 3)} | {_fmt(ru['precision'], 3)} | "
                f"{_fmt(ru['recall'], 3)} | {reasons} |"
            )
        lines.append("")
    ref = result.get("reference_spheres")
    if ref:
        lines += [f"Real reference spheres ({ref['frame']}), diameters in mm (truth 60 / 120):", "",
                  "| focal length | fx px | cone fit | free RANSAC fit | circle model |", "|---|---|---|---|---|"]
        for name, focal in ref["focal_px"].items():
            d = ref["diameters_m"][name]
            cells = [
                " / ".join(_fmt(None if v is None else 1000 * v, 1) for v in d[m].values())
                for m in ("cone", "free", "circle")
            ]
            lines.append(f"| {name} | {focal:.1f} | " + " | ".join(cells) + " |")
        tagged = ref["tagged_objects"]
        diff = tagged["paper_vs_robust_depth_mm"]
        lines += [
            "",
            f"All {tagged['objects']} tagged objects of the real frame (max depth 2.5 m): "
            f"paper {_reasons_text(tagged['paper'])}; robust {_reasons_text(tagged['robust'])}. "
            f"Where both read a depth ({diff['n']}), they differ by {_fmt(diff['median'], 1)} mm median, "
            f"{_fmt(diff['max'], 1)} mm max.",
            "",
        ]
    if not syn and not ref:
        lines.append("Nothing was run (no synthetic scenes and no real data).")
    return "\n".join(lines) + "\n"


def _box_plots(syn: Dict[str, Any], path: Path) -> None:
    """Fig. 11 style: per-axis absolute errors as box plots with red medians, one group per method."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pomona.utils.io import atomic_write_bytes

    fig, panels = plt.subplots(1, 2, figsize=(11, 4.4))
    names = list(syn["records"])
    for panel, key, title in ((panels[0], "point_error", "picking point"), (panels[1], "centre_error", "fruit centre")):
        data, positions = [], []
        for m, name in enumerate(names):
            recs = [r for r in syn["records"][name] if r["pickable"] and r.get("truth_physical") and key in r]
            errors = 1000.0 * np.array([r[key] for r in recs]).reshape(-1, 3)
            for a, axis in enumerate(AXES):
                data.append(errors[:, a] if len(errors) else np.array([np.nan]))
                positions.append(m * 4 + a)
        panel.boxplot(data, positions=positions, widths=0.7, medianprops={"color": "red"}, showfliers=True)
        panel.set_xticks(positions, [axis.upper() for _ in names for axis in AXES])
        for m, name in enumerate(names):  # method names under their group of three boxes
            panel.text(m * 4 + 1, -0.1, name.replace("_", " "), transform=panel.get_xaxis_transform(),
                       ha="center", va="top", fontsize=8)
        panel.set_ylabel("absolute error (mm)")
        panel.set_title(f"{title} error per axis")
        panel.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120)
    plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())
