"""Random localization cases: no exception outside PomonaError, no confident wrong 3D point.

Each case is a random frame (intrinsics with or without lens distortion, drawn until
:class:`~pomona.camera.Intrinsics` accepts them; sizes from 1x1 to 320x240), a random depth map
(none, all zero, constant or sloped, with holes, per-pixel noise, in the wrong unit: x0.1, x0.01,
x4, x10, x1000, or tiny / huge values up to 3e38), random masks (discs and ellipses anywhere,
also off the image or cut by its border, all-True, empty, one or two pixels, lines, rings, noise;
bool, integer or soft, at the frame's size or half of it), random boxes (from the masks, or
garbage with NaN / inf) and scores, and a random :class:`~pomona.localize.LocalizeConfig`.

A case fails when ``localize`` raises anything but a :class:`~pomona.errors.PomonaError`, or
returns a pickable apple whose picking point (or fruit centre, approach, diameter) is not finite,
whose ``z`` is not in ``(0, max_depth_m]``, or whose diameter is outside the configured
``[min_diameter_m, max_diameter_m]``. ``tests/test_localize_hardening.py`` draws the same cases
through hypothesis; this script draws them from a seeded NumPy generator and prints a table:

    python benchmarks/fuzz_localize.py [--cases 10000] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any, Dict, List, Optional, Sequence

import cv2
import numpy as np

from pomona.camera import DISTORTION_MODELS, Intrinsics
from pomona.data.frame import RGBDFrame
from pomona.errors import CameraError, PomonaError
from pomona.localize import LocalizeConfig, localize
from pomona.ops.masks import masks_to_boxes

# ----------------------------------------------------------------------------- choosers
class RngChooser:
    """The choices of :func:`random_case` from a seeded NumPy generator."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def integer(self, lo: int, hi: int) -> int:  # inclusive
        return int(self.rng.integers(lo, hi + 1))

    def uniform(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def choice(self, options: Sequence[Any]) -> Any:
        return options[int(self.rng.integers(len(options)))]

    def boolean(self) -> bool:
        return bool(self.rng.integers(2))


class HypothesisChooser:
    """The same choices drawn through hypothesis (``st.data()``), so failures shrink."""

    def __init__(self, data: Any):
        from hypothesis import strategies as st

        self.data, self.st = data, st

    def integer(self, lo: int, hi: int) -> int:
        return self.data.draw(self.st.integers(lo, hi))

    def uniform(self, lo: float, hi: float) -> float:
        return self.data.draw(self.st.floats(lo, hi, allow_nan=False, allow_infinity=False))

    def choice(self, options: Sequence[Any]) -> Any:
        return self.data.draw(self.st.sampled_from(list(options)))

    def boolean(self) -> bool:
        return self.data.draw(self.st.booleans())


# ----------------------------------------------------------------------------- generators
def random_intrinsics(ch) -> Intrinsics:
    """Valid intrinsics: a random size, focal length, principal point and distortion, drawn
    again (up to 8 times, then without distortion) while :class:`Intrinsics` refuses them."""
    width, height = ch.choice([(1, 1), (2, 3), (7, 5), (16, 12), (64, 48), (96, 64), (160, 120), (160, 120),
                               (200, 150), (200, 150), (240, 180), (320, 240), (320, 240)])
    for attempt in range(9):
        f = width * ch.choice([0.05, 0.5, 1.0, 1.0, 1.0, 1.3, 1.3, 2.0, 10.0, 1e4])
        fx, fy = f, f * ch.uniform(0.8, 1.25)
        cx = ch.choice([(width - 1) / 2, ch.uniform(0, width), ch.uniform(-width, 2 * width)])
        cy = ch.choice([(height - 1) / 2, ch.uniform(0, height), ch.uniform(-height, 2 * height)])
        model = "none" if attempt == 8 else ch.choice(DISTORTION_MODELS)
        coeffs = (0.0,) * 5
        if model != "none":
            big = ch.choice([0.05, 0.3, 1.0, 2.0])
            coeffs = (ch.uniform(-big, big), ch.uniform(-big, big), ch.uniform(-0.05, 0.05),
                      ch.uniform(-0.05, 0.05), ch.uniform(-big, big))
        try:
            return Intrinsics(width, height, fx, fy, cx, cy, model=model, coeffs=coeffs)
        except CameraError:
            continue
    raise AssertionError("unreachable: pinhole intrinsics with a centred principal point are valid")


#: Depth scale factors: right, the unit mix-ups (cm or m read as mm, 0.25 / 0.1 mm read as mm, mm
#: read as m) and absurd values.
DEPTH_FACTORS = (1.0, 1.0, 1.0, 0.1, 0.001, 4.0, 10.0, 1000.0, 1e-30, 1e-6, 1e6, 1e30)


def random_depth(ch, height: int, width: int, z_true: float) -> Optional[np.ndarray]:
    """``float32[H, W]`` metres (finite, >= 0, 0 = no reading) or ``None``; ``z_true`` is the
    depth of the scene, which a factor of :data:`DEPTH_FACTORS` may put in the wrong unit."""
    kind = ch.choice(["none", "zeros", "constant", "constant", "constant", "slope", "slope", "noise", "holes",
                      "huge"])
    if kind == "none":
        return None
    if kind == "zeros":
        return np.zeros((height, width), np.float32)
    rng = np.random.default_rng(ch.integer(0, 2**32 - 1))
    z = z_true * ch.choice(DEPTH_FACTORS)
    if kind == "huge":
        return np.full((height, width), ch.choice([3e38, 1e20, 1e-38, 1e-45]), np.float32)
    depth = np.full((height, width), z, np.float64)
    if kind == "slope":
        vs, us = np.mgrid[:height, :width]
        depth = depth * (1 + 0.3 * (us / max(width, 1) - 0.5) + 0.2 * (vs / max(height, 1) - 0.5))
    elif kind == "noise":
        depth = depth * rng.uniform(ch.choice([0.0, 0.95]), ch.choice([1.05, 2.0]), (height, width))
    elif kind == "holes":
        depth[rng.random((height, width)) < ch.choice([0.02, 0.3, 0.9, 0.99])] = 0
    return np.clip(depth, 0, 3e38).astype(np.float32)


MASK_KINDS = ("apple",) * 6 + ("disc", "disc", "ellipse", "all", "empty", "pixel", "two_pixels", "line", "ring",
                              "noise", "border")


def random_mask(ch, height: int, width: int, apple_radius_px: float) -> np.ndarray:
    """One mask; ``"apple"`` is a disc of ``apple_radius_px`` (an apple's size at the scene depth),
    mostly inside the image."""
    kind = ch.choice(MASK_KINDS)
    mask = np.zeros((height, width), np.uint8)
    if kind == "apple":
        r = apple_radius_px * ch.uniform(0.9, 1.1)
        u, v = ch.uniform(r, max(r, width - 1 - r)), ch.uniform(r, max(r, height - 1 - r))
        cv2.circle(mask, (int(round(u * 16)), int(round(v * 16))), int(round(r * 16)), 1, -1, cv2.LINE_8, 4)
    elif kind == "all":
        mask[:] = 1
    elif kind == "pixel":
        mask[ch.integer(0, height - 1), ch.integer(0, width - 1)] = 1
    elif kind == "two_pixels":
        v, u = ch.integer(0, height - 1), ch.integer(0, width - 1)
        mask[v, u] = 1
        mask[min(v + ch.integer(0, 1), height - 1), min(u + 1, width - 1)] = 1
    elif kind == "line":
        cv2.line(mask, (ch.integer(-5, width + 5), ch.integer(-5, height + 5)),
                 (ch.integer(-5, width + 5), ch.integer(-5, height + 5)), 1, ch.integer(1, 3))
    elif kind == "noise":
        rng = np.random.default_rng(ch.integer(0, 2**32 - 1))
        mask[:] = rng.random((height, width)) < ch.choice([0.01, 0.5, 0.95])
    elif kind == "border":
        side = ch.choice(["left", "right", "top", "bottom"])
        depth_px = ch.integer(1, max(1, min(width, height) // 2))
        if side == "left":
            mask[:, :depth_px] = 1
        elif side == "right":
            mask[:, width - depth_px:] = 1
        elif side == "top":
            mask[:depth_px] = 1
        else:
            mask[height - depth_px:] = 1
    elif kind != "empty":  # disc, ellipse, ring: anywhere, also cut by or off the image
        size = max(width, height)
        u, v = ch.uniform(-0.2 * width, 1.2 * width), ch.uniform(-0.2 * height, 1.2 * height)
        r = ch.choice([0.5, 1.5, ch.uniform(2, max(3, size / 4)), ch.uniform(2, 2 * size)])
        centre = (int(round(u * 16)), int(round(v * 16)))
        if kind == "ellipse":
            axes = (int(round(r * 16)), int(round(r * ch.uniform(0.2, 1.0) * 16)))
            cv2.ellipse(mask, centre, axes, ch.uniform(0, 180), 0, 360, 1, -1, cv2.LINE_8, 4)
        else:
            cv2.circle(mask, centre, int(round(r * 16)), 1, -1, cv2.LINE_8, 4)
            if kind == "ring":
                cv2.circle(mask, centre, int(round(r * 0.5 * 16)), 0, -1, cv2.LINE_8, 4)
    return mask.astype(bool)


def random_config(ch) -> LocalizeConfig:
    size_range = ch.choice([(0.02, 0.25), (0.02, 0.25), (0.02, 0.25), (None, None), (0.05, 0.15), (None, 0.3),
                            (0.01, None)])
    return LocalizeConfig(
        method=ch.choice(["paper", "robust"]),
        iou_threshold=ch.choice([0.0, 0.5, 0.5, 0.5, 0.9]),
        min_area_px=ch.choice([0, 0, 1, 10, 100]),
        max_depth_m=ch.choice([None, 1.2, 1.2, 100.0]),
        disc_fraction=ch.choice([0.05, 0.3, 1.0]),
        min_valid_px=ch.choice([1, 5, 50]),
        centre_coverage=ch.choice([0.0, 0.5, 0.5, 1.0]),
        border_px=ch.choice([-1, 0, 0, 3]),
        depth_statistic=ch.choice(["median", "trimmed"]),
        sphere_fit=ch.boolean(),
        sphere_model=ch.choice(["cone", "free"]),
        ransac_iterations=ch.choice([5, 30]),
        sphere_erode_px=ch.choice([0, 2]),
        approach=ch.choice(["ray", "normal"]),
        min_diameter_m=size_range[0],
        max_diameter_m=size_range[1],
    )


def random_case(ch) -> Dict[str, Any]:
    """Keyword arguments of :func:`localize` (``masks, frame, scores, config, boxes``)."""
    intr = random_intrinsics(ch)
    h, w = intr.height, intr.width
    # an apple of radius R metres, seen r px large where that puts it 0.15-2 m away, else at 0.2-1.5 m
    radius_m, radius_px = ch.uniform(0.02, 0.06), ch.uniform(8.0, max(8.0, min(w, h) / 3))
    z_true = intr.fx * radius_m / radius_px
    if not 0.15 <= z_true <= 2.0:
        z_true = ch.uniform(0.2, 1.5)
    depth = random_depth(ch, h, w, z_true)
    frame = RGBDFrame(np.zeros((h, w, 3), np.uint8), depth, intr, frame_id="fuzz")
    apple_radius_px = intr.fx * radius_m / z_true
    count = ch.choice([0, 1, 1, 2, 3, 4])
    masks = (np.stack([random_mask(ch, h, w, apple_radius_px) for _ in range(count)]) if count
             else np.zeros((0, h, w), bool))
    if h % 2 == 0 and w % 2 == 0 and h >= 2 and ch.integer(0, 4) == 0:
        masks = masks[:, ::2, ::2]  # half resolution, resized by localize
    kind = ch.choice(["bool", "bool", "uint8", "soft"])
    if kind == "uint8":
        masks = masks.astype(np.uint8) * ch.choice([1, 255])
    elif kind == "soft":
        masks = masks.astype(np.float32) * ch.choice([0.3, 0.6, 0.9, 1.0])  # 0.3: all below 0.5, so empty
    box_kind = ch.choice(["none", "none", "none", "masks", "masks", "masks", "masks", "garbage"])
    boxes = None
    if box_kind == "masks":
        boxes = masks_to_boxes(np.asarray(masks) > 0)
    elif box_kind == "garbage":
        junk = [0.0, -5.0, 3.0, 1e9, -1e300, math.nan, math.inf]
        boxes = np.array([[ch.choice(junk) for _ in range(4)] for _ in range(len(masks))], np.float64)
    scores = None
    if ch.boolean():
        options = [0.9, 0.1, 1.0, 0.0] + ([math.nan, math.inf] if ch.integer(0, 9) == 0 else [])
        scores = [ch.choice(options) for _ in range(len(masks))]
    return {"masks": masks, "frame": frame, "scores": scores, "config": random_config(ch), "boxes": boxes}


# ----------------------------------------------------------------------------- the check
def check_case(case: Dict[str, Any]) -> Dict[str, Any]:
    """Run one case -> ``{"error": None | "pomona" | "other: ...", "pickable", "nonfinite", "implausible"}``;
    ``nonfinite`` / ``implausible`` list the pickable apples that break the invariant."""
    out: Dict[str, Any] = {"error": None, "pickable": 0, "nonfinite": [], "implausible": []}
    try:
        apples = localize(**case)
    except PomonaError:
        out["error"] = "pomona"
        return out
    except Exception as exc:  # noqa: BLE001 - counting what escapes is the point
        out["error"] = f"other: {type(exc).__name__}: {exc}"
        return out
    cfg = case["config"]
    for apple in apples:
        if not apple.pickable:
            continue
        out["pickable"] += 1
        values = (apple.picking_point, apple.fruit_centre, apple.approach, (apple.diameter_m,))
        if any(v is None or v[0] is None or not np.isfinite(np.asarray(v, np.float64)).all() for v in values):
            out["nonfinite"].append(apple)
            continue
        z, d = apple.picking_point[2], apple.diameter_m
        if not z > 0 or (cfg.max_depth_m is not None and z > cfg.max_depth_m) or (
            cfg.min_diameter_m is not None and d < cfg.min_diameter_m) or (
            cfg.max_diameter_m is not None and d > cfg.max_diameter_m
        ):
            out["implausible"].append(apple)
    return out


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=10000, help="random cases (default 10000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the case generator (default 0)")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    counts = {"pomona": 0, "other": 0, "pickable": 0, "nonfinite": 0, "implausible": 0, "apples_cases": 0}
    examples: List[str] = []
    start = time.perf_counter()
    for index in range(args.cases):
        result = check_case(random_case(RngChooser(rng)))
        if result["error"] == "pomona":
            counts["pomona"] += 1
        elif result["error"] is not None:
            counts["other"] += 1
            examples.append(f"case {index}: {result['error']}")
        counts["pickable"] += result["pickable"]
        counts["nonfinite"] += len(result["nonfinite"])
        counts["implausible"] += len(result["implausible"])
        for apple in result["nonfinite"] + result["implausible"]:
            examples.append(f"case {index}: {apple}")
    elapsed = time.perf_counter() - start
    print(f"| cases (seed {args.seed}) | raised PomonaError | exceptions outside PomonaError | pickable apples "
          f"| pickable with NaN/inf point | pickable with implausible point (z or size) | time |")
    print("|---|---|---|---|---|---|---|")
    print(f"| {args.cases} | {counts['pomona']} | {counts['other']} | {counts['pickable']} | {counts['nonfinite']} "
          f"| {counts['implausible']} | {elapsed:.1f} s ({1e3 * elapsed / max(args.cases, 1):.2f} ms/case) |")
    for line in examples[:10]:
        print(line)
    return 1 if counts["other"] or counts["nonfinite"] or counts["implausible"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
