"""localize() never gives a confident wrong 3D point (issue 15, part 2 and 4).

Implausible sizes (depth in the wrong unit) and the run summary's warning about it, degenerate
masks, bad boxes / scores / masks, the last guard against non-finite points, and a property test
over random masks, depths and intrinsics (the generators of benchmarks/fuzz_localize.py).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pomona.cli import main
from pomona.data.frame import RGBDFrame
from pomona.errors import ConfigError, DataError, PomonaError, SizeMismatchError
from pomona.localize import REASONS, LocalizeConfig, depth_unit_warning, localize
from pomona.ops.geometry import Circle, robust_disc_depth

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
from fuzz_localize import HypothesisChooser, RngChooser, check_case, random_case  # noqa: E402
from test_localize import INTR, SPHERES, make_frame, ray_trace  # noqa: E402

# More examples for a deeper local run: POMONA_FUZZ_EXAMPLES=2000 pytest tests/test_localize_hardening.py
EXAMPLES = int(os.environ.get("POMONA_FUZZ_EXAMPLES", "400"))


# ----------------------------------------------------------------------------- implausible size
@pytest.mark.parametrize("method,sphere_fit", [("paper", False), ("robust", False), ("robust", True)])
@pytest.mark.parametrize("factor", [0.1, 4.0, 10.0])
def test_depth_in_the_wrong_unit_gives_implausible_size(method, sphere_fit, factor):
    """cm read as mm (x0.1), RealSense 0.25 mm units (x4) or 0.1 mm (x10) read as mm: every
    apple is implausible_size, with its (wrong) metric size recorded; the right unit is pickable."""
    depth, masks = ray_trace(INTR, SPHERES)
    cfg = LocalizeConfig(method=method, sphere_fit=sphere_fit, max_depth_m=None)
    right = localize(masks, make_frame(depth), config=cfg)
    wrong = localize(masks, make_frame(depth * np.float32(factor)), config=cfg)
    for good, bad, (_, radius) in zip(right, wrong, SPHERES):
        assert good.pickable and good.diameter_m == pytest.approx(2 * radius, rel=0.1)
        assert not bad.pickable and bad.reason == "implausible_size" and bad.order is None
        assert bad.diameter_m == pytest.approx(factor * 2 * radius, rel=0.1) and bad.size_source == "circle"
        assert bad.picking_point is not None  # the point is kept, for the record, but not pickable
    # with the check off the wrong unit goes through, as before
    off = LocalizeConfig(method=method, sphere_fit=sphere_fit, max_depth_m=None, min_diameter_m=None,
                         max_diameter_m=None)
    assert all(a.pickable for a in localize(masks, make_frame(depth * np.float32(factor)), config=off))


def test_size_range_edges_and_order_of_reasons():
    depth, masks = ray_trace(INTR, SPHERES[:1])  # a 7 cm apple
    frame = make_frame(depth)
    assert localize(masks, frame, config=LocalizeConfig(min_diameter_m=0.08))[0].reason == "implausible_size"
    assert localize(masks, frame, config=LocalizeConfig(max_diameter_m=0.06))[0].reason == "implausible_size"
    assert localize(masks, frame, config=LocalizeConfig(min_diameter_m=0.06, max_diameter_m=0.08))[0].pickable
    # 4x too far beyond a 1.2 m working range: out_of_range comes first in REASONS
    (far,) = localize(masks, make_frame(depth * np.float32(4)), config=LocalizeConfig(max_depth_m=1.2))
    assert far.reason == "out_of_range" and REASONS.index("out_of_range") < REASONS.index("implausible_size")
    assert REASONS[-2:] == ("invalid_point", "implausible_size")


def test_size_range_validation():
    defaults = LocalizeConfig()
    assert (defaults.min_diameter_m, defaults.max_diameter_m) == (0.02, 0.25)
    for kwargs in ({"min_diameter_m": 0.0}, {"max_diameter_m": -1.0}, {"min_diameter_m": float("nan")},
                   {"min_diameter_m": 0.2, "max_diameter_m": 0.1}):
        with pytest.raises(ConfigError, match="diameter"):
            LocalizeConfig(**kwargs)


# ----------------------------------------------------------------------------- depth-unit warning
def test_depth_unit_warning_names_the_factor_and_the_fix():
    depth, masks = ray_trace(INTR, SPHERES)
    cfg = LocalizeConfig(max_depth_m=None)
    near = localize(masks, make_frame(depth * np.float32(0.1)), config=cfg)  # cm read as mm
    message = depth_unit_warning(near + near, cfg)  # two frames
    assert message is not None
    assert "4 of 4" in message and "~0.1x" in message and "too near" in message
    assert "cm read as mm" in message and "--depth-unit" in message and "depth_scale" in message
    far = localize(masks, make_frame(depth * np.float32(4)), config=cfg)  # 0.25 mm units read as mm
    message = depth_unit_warning(far, cfg)
    assert "~4" in message and "too far" in message and "0.25 mm" in message
    # out_of_range apples count too (a 1.2 m working range stops 4x too far apples first)
    ranged = LocalizeConfig(max_depth_m=1.2)
    assert depth_unit_warning(localize(masks, make_frame(depth * np.float32(4)), config=ranged), ranged) is not None
    # the JSON form of the apples works the same
    assert depth_unit_warning([a.to_dict() for a in near]) == depth_unit_warning(near)


def test_depth_unit_warning_stays_quiet_without_a_majority():
    depth, masks = ray_trace(INTR, SPHERES)
    good = localize(masks, make_frame(depth))
    bad = localize(masks, make_frame(depth * np.float32(0.1)))
    assert depth_unit_warning(good) is None
    assert depth_unit_warning(bad[:1]) is None  # one apple is not a pattern
    assert depth_unit_warning(good + bad[:1]) is None  # a minority
    assert depth_unit_warning(good[:1] + bad) is not None
    assert depth_unit_warning([]) is None
    assert depth_unit_warning(bad, LocalizeConfig(min_diameter_m=None, max_diameter_m=None)) is None
    # apples that failed the 2-D checks say nothing about the depth
    small = [dict(a.to_dict(), reason="too_small") for a in bad]
    assert depth_unit_warning(small) is None


def _write_frame_folder(folder: Path, depth_m: np.ndarray, masks: np.ndarray, unit_m: float) -> Path:
    folder.mkdir()
    cv2.imwrite(str(folder / "a_color.png"), np.zeros((INTR.height, INTR.width, 3), np.uint8))
    cv2.imwrite(str(folder / "a_depth.png"), np.round(depth_m / unit_m).astype(np.uint16))
    INTR.save(folder / "intrinsics.json")
    labels = np.zeros((INTR.height, INTR.width), np.uint8)
    for k, m in enumerate(masks):
        labels[m] = k + 1
    cv2.imwrite(str(folder.parent / "labels.png"), labels)
    return folder.parent / "labels.png"


def test_cli_predict_warns_when_the_depth_unit_is_wrong(tmp_path, capsys):
    depth, masks = ray_trace(INTR, SPHERES)
    labels = _write_frame_folder(tmp_path / "frames", depth, masks, unit_m=0.01)  # a depth PNG in cm
    args = ["predict", "--masks", str(labels), str(tmp_path / "frames"), "--no-overlay", "--json"]
    assert main(args + ["--out", str(tmp_path / "o1")]) == 0  # read as mm, the default
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    (warning,) = summary["warnings"]
    assert "cm read as mm" in warning and f"warning: {warning}" in captured.err
    (entry,) = summary["frames"]
    assert entry["num_pickable"] == 0
    assert {a["reason"] for a in json.loads(Path(entry["json"]).read_text())["apples"]} == {"implausible_size"}
    assert main(args + ["--out", str(tmp_path / "o2"), "--depth-unit", "cm"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["warnings"] == [] and "warning" not in captured.err
    assert summary["frames"][0]["num_pickable"] == 2


# ----------------------------------------------------------------------------- degenerate masks
@pytest.mark.parametrize("method", ["paper", "robust"])
def test_all_true_mask_is_never_pickable(method):
    frame = make_frame(np.full((480, 640), 0.6, np.float32))
    for border_px in (0, -1):
        cfg = LocalizeConfig(method=method, border_px=border_px, min_diameter_m=None, max_diameter_m=None)
        (apple,) = localize(np.ones((1, 480, 640), bool), frame, config=cfg)
        assert apple.reason == "cut_by_border" and not apple.pickable  # the frame cuts it on all sides
    # a mask spanning the image from top to bottom only
    band = np.zeros((1, 480, 640), bool)
    band[0, :, 300:340] = True
    (apple,) = localize(band, frame, config=LocalizeConfig(method=method, iou_threshold=0.0, border_px=-1))
    assert apple.reason == "cut_by_border"


@pytest.mark.parametrize("method", ["paper", "robust"])
def test_one_and_two_pixel_masks_are_too_small_even_with_min_area_0(method):
    frame = make_frame(np.full((480, 640), 0.6, np.float32))
    cfg = LocalizeConfig(method=method, min_area_px=0, min_valid_px=1, min_diameter_m=None, max_diameter_m=None)
    one = np.zeros((1, 480, 640), bool)
    one[0, 100, 200] = True
    two = np.zeros((1, 480, 640), bool)
    two[0, 100, 200:202] = True
    for mask in (one, two):
        (apple,) = localize(mask, frame, config=cfg)
        assert apple.reason == "too_small" and not apple.pickable and apple.radius_px < 1.0
    # a 3x3 blob has a radius but no plausible size: implausible_size with the default range
    blob = np.zeros((1, 480, 640), bool)
    blob[0, 100:103, 200:203] = True
    (apple,) = localize(blob, frame, config=LocalizeConfig(method=method, min_area_px=0, min_valid_px=1))
    assert apple.reason == "implausible_size" and apple.diameter_m < 0.01


# ----------------------------------------------------------------------------- bad inputs
def test_bad_boxes_scores_and_masks_raise_our_errors():
    depth, masks = ray_trace(INTR, SPHERES[:1])
    frame = make_frame(depth)
    for boxes in ([[float("nan")] * 4], [[0, 0, float("inf"), 10]], [[0, 0, 1e400, 1]]):
        with pytest.raises(DataError, match="boxes must be finite"):
            localize(masks, frame, boxes=boxes)
    with pytest.raises(DataError, match="boxes must be numbers"):
        localize(masks, frame, boxes=[["a", "b", "c", "d"]])
    with pytest.raises(SizeMismatchError, match=r"boxes must be \[N, 4\]"):
        localize(masks, frame, boxes=np.zeros((1, 5)))
    with pytest.raises(SizeMismatchError, match=r"boxes must be \[N, 4\]"):
        localize(masks, frame, boxes=np.zeros((1, 1, 4)))
    assert localize(masks, frame, boxes=[0.0, 0.0, 640.0, 480.0])[0].pickable  # one flat box is fine
    with pytest.raises(DataError, match="scores must be finite"):
        localize(masks, frame, scores=[float("nan")])
    with pytest.raises(DataError, match="scores must be numbers"):
        localize(masks, frame, scores=["high"])
    with pytest.raises(SizeMismatchError, match="scores"):
        localize(masks, frame, scores=[[0.5]])
    with pytest.raises(DataError, match="dtype"):
        localize(masks.astype(object), frame)
    with pytest.raises(DataError, match="dtype"):
        localize(np.full((1, 480, 640), "x"), frame)
    empty = RGBDFrame(np.zeros((1, 1, 3), np.uint8), None, None, frame_id="empty")
    empty.rgb = np.zeros((0, 0, 3), np.uint8)  # RGBDFrame refuses it; emptied afterwards
    with pytest.raises(SizeMismatchError, match="empty"):
        localize(np.zeros((1, 0, 0), bool), empty)


def test_non_finite_depth_never_leaves_as_a_pickable_point():
    """The last guard: depth that became infinite after the frame was checked (the array is
    mutable) gives invalid_point with no 3D values, and the JSON stays strict."""
    depth, masks = ray_trace(INTR, SPHERES[:1])
    frame = make_frame(depth)
    frame.depth[masks[0]] = np.inf
    for method, sphere_fit in (("paper", False), ("robust", False), ("robust", True)):
        cfg = LocalizeConfig(method=method, sphere_fit=sphere_fit, max_depth_m=None, min_diameter_m=None,
                             max_diameter_m=None)
        (apple,) = localize(masks, frame, config=cfg)
        assert apple.reason == "invalid_point" and not apple.pickable and apple.order is None
        assert apple.picking_point is None and apple.fruit_centre is None and apple.diameter_m is None
        json.dumps(apple.to_dict(), allow_nan=False)


def test_trimmed_depth_of_two_readings_is_their_median_not_nan():
    depth = np.zeros((5, 5), np.float32)
    depth[2, 2], depth[2, 3] = 0.6, 0.62
    mask = depth > 0
    z, used, source = robust_disc_depth(depth, mask, Circle(2.5, 2.0, 1.0), 1.0, 1, "trimmed")
    assert z == pytest.approx(0.61) and used == 2 and source == "disc"
    huge = np.full((5, 5), 3e38, np.float32)
    z, _, _ = robust_disc_depth(huge, np.ones((5, 5), bool), Circle(2.0, 2.0, 2.0), 1.0, 1, "trimmed")
    assert np.isfinite(z) and z == pytest.approx(3e38, rel=1e-6)  # no float32 overflow in the mean


# ----------------------------------------------------------------------------- property tests
def _assert_no_confident_wrong_point(case):
    result = check_case(case)
    assert result["error"] in (None, "pomona"), result["error"]
    assert not result["nonfinite"], result["nonfinite"]
    assert not result["implausible"], result["implausible"]
    return result


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                      HealthCheck.data_too_large])
@given(data=st.data())
def test_random_cases_give_no_confident_wrong_point(data):
    """Random masks (blobs, all-True, empty, single pixels, border-touching, noise), depths (none,
    zeros, holes, wrong units, tiny / huge values), valid intrinsics with or without distortion,
    boxes, scores and configs: only PomonaError escapes, and every pickable apple has a finite
    point with 0 < z <= max_depth_m and a diameter within the configured range."""
    _assert_no_confident_wrong_point(random_case(HypothesisChooser(data)))


def test_seeded_random_cases_reach_pickable_apples():
    """The same generators from a fixed seed: the invariant holds and the cases are not all
    degenerate (some apples are pickable, so the check of pickable points is exercised)."""
    rng = np.random.default_rng(15)
    pickable = errors = 0
    for _ in range(300):
        result = _assert_no_confident_wrong_point(random_case(RngChooser(rng)))
        pickable += result["pickable"]
        errors += result["error"] == "pomona"
    assert pickable >= 10 and errors < 150


def test_pomona_error_is_the_only_escape_for_garbage_boxes_on_every_case():
    """Same frame, every flavour of garbage box: PomonaError, never ValueError / OverflowError."""
    depth, masks = ray_trace(INTR, SPHERES[:1])
    frame = make_frame(depth)
    for value in (float("nan"), float("inf"), -float("inf")):
        for k in range(4):
            box = [0.0, 0.0, 640.0, 480.0]
            box[k] = value
            with pytest.raises(PomonaError):
                localize(masks, frame, boxes=[box])
