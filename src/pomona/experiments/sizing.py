"""The sizing experiment: fruit diameters from real RGB-D frames against calipers, and on synthetic scenes.

Real part: the Azure Kinect orchard frame of ``shared/data`` with the ground-truth masks of the tagged
objects that the caliper CSV measures (8 apples of trees 1 and 3, 4 of them marked occluded in this
view, and the 60 / 120 mm reference spheres). Every size estimator of :mod:`pomona.sizing` sizes
them (robust method, no working range) at a grid of focal lengths, and four rules choose the
focal length -- none fits anything per apple:

- ``factory``: the intrinsics file (917 px, the device's factory value for 1080p colour);
- ``spheres``: the focal length at which the estimator sizes the two reference spheres best
  (the smallest largest error of the two, in mm): a self-calibration on objects of known size;
- ``calipers``: the focal length of the smallest mean absolute error over all ten calipered objects
  (one constant for the frame); its apple errors are also given leave-one-out (each object sized
  at the focal length fitted to the nine others);
- ``authors``: the 1040 px of the data's authors;
- ``spheres_lens`` (silhouette estimators): focal length *and* the radial distortion ``k1`` of the
  camera model, self-calibrated on the two spheres by :func:`pomona.sizing.calibrate_from_spheres`
  from their sizes and their shapes (a sphere is round in the viewing cone's plane through the
  right lens model): four numbers for two parameters; ``spheres_lens_sizes`` the same from the two
  sizes alone (two numbers, two parameters: exact on the spheres by construction, so only the
  apples judge it).

Diameters are compared with ``caliber_mm`` (the largest equatorial diameter). A size scales as
1 / f, so each object also has an *implied* focal length -- the one at which the estimator sizes
it exactly: where they disagree, no focal length serves them all. It is given without distortion
and at the ``spheres_lens`` k1; each sphere is also sized at the focal length implied by the other.

Synthetic part: :func:`pomona.experiments.localization.synthetic_localization` with ground-truth
masks, one configuration per estimator, working range 1.2 m (the localization benchmark's
setting: the scenes' far "next row" apples lie beyond it), plus the default estimator with no
working range. Errors over the apples declared pickable that are truly pickable.

``run_sizing`` writes ``sizing.json``, ``sizing.md`` and ``sizing_scatter.png`` (estimate vs
caliper) and checks the sizing targets (:data:`TARGETS`: diameter MAE <= 3 mm unoccluded and <= 5 mm over
all calipered apples, both spheres within 2 mm).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from pomona.camera import Intrinsics
from pomona.data.frame import RGBDFrame
from pomona.errors import DataError
from pomona.localize import LocalizeConfig, localize

__all__ = ["ESTIMATORS", "FOCAL_RULES", "TARGETS", "CaliperScene", "load_calipered", "real_sizing",
           "synthetic_sizing", "run_sizing", "markdown_report"]

#: The compared estimators (:data:`pomona.sizing.SIZE_ESTIMATORS`), the default first;
#: ``silhouette_major`` is the silhouette's major axis (its diameter where no axes are reported).
ESTIMATORS = ("silhouette", "silhouette_major", "circle", "cone", "free", "naive")
DEFAULT_ESTIMATOR = "silhouette"
FOCAL_RULES = ("spheres", "calipers", "factory", "authors")
#: Rules that also fit the lens's radial distortion ``k1`` on the two spheres (silhouette estimators only):
#: ``spheres_lens`` from their sizes and shapes, ``spheres_lens_sizes`` from their sizes alone.
LENS_RULES = ("spheres_lens", "spheres_lens_sizes")
LENS_ESTIMATORS = ("silhouette", "silhouette_major")
AUTHORS_FOCAL_PX = 1040.0
CALIPER_FILE = "calipers_trees_1_3.csv"
ORCHARD_FOLDER = "azure-kinect-orchard"
SPHERE_TAGS = ("BALL_060", "BALL_120")
FOCAL_GRID = np.arange(850.0, 1150.0 + 1e-9, 2.0)
SYNTHETIC_RANGE_M = 1.2
#: The sizing targets: name -> (description, limit in mm).
TARGETS = {
    "unoccluded_apples_mae": ("diameter MAE, unoccluded calipered apples", 3.0),
    "all_apples_mae": ("diameter MAE, all calipered apples", 5.0),
    "spheres_max_error": ("both reference spheres within", 2.0),
    "synthetic_centre_p95": ("synthetic fruit-centre error p95", 5.0),
    "synthetic_pick_xy_median": ("synthetic picking point median abs X, abs Y", 1.5),
    "synthetic_pick_z_median": ("synthetic picking point median abs Z", 1.0),
}


@dataclasses.dataclass
class CaliperScene:
    """The calipered objects of the real orchard frame.

    Attributes:
        frame: the RGB-D frame (factory intrinsics).
        tags: the objects' tags, in the caliper file's order; ``masks`` ``bool[N, H, W]`` their
            ground-truth masks; ``boxes`` ``float[N, 4]`` x1 y1 x2 y2 of the masks.
        caliper_m, height_m: ``{tag: metres}`` (largest equatorial diameter; stem-calyx height).
        occluded: ``{tag: bool}`` as the lab marked it for this view; ``spheres`` the reference spheres.
    """

    frame: RGBDFrame
    tags: List[str]
    masks: np.ndarray
    boxes: np.ndarray
    caliper_m: Dict[str, float]
    height_m: Dict[str, float]
    occluded: Dict[str, bool]
    spheres: List[str]

    def group(self, name: str) -> List[str]:
        """``"spheres"``, ``"apples"``, ``"unoccluded"`` or ``"occluded"`` (apples) tags."""
        apples = [t for t in self.tags if t not in self.spheres]
        return {"spheres": self.spheres, "apples": apples, "unoccluded": [t for t in apples if not self.occluded[t]],
                "occluded": [t for t in apples if self.occluded[t]]}[name]


def load_calipered(data_dir: "os.PathLike[str] | str") -> CaliperScene:
    """Read the orchard frame, its instance labels and the caliper CSV from ``data_dir`` (``shared/data``)."""
    from pomona.data.formats._common import read_label_image
    from pomona.data.io import load_frame
    from pomona.ops.masks import masks_to_boxes

    folder = Path(data_dir) / ORCHARD_FOLDER
    found = sorted(folder.glob("*_instances.json"))
    if not found:
        raise DataError("no *_instances.json (the tagged objects of the Kinect frame) here", folder)
    stem = found[0].name[: -len("_instances.json")]
    try:
        label_of = {tag: int(k) for k, tag in json.loads(found[0].read_text())["labels"].items()}
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise DataError(f"expected {{\"labels\": {{id: tag}}}} ({exc})", found[0]) from None
    rows = _caliper_rows(folder / CALIPER_FILE)
    labels = read_label_image(folder / f"{stem}_instances.png")
    frame = load_frame(folder / f"{stem}_color.png", folder / f"{stem}_depth_mm.png",
                       Intrinsics.load(folder / "intrinsics.json"))
    tags = [r["tag"] for r in rows if r["tag"] in label_of]
    missing = [r["tag"] for r in rows if r["tag"] not in label_of]
    if missing:
        raise DataError(f"caliper tags {missing} have no mask in {found[0].name}", folder / CALIPER_FILE)
    masks = np.stack([labels == label_of[t] for t in tags])
    by_tag = {r["tag"]: r for r in rows}
    return CaliperScene(
        frame=frame, tags=tags, masks=masks, boxes=masks_to_boxes(masks).astype(np.float64),
        caliper_m={t: by_tag[t]["caliber_mm"] / 1000.0 for t in tags},
        height_m={t: by_tag[t]["height_mm"] / 1000.0 for t in tags},
        occluded={t: by_tag[t]["occluded"] for t in tags},
        spheres=[t for t in tags if t in SPHERE_TAGS],
    )


def _caliper_rows(path: Path) -> List[Dict[str, Any]]:
    if not path.is_file():
        raise DataError("the caliper CSV is missing", path)
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        needed = {"tag", "caliber_mm", "height_mm", "occluded"}
        if not needed <= set(reader.fieldnames or ()):
            raise DataError(f"expected columns {sorted(needed)}, got {reader.fieldnames}", path)
        rows = []
        for line, row in enumerate(reader, start=2):
            try:
                caliber, height = float(row["caliber_mm"]), float(row["height_mm"])
            except ValueError:
                raise DataError(f"line {line}: caliber_mm / height_mm must be numbers, got {row}", path) from None
            if not (0 < caliber < 1000 and 0 < height < 1000):
                raise DataError(f"line {line}: implausible caliper values {caliber}, {height} mm", path)
            occluded = str(row["occluded"]).strip().lower()
            if occluded not in ("true", "false"):
                raise DataError(f"line {line}: occluded must be True or False, got {row['occluded']!r}", path)
            rows.append({"tag": row["tag"].strip(), "caliber_mm": caliber, "height_mm": height,
                         "occluded": occluded == "true"})
    if not rows:
        raise DataError("the caliper CSV has no rows", path)
    return rows


# ---------------------------------------------------------------------------- real part
def _with_focal(frame: RGBDFrame, focal: float, k1: float = 0.0) -> RGBDFrame:
    intr = frame.intrinsics
    intr = dataclasses.replace(intr, fx=focal, fy=focal * intr.fy / intr.fx)
    if k1:
        intr = dataclasses.replace(intr, model="brown_conrady", coeffs=(k1, 0.0, 0.0, 0.0, 0.0))
    return dataclasses.replace(frame, intrinsics=intr)


class _Sizer:
    """Sizes the scene's objects with one estimator at one focal length, remembering each run
    (``silhouette_major`` reads the axes of the ``silhouette`` runs)."""

    def __init__(self, scene: CaliperScene):
        self.scene = scene
        self._runs: Dict[tuple, list] = {}

    def apples(self, base: str, focal: float, k1: float = 0.0) -> list:
        key = (base, round(float(focal), 6), round(float(k1), 6))
        if key not in self._runs:
            frame = _with_focal(self.scene.frame, focal, k1)
            cfg = LocalizeConfig(size_estimator=base)
            self._runs[key] = localize(self.scene.masks, frame, config=cfg, boxes=self.scene.boxes)
        return self._runs[key]

    def diameters(self, estimator: str, focal: float, k1: float = 0.0) -> Dict[str, Dict[str, Any]]:
        base = DEFAULT_ESTIMATOR if estimator == "silhouette_major" else estimator
        out = {}
        for tag, apple in zip(self.scene.tags, self.apples(base, focal, k1)):
            value = apple.diameter_m
            if estimator == "silhouette_major" and apple.axes_m is not None:
                value = apple.axes_m[0]
            out[tag] = {"diameter_m": value, "axes_m": apple.axes_m, "estimator": apple.size_estimator,
                        "note": apple.size_note, "reason": apple.reason, "depth_m": apple.depth_m}
        return out

    def curve(self, estimator: str, grid: np.ndarray, k1: float = 0.0) -> np.ndarray:
        """``float[len(grid), N]`` diameters (NaN where the estimator gave none) at each focal length."""
        rows = []
        for focal in grid:
            d = self.diameters(estimator, focal, k1)
            rows.append([d[t]["diameter_m"] if d[t]["diameter_m"] is not None else np.nan for t in self.scene.tags])
        return np.asarray(rows, np.float64)


def _fit_focal(curve: np.ndarray, truth: np.ndarray, columns: Sequence[int], grid: np.ndarray,
               criterion: str = "mae") -> float:
    """The grid focal length minimising the errors over ``columns``: ``"mae"`` (mean absolute) or
    ``"max"`` (largest absolute)."""
    err = np.abs(curve[:, columns] - truth[columns])
    total = err.max(axis=1) if criterion == "max" else err.mean(axis=1)
    cost = np.where(np.isfinite(err).all(axis=1), total, np.inf)
    return float(grid[int(np.argmin(cost))])


def _implied_focal(curve: np.ndarray, truth: float, grid: np.ndarray) -> Optional[float]:
    """The focal length at which the diameter curve (decreasing in f) crosses ``truth``."""
    ok = np.isfinite(curve)
    if ok.sum() < 2:
        return None
    f, d = grid[ok], curve[ok]
    if not (d.min() <= truth <= d.max()):
        return None
    order = np.argsort(d)
    return float(np.interp(truth, d[order], f[order]))


def real_sizing(data_dir: "os.PathLike[str] | str", grid: np.ndarray = FOCAL_GRID,
                estimators: Sequence[str] = ESTIMATORS) -> Dict[str, Any]:
    """Every estimator x focal-length rule on the calipered objects (see the module docstring)."""
    scene = load_calipered(data_dir)
    sizer = _Sizer(scene)
    truth = np.array([scene.caliper_m[t] for t in scene.tags])
    index = {t: i for i, t in enumerate(scene.tags)}
    spheres = [index[t] for t in scene.spheres]
    factory = float(scene.frame.intrinsics.fx)
    results: Dict[str, Any] = {}
    lenses = _lens_calibrations(scene) if any(e in LENS_ESTIMATORS for e in estimators) else {}
    for name in estimators:
        curve = sizer.curve(name, grid)
        focals = {
            "spheres": _fit_focal(curve, truth, spheres, grid, criterion="max"),
            "calipers": _fit_focal(curve, truth, list(range(len(truth))), grid),
            "factory": factory,
            "authors": AUTHORS_FOCAL_PX,
        }
        rules = {}
        for rule, focal in focals.items():
            d = sizer.diameters(name, focal)
            rules[rule] = {"focal_px": focal, "objects": d, **_scores(scene, d)}
        # leave-one-out of the calipers rule: each object at the focal length of the nine others
        loo = {}
        for tag in scene.tags:
            others = [i for i in range(len(truth)) if i != index[tag]]
            focal = _fit_focal(curve, truth, others, grid)
            row = int(np.argmin(np.abs(grid - focal)))
            loo[tag] = {"focal_px": focal, "diameter_m": float(curve[row, index[tag]])}
        rules["calipers"]["leave_one_out"] = {"objects": loo, **_scores(scene, loo)}
        for rule in FOCAL_RULES:
            rules[rule]["k1"] = 0.0
        # each sphere at the focal length at which the estimator sizes the other one exactly
        other = {}
        for tag in scene.spheres:
            rest = [t for t in scene.spheres if t != tag]
            focal = _implied_focal(curve[:, index[rest[0]]], scene.caliper_m[rest[0]], grid) if rest else None
            row = None if focal is None else int(np.argmin(np.abs(grid - focal)))
            other[tag] = {"focal_px": focal, "diameter_m": None if row is None else float(curve[row, index[tag]])}
        rules["spheres"]["leave_one_out"] = {"objects": other,
                                             "error_mm": _scores(scene, {**{t: {"diameter_m": None}
                                                                           for t in scene.tags}, **other})["error_mm"]}
        implied = {t: _implied_focal(curve[:, index[t]], scene.caliper_m[t], grid) for t in scene.tags}
        if name in LENS_ESTIMATORS:
            for rule, cal in lenses.items():
                focal, k1 = float(cal.intrinsics.fx), cal.k1
                d = sizer.diameters(name, focal, k1)
                rules[rule] = {"focal_px": focal, "k1": k1, "objects": d, **_scores(scene, d),
                               "sphere_elongation": dict(zip(scene.spheres, cal.elongation)),
                               "constraints": cal.constraints, "parameters": cal.parameters}
            k1 = lenses["spheres_lens"].k1
            lens_curve = sizer.curve(name, grid, k1)
            implied_lens = {t: _implied_focal(lens_curve[:, index[t]], scene.caliper_m[t], grid) for t in scene.tags}
        results[name] = {
            "focal_px": focals,
            "rules": rules,
            "implied_focal_px": implied,
        }
        if name in LENS_ESTIMATORS:
            results[name]["implied_focal_px_lens"] = {"k1": k1, "objects": implied_lens}
    return {
        "frame": scene.frame.frame_id,
        "objects": {t: {"caliper_m": scene.caliper_m[t], "height_m": scene.height_m[t],
                        "occluded": scene.occluded[t], "sphere": t in scene.spheres} for t in scene.tags},
        "groups": {g: scene.group(g) for g in ("spheres", "unoccluded", "occluded")},
        "estimators": results,
        "tagged_objects": _tagged_reasons(data_dir),
    }


def _lens_calibrations(scene: CaliperScene) -> Dict[str, Any]:
    """Focal length and ``k1`` self-calibrated on the reference spheres alone
    (:func:`pomona.sizing.calibrate_from_spheres`): from their sizes and shapes, and from their
    sizes only (two numbers for two parameters: exact, and the reason not to trust it)."""
    from pomona.sizing import calibrate_from_spheres

    masks = [scene.masks[scene.tags.index(t)] for t in scene.spheres]
    truth = [scene.caliper_m[t] for t in scene.spheres]
    cfg = LocalizeConfig()
    common = dict(fit_k1=True, edge_px=cfg.edge_px, erode_px=cfg.sphere_erode_px)
    return {rule: calibrate_from_spheres(masks, scene.frame.depth, scene.frame.intrinsics, truth,
                                         shape_weight=weight, **common)
            for rule, weight in (("spheres_lens", 1.0), ("spheres_lens_sizes", 0.0))}


def _scores(scene: CaliperScene, objects: Dict[str, Dict[str, Any]]) -> Dict[str, Any]:
    err = {t: (None if objects[t]["diameter_m"] is None or not np.isfinite(objects[t]["diameter_m"])
               else 1000.0 * (objects[t]["diameter_m"] - scene.caliper_m[t])) for t in scene.tags}

    def stats(tags):
        values = np.array([err[t] for t in tags if err[t] is not None])
        if values.size == 0:
            return {"n": 0, "mae_mm": None, "bias_mm": None, "max_mm": None}
        return {"n": int(values.size), "mae_mm": float(np.abs(values).mean()), "bias_mm": float(values.mean()),
                "max_mm": float(np.abs(values).max())}

    return {"error_mm": err, **{g: stats(scene.group(g)) for g in ("spheres", "unoccluded", "occluded", "apples")}}


def _tagged_reasons(data_dir: "os.PathLike[str] | str") -> Dict[str, Any]:
    """Reason counts of all tagged objects of the frame (ground-truth masks), with the defaults and
    with the detection paper's 1.2 m threshold taken as a working range (the former default)."""
    from pomona.experiments.real_data import kinect_truth
    from pomona.data.io import load_frame
    from pomona.ops.masks import masks_to_boxes

    _, truth = kinect_truth(data_dir)
    folder = Path(data_dir) / ORCHARD_FOLDER
    stem = next(folder.glob("*_instances.json")).name[: -len("_instances.json")]
    frame = load_frame(folder / f"{stem}_color.png", folder / f"{stem}_depth_mm.png",
                       Intrinsics.load(folder / "intrinsics.json"))
    masks = np.stack(list(truth.values()))
    boxes = masks_to_boxes(masks).astype(np.float64)
    out: Dict[str, Any] = {"objects": len(masks)}
    for name, cfg in (("defaults", LocalizeConfig()), ("range_1.2m", LocalizeConfig(max_depth_m=1.2))):
        apples = localize(masks, frame, config=cfg, boxes=boxes)
        counts: Dict[str, int] = {}
        for a in apples:
            counts[a.reason or "pickable"] = counts.get(a.reason or "pickable", 0) + 1
        out[name] = counts
    return out


# ---------------------------------------------------------------------------- synthetic part
def synthetic_sizing(num: int = 20, seed: int = 0, camera: str = "realsense-d435", size: Any = (640, 480),
                     estimators: Sequence[str] = ("silhouette", "circle", "cone", "free", "naive"),
                     progress: bool = False) -> Dict[str, Any]:
    """Per-estimator errors on ``num`` synthetic scenes with ground-truth masks (see the module docstring)."""
    from pomona.experiments.localization import synthetic_localization

    methods = {e: LocalizeConfig(size_estimator=e, max_depth_m=SYNTHETIC_RANGE_M) for e in estimators}
    methods[f"{DEFAULT_ESTIMATOR} (no working range)"] = LocalizeConfig(size_estimator=DEFAULT_ESTIMATOR)
    result = synthetic_localization(num, seed, "gt", camera=camera, size=size, methods=methods, progress=progress)
    summary = {}
    for name, records in result["records"].items():
        chosen = [r for r in records if r["pickable"] and r.get("truth_physical") and "centre_error" in r]
        centre = 1000.0 * np.linalg.norm(np.array([r["centre_error"] for r in chosen]).reshape(-1, 3), axis=1)
        point = 1000.0 * np.array([r["point_error"] for r in chosen]).reshape(-1, 3)
        diameter = 1000.0 * np.array([r["diameter_error"] for r in chosen])
        phys = result["summary"][name]["pickable_vs_physical"]
        summary[name] = {
            "n": len(chosen),
            "centre_p95_mm": _pct(centre, 95), "centre_median_mm": _pct(centre, 50),
            "diameter_mae_mm": float(np.abs(diameter).mean()) if diameter.size else None,
            "diameter_p95_mm": _pct(np.abs(diameter), 95),
            "diameter_bias_mm": float(diameter.mean()) if diameter.size else None,
            "pick_median_mm": [float(np.median(point[:, k])) for k in range(3)] if len(point) else None,
            "precision": phys["precision"], "recall": phys["recall"],
            "reasons": result["summary"][name]["reasons"],
        }
    return {"scenes": num, "seed": seed, "camera": camera, "size": list(size), "working_range_m": SYNTHETIC_RANGE_M,
            "summary": summary}


def _pct(values: np.ndarray, q: float) -> Optional[float]:
    return float(np.percentile(values, q)) if values.size else None


# ---------------------------------------------------------------------------- targets, report, plot
def check_targets(result: Dict[str, Any]) -> List[Dict[str, Any]]:
    """The sizing targets for the default estimator: one row per target and focal-length rule."""
    rows = []
    real = result.get("real")
    if real:
        est = real["estimators"][DEFAULT_ESTIMATOR]["rules"]
        for rule in _rules_of(est):
            r = est[rule]
            spheres = [abs(v) for t, v in r["error_mm"].items() if t in real["groups"]["spheres"] and v is not None]
            values = {"unoccluded_apples_mae": r["unoccluded"]["mae_mm"], "all_apples_mae": r["apples"]["mae_mm"],
                      "spheres_max_error": max(spheres) if spheres else None}
            if rule == "calipers":  # apples at the focal length fitted without them
                loo = r["leave_one_out"]
                values["unoccluded_apples_mae"] = loo["unoccluded"]["mae_mm"]
                values["all_apples_mae"] = loo["apples"]["mae_mm"]
            for key, value in values.items():
                loo = rule == "calipers" and key != "spheres_max_error"
                rows.append(_target_row(key, value, f"{rule} f={r['focal_px']:.0f}" + _k1_text(r)
                                        + (" (apples leave-one-out)" if loo else "")))
    syn = result.get("synthetic")
    if syn:
        s = syn["summary"][DEFAULT_ESTIMATOR]
        where = f"synthetic, working range {syn['working_range_m']} m"
        rows.append(_target_row("synthetic_centre_p95", s["centre_p95_mm"], where))
        pick = s["pick_median_mm"] or [None, None, None]
        rows.append(_target_row("synthetic_pick_xy_median", None if pick[0] is None else max(pick[0], pick[1]), where))
        rows.append(_target_row("synthetic_pick_z_median", pick[2], where))
    return rows


def _rules_of(rules: Dict[str, Any]) -> List[str]:
    return [r for r in FOCAL_RULES + LENS_RULES if r in rules]


def _k1_text(rule: Dict[str, Any]) -> str:
    return f" k1={rule['k1']:.3f}" if rule.get("k1") else ""


def _target_row(key: str, value: Optional[float], where: str) -> Dict[str, Any]:
    text, limit = TARGETS[key]
    met = value is not None and value <= limit
    return {"target": key, "description": text, "limit_mm": limit, "value_mm": value, "where": where, "met": met,
            "missed_by_mm": None if value is None or met else float(value - limit)}


def _f(x: Optional[float], nd: int = 1) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def markdown_report(result: Dict[str, Any]) -> str:
    lines = ["# Sizing experiment", ""]
    real = result.get("real")
    if real:
        groups = real["groups"]
        lines += [
            f"Real: {real['frame']} (Azure Kinect), ground-truth masks of the calipered objects: spheres "
            f"{', '.join(groups['spheres'])}; unoccluded apples {', '.join(groups['unoccluded'])}; occluded "
            f"{', '.join(groups['occluded'])}. Estimate minus caliper (largest equatorial diameter), mm. Focal "
            "length: `spheres` = fitted to the two spheres, `calipers` = fitted to all ten objects (apples "
            "also leave-one-out), `factory` = intrinsics.json, `authors` = 1040 px; `spheres_lens` = focal "
            "length and radial distortion k1 self-calibrated on the two spheres' sizes and shapes, "
            "`spheres_lens_sizes` = the same on their sizes alone. One camera per estimator and rule; "
            "nothing per apple.",
            "",
            "| estimator | f rule | f px | k1 | sphere 60 | sphere 120 | MAE unoccluded (n) | MAE all apples | "
            "bias all | max all |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, est in real["estimators"].items():
            for rule in _rules_of(est["rules"]):
                r = est["rules"][rule]
                e = r["error_mm"]
                s60, s120 = (e.get(t) for t in ("BALL_060", "BALL_120"))
                unocc, apples = r["unoccluded"], r["apples"]
                extra = ""
                if rule == "calipers":
                    loo = r["leave_one_out"]
                    extra = f" (LOO {_f(loo['unoccluded']['mae_mm'])})"
                lines.append(
                    f"| {name} | {rule} | {r['focal_px']:.0f} | {r.get('k1', 0.0):.3f} | {_f(s60, 1)} | {_f(s120, 1)} | "
                    f"{_f(unocc['mae_mm'])}{extra} ({unocc['n']}) | {_f(apples['mae_mm'])}"
                    + (f" (LOO {_f(r['leave_one_out']['apples']['mae_mm'])})" if rule == "calipers" else "")
                    + f" | {_f(apples['bias_mm'])} | {_f(apples['max_mm'])} |"
                )
        default = real["estimators"][DEFAULT_ESTIMATOR]
        shown = _rules_of(default["rules"])
        rule_heads = " | ".join(f"{r} f={default['rules'][r]['focal_px']:.0f}{_k1_text(default['rules'][r])}"
                                for r in shown)
        lens = default.get("implied_focal_px_lens")
        lens_head = f" | implied f at k1={lens['k1']:.3f}" if lens else ""
        lines += ["", f"Per object, {DEFAULT_ESTIMATOR} estimator (mm; implied f = the focal length at which it "
                      "sizes the object exactly, without distortion and with the spheres' k1):", "",
                  f"| object | caliper | height | occluded | {rule_heads} | axes at spheres f | implied f{lens_head} |",
                  "|---|---|---|---|" + "---|" * len(shown) + "---|---|" + ("---|" if lens else "")]
        for tag, obj in real["objects"].items():
            cells = []
            for rule in shown:
                d = default["rules"][rule]["objects"][tag]["diameter_m"]
                cells.append("-" if d is None else f"{1000 * d:.1f} ({default['rules'][rule]['error_mm'][tag]:+.1f})")
            axes = default["rules"]["spheres"]["objects"][tag]["axes_m"]
            axes_text = "-" if axes is None else f"{1000 * axes[0]:.1f} x {1000 * axes[1]:.1f}"
            lines.append(f"| {tag} | {1000 * obj['caliper_m']:.1f} | {1000 * obj['height_m']:.1f} | "
                         f"{'yes' if obj['occluded'] else 'no'} | " + " | ".join(cells)
                         + f" | {axes_text} | {_f(default['implied_focal_px'][tag], 0)} |"
                         + (f" {_f(lens['objects'][tag], 0)} |" if lens else ""))
        notes = []
        sphere_loo = default["rules"]["spheres"].get("leave_one_out")
        if sphere_loo:
            notes.append("each sphere at the f that sizes the other exactly: " + ", ".join(
                f"{t} " + ("-" if sphere_loo["error_mm"].get(t) is None else f"{sphere_loo['error_mm'][t]:+.1f}")
                + f" mm (f={_f(v['focal_px'], 0)})"
                for t, v in sphere_loo["objects"].items()))
        for rule in LENS_RULES:
            r = default["rules"].get(rule)
            if r:
                notes.append(f"`{rule}`: {r['parameters']} parameters from {r['constraints']} numbers, "
                             f"sphere radial elongation " + ", ".join(
                                 f"{t} {v:+.3f}" for t, v in r["sphere_elongation"].items()))
        if notes:
            lines += [""] + [f"- {n}" for n in notes]
        tagged = real["tagged_objects"]
        lines += ["", f"All {tagged['objects']} tagged objects (ground-truth masks), reasons: defaults "
                      f"{_counts(tagged['defaults'])}; with the former 1.2 m working range "
                      f"{_counts(tagged['range_1.2m'])}.", ""]
    syn = result.get("synthetic")
    if syn:
        lines += [f"Synthetic: {syn['scenes']} scenes (seed {syn['seed']}, {syn['camera']}, "
                  f"{syn['size'][0]}x{syn['size'][1]}), ground-truth masks, working range {syn['working_range_m']} m "
                  "unless said; apples declared pickable that are truly pickable; mm.", "",
                  "| estimator | n | centre p95 | centre median | diameter MAE | diameter p95 | bias | pick median "
                  "X / Y / Z | precision | recall |", "|---|---|---|---|---|---|---|---|---|---|"]
        for name, s in syn["summary"].items():
            pick = " / ".join(_f(v, 2) for v in (s["pick_median_mm"] or [None] * 3))
            lines.append(f"| {name} | {s['n']} | {_f(s['centre_p95_mm'], 2)} | {_f(s['centre_median_mm'], 2)} | "
                         f"{_f(s['diameter_mae_mm'], 2)} | {_f(s['diameter_p95_mm'], 2)} | "
                         f"{_f(s['diameter_bias_mm'], 2)} | "
                         f"{pick} | {_f(s['precision'], 3)} | {_f(s['recall'], 3)} |")
        lines.append("")
    targets = result.get("targets") or []
    if targets:
        lines += [f"Targets ({DEFAULT_ESTIMATOR} estimator):", "", "| target | limit mm | value mm | where | met |",
                  "|---|---|---|---|---|"]
        for t in targets:
            verdict = "yes" if t["met"] else ("-" if t["value_mm"] is None else f"no, by {t['missed_by_mm']:.1f} mm")
            lines.append(f"| {t['description']} | {t['limit_mm']:g} | {_f(t['value_mm'], 2)} | {t['where']} | "
                         f"{verdict} |")
        lines.append("")
    if not real and not syn:
        lines.append("Nothing was run (no real data and no synthetic scenes).")
    return "\n".join(lines) + "\n"


def _counts(counts: Dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))


#: Okabe-Ito colours (distinguishable with the common colour-vision deficiencies), one per estimator.
_COLOURS = ("#0072B2", "#56B4E9", "#D55E00", "#E69F00", "#009E73", "#CC79A7", "#000000")
_MARKERS = {"spheres": "s", "unoccluded": "o", "occluded": "^"}


def scatter_plot(real: Dict[str, Any], path: "os.PathLike[str] | str") -> None:
    """Estimate vs caliper: (a) every estimator at its sphere-calibrated focal length, (b) the default
    estimator under each focal-length rule. Squares = spheres, circles = unoccluded apples,
    triangles = occluded ones; the dashed line is estimate = caliper."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pomona.utils.io import atomic_write_bytes

    fig, panels = plt.subplots(1, 3, figsize=(15, 4.8))
    objects, groups = real["objects"], real["groups"]
    group_of = {t: g for g, tags in groups.items() for t in tags}

    def draw(panel, series, title, lo, hi):
        for k, (label, values) in enumerate(series):
            colour = _COLOURS[k % len(_COLOURS)]
            for g, marker in _MARKERS.items():
                xs = [1000 * objects[t]["caliper_m"] for t in values if group_of.get(t) == g and values[t] is not None]
                ys = [1000 * values[t] for t in values if group_of.get(t) == g and values[t] is not None]
                panel.scatter(xs, ys, marker=marker, color=colour, s=36, label=label if g == "unoccluded" else None,
                              edgecolors="black", linewidths=0.4)
        panel.plot([lo, hi], [lo, hi], "k--", lw=1)
        panel.set_xlim(lo, hi)
        panel.set_ylim(lo, hi)
        panel.set_xlabel("caliper diameter (mm)")
        panel.set_ylabel("estimate (mm)")
        panel.set_title(title, fontsize=10)
        panel.grid(alpha=0.3)
        panel.legend(fontsize=7, loc="upper left")

    est = real["estimators"]
    series_a = [(f"{name} (f={e['rules']['spheres']['focal_px']:.0f})",
                 {t: e["rules"]["spheres"]["objects"][t]["diameter_m"] for t in objects}) for name, e in est.items()]
    default = est[DEFAULT_ESTIMATOR]["rules"]
    series_b = [(f"{rule} f={default[rule]['focal_px']:.0f}{_k1_text(default[rule])}", {t: default[rule]["objects"][t]["diameter_m"]
                                                                 for t in objects}) for rule in _rules_of(default)]
    apples_only = lambda s: [(label, {t: v for t, v in vals.items() if not objects[t]["sphere"]})  # noqa: E731
                             for label, vals in s]
    draw(panels[0], series_a, "all objects, each estimator at its sphere-fitted f", 50, 145)
    draw(panels[1], apples_only(series_a), "apples (zoom), each estimator at its sphere-fitted f", 60, 95)
    draw(panels[2], apples_only(series_b), f"apples, {DEFAULT_ESTIMATOR} estimator at each f rule", 60, 95)
    fig.text(0.5, 0.005, "square = reference sphere, circle = unoccluded apple, triangle = occluded apple",
             ha="center", fontsize=8)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())


def run_sizing(out: "os.PathLike[str] | str", data_dir: Optional["os.PathLike[str] | str"] = None, num: int = 20,
               seed: int = 0, progress: bool = False, grid: np.ndarray = FOCAL_GRID,
               estimators: Sequence[str] = ESTIMATORS, synthetic_estimators: Optional[Sequence[str]] = None,
               **synthetic_kwargs: Any) -> Dict[str, Any]:
    """Both parts; writes ``sizing.json``, ``sizing.md`` and (with real data) ``sizing_scatter.png``
    under ``out``. ``num=0`` skips the synthetic part; a ``data_dir`` without the orchard frame
    (or ``None``) skips the real part. ``grid`` / ``estimators``: of the real part (the default
    estimator must be among them for the targets)."""
    from pomona.utils.io import atomic_write_text

    result: Dict[str, Any] = {"experiment": "sizing"}
    if data_dir is not None and (Path(data_dir) / ORCHARD_FOLDER / CALIPER_FILE).is_file():
        result["real"] = real_sizing(data_dir, grid=grid, estimators=estimators)
    if num > 0:
        if synthetic_estimators is not None:
            synthetic_kwargs["estimators"] = synthetic_estimators
        result["synthetic"] = synthetic_sizing(num, seed, progress=progress, **synthetic_kwargs)
    result["targets"] = check_targets(result)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {"json": out / "sizing.json", "markdown": out / "sizing.md"}
    if "real" in result:
        files["plot"] = out / "sizing_scatter.png"
        scatter_plot(result["real"], files["plot"])
    result["files"] = {k: os.fspath(v) for k, v in files.items()}
    atomic_write_text(files["json"], json.dumps(result, indent=1, default=_jsonable) + "\n")
    atomic_write_text(files["markdown"], markdown_report(result))
    return result


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, tuple):
        return list(obj)
    return str(obj)
