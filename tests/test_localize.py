"""localize(): paper vs robust method on ray-traced spheres (exact truth), reasons, order, sizes."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pomona.camera import Intrinsics
from pomona.data.frame import RGBDFrame
from pomona.errors import CameraError, ConfigError, SizeMismatchError
from pomona.localize import REASONS, LocalizeConfig, localize, resize_masks

INTR = Intrinsics(640, 480, fx=610.0, fy=605.0, cx=318.0, cy=243.0)


def ray_trace(intr, spheres, occluders=()):
    """Depth and visible instance masks of spheres ``(centre, radius)`` (z-buffered), plus
    fronto-parallel occluder rectangles ``(u0, v0, u1, v1, z)`` that hide what lies behind them."""
    vs, us = np.mgrid[: intr.height, : intr.width].astype(np.float64)
    rays = np.stack([(us - intr.cx) / intr.fx, (vs - intr.cy) / intr.fy, np.ones_like(us)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    depth = np.full(us.shape, np.inf)
    owner = np.full(us.shape, -1)
    for k, (centre, radius) in enumerate(spheres):
        c = np.asarray(centre, np.float64)
        b = rays @ c
        disc = b * b - c @ c + radius * radius
        hit = disc >= 0
        t = np.where(hit, b - np.sqrt(np.maximum(disc, 0)), np.inf)
        z = t * rays[..., 2]
        nearer = hit & (z < depth)
        depth[nearer], owner[nearer] = z[nearer], k
    for u0, v0, u1, v1, z in occluders:
        region = np.zeros(us.shape, bool)
        region[v0:v1, u0:u1] = True
        nearer = region & (z < depth)
        depth[nearer], owner[nearer] = z, -2
    masks = np.stack([owner == k for k in range(len(spheres))]) if spheres else np.zeros((0,) + us.shape, bool)
    depth = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    return depth, masks


def surface_point_on_ray(intr, u, v, centre, radius):
    """Exact intersection of the pixel ray through ``(u, v)`` with the sphere."""
    d = np.array([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, 1.0])
    d /= np.linalg.norm(d)
    c = np.asarray(centre, float)
    b = d @ c
    return d * (b - np.sqrt(b * b - c @ c + radius * radius))


def make_frame(depth, intr=INTR):
    return RGBDFrame(np.zeros((intr.height, intr.width, 3), np.uint8), depth, intr, frame_id="test")


SPHERES = [((0.05, -0.02, 0.60), 0.035), ((-0.12, 0.06, 0.85), 0.040)]


@pytest.mark.parametrize("method,sphere_model", [("paper", "free"), ("robust", "free"), ("robust", "cone")])
def test_free_spheres_pickable_with_accurate_points(method, sphere_model):
    depth, masks = ray_trace(INTR, SPHERES)
    cfg = LocalizeConfig(method=method, sphere_fit=True, sphere_model=sphere_model)
    apples = localize(masks, make_frame(depth), config=cfg)
    assert [a.index for a in apples] == [0, 1]
    for apple, (centre, radius) in zip(apples, SPHERES):
        assert apple.pickable and apple.reason is None
        assert apple.circle_iou > 0.9
        truth = surface_point_on_ray(INTR, *apple.centre_px, centre, radius)
        # paper: the centre pixel is the rounded circle centre; robust: disc median (< 1 mm bias)
        assert np.abs(np.subtract(apple.picking_point, truth)).max() < 1.5e-3
        np.testing.assert_allclose(apple.fruit_centre, centre, atol=1.5e-3)
        assert apple.diameter_m == pytest.approx(2 * radius, abs=2e-3)
        assert apple.size_source == "sphere_fit"
        np.testing.assert_allclose(np.linalg.norm(apple.approach), 1.0)
    # the nearer apple is picked first
    assert apples[0].order == 0 and apples[1].order == 1
    json.dumps([a.to_dict() for a in apples])  # JSON-ready


def test_paper_point_is_eq_12_13_at_the_centre_pixel():
    depth, masks = ray_trace(INTR, SPHERES[:1])
    (apple,) = localize(masks, make_frame(depth), config=LocalizeConfig(method="paper"))
    u, v = apple.centre_px
    z = float(depth[int(np.floor(v + 0.5)), int(np.floor(u + 0.5))])  # the pixel holding the centre
    assert apple.depth_m == z and apple.depth_source == "centre_pixel"
    assert apple.picking_point == pytest.approx(((u - INTR.cx) * z / INTR.fx, (v - INTR.cy) * z / INTR.fy, z))


def test_deprojection_is_distortion_aware():
    coeffs = (-0.2, 0.05, 0.001, -0.001, 0.0)
    intr = Intrinsics(640, 480, 610.0, 605.0, 318.0, 243.0, model="brown_conrady", coeffs=coeffs)
    depth, masks = ray_trace(INTR, SPHERES[:1])  # pixel content does not matter for this check
    (apple,) = localize(masks, make_frame(depth, intr), config=LocalizeConfig(method="paper"))
    u, v = apple.centre_px
    dist = np.array(intr.coeffs)
    undist = cv2.undistortPoints(np.array([[[u, v]]], np.float64), intr.K, dist, criteria=(3, 50, 1e-12))[0, 0]
    z = apple.depth_m
    assert apple.picking_point == pytest.approx((undist[0] * z, undist[1] * z, z), abs=1e-6)


def test_circle_model_size_without_sphere_fit():
    depth, masks = ray_trace(INTR, SPHERES)
    apples = localize(masks, make_frame(depth), config=LocalizeConfig(method="robust", size_estimator="circle"))
    for apple, (centre, radius) in zip(apples, SPHERES):
        assert apple.size_source == "circle"
        assert apple.diameter_m == pytest.approx(2 * radius, abs=3e-3)
        np.testing.assert_allclose(apple.fruit_centre, centre, atol=3e-3)


def test_depth_hole_at_centre_paper_fails_robust_survives():
    depth, masks = ray_trace(INTR, SPHERES[:1])
    (probe,) = localize(masks, make_frame(depth), config=LocalizeConfig(method="paper"))
    u, v = (int(np.floor(c + 0.5)) for c in probe.centre_px)
    holed = depth.copy()
    holed[v - 3 : v + 4, u - 3 : u + 4] = 0  # a 7x7 hole (sunlight, specular) over the centre
    (paper,) = localize(masks, make_frame(holed), config=LocalizeConfig(method="paper"))
    (robust,) = localize(masks, make_frame(holed), config=LocalizeConfig(method="robust"))
    assert not paper.pickable and paper.reason == "no_valid_depth" and paper.picking_point is None
    assert robust.pickable and robust.depth_source == "disc"
    assert robust.depth_m == pytest.approx(probe.depth_m, abs=1.5e-3)


def test_flying_pixel_at_centre_misleads_paper_not_robust():
    depth, masks = ray_trace(INTR, SPHERES[:1])
    (probe,) = localize(masks, make_frame(depth), config=LocalizeConfig(method="paper"))
    u, v = (int(np.floor(c + 0.5)) for c in probe.centre_px)
    spiked = depth.copy()
    spiked[v, u] = 1.5  # one mixed/flying pixel
    (paper,) = localize(masks, make_frame(spiked), config=LocalizeConfig(method="paper", max_depth_m=1.2))
    (robust,) = localize(masks, make_frame(spiked), config=LocalizeConfig(method="robust", max_depth_m=1.2))
    assert paper.reason == "out_of_range"
    assert robust.pickable and robust.depth_m == pytest.approx(probe.depth_m, abs=1.5e-3)


def test_crescent_centre_off_apple_and_half_disc_occluded():
    vs, us = np.mgrid[:480, :640]
    r2 = (us - 300) ** 2 + (vs - 200) ** 2
    ring = (r2 <= 40**2) & (r2 >= 22**2)  # IoU with its circle ~0.7, centre on the hole
    crescent = (r2 <= 40**2) & ((us - 318) ** 2 + (vs - 200) ** 2 > 30**2)
    half = (r2 <= 40**2) & (us <= 300)
    quarter_moon = (r2 <= 40**2) & (us <= 285)
    depth = np.full((480, 640), 0.7, np.float32)
    for method in ("paper", "robust"):
        a_ring, a_cres, a_half, a_q = localize(
            np.stack([ring, crescent, half, quarter_moon]), make_frame(depth), config=LocalizeConfig(method=method)
        )
        assert a_ring.circle_iou >= 0.5 and a_ring.reason == "centre_off_apple"
        assert a_cres.reason in ("occluded", "centre_off_apple") and not a_cres.pickable
        assert a_half.reason is None or a_half.reason == "occluded"  # IoU ~0.5 sits on the threshold
        assert a_q.reason == "occluded" and a_q.circle_iou < 0.5
    cfg = LocalizeConfig(method="robust", iou_threshold=0.4)
    (cres,) = localize(crescent[None], make_frame(depth), config=cfg)
    assert cres.circle_iou >= 0.4 and cres.reason == "centre_off_apple"


def test_too_small_out_of_range_and_no_depth():
    far = [((0.0, 0.0, 1.6), 0.04)]
    depth, masks = ray_trace(INTR, far)
    (a,) = localize(masks, make_frame(depth), config=LocalizeConfig(max_depth_m=1.2))
    assert a.reason == "out_of_range" and a.picking_point is not None and a.picking_point[2] > 1.5
    (near,) = localize(masks, make_frame(depth), config=LocalizeConfig(min_depth_m=1.7))
    assert near.reason == "out_of_range"
    (unbounded,) = localize(masks, make_frame(depth))  # default: no working range
    assert unbounded.pickable
    tiny = np.zeros((1, 480, 640), bool)
    tiny[0, 100:105, 100:105] = True
    (b,) = localize(tiny, make_frame(np.full((480, 640), 0.5, np.float32)))
    assert b.reason == "too_small"
    (c,) = localize(np.zeros((1, 480, 640), bool), make_frame(depth))
    assert c.reason == "too_small" and c.area_px == 0
    depth, masks = ray_trace(INTR, SPHERES[:1])
    no_depth = RGBDFrame(np.zeros((480, 640, 3), np.uint8), None, INTR)
    (d,) = localize(masks, no_depth)
    assert d.reason == "no_valid_depth" and d.picking_point is None
    with pytest.raises(CameraError, match="no intrinsics"):
        localize(masks, RGBDFrame(np.zeros((480, 640, 3), np.uint8), depth, None, frame_id="f1"))
    assert REASONS == ("too_small", "low_score", "cut_by_border", "merged", "occluded", "centre_off_apple",
                       "no_valid_depth", "out_of_range", "invalid_point", "implausible_size")


def test_empty_input():
    depth, _ = ray_trace(INTR, [])
    assert localize(np.zeros((0, 480, 640), bool), make_frame(depth)) == []
    assert localize(np.zeros((0, 240, 320), bool), make_frame(depth), scores=[]) == []


def test_masks_at_another_resolution_are_resized_nearest():
    depth, masks = ray_trace(INTR, SPHERES)
    small = masks[:, ::2, ::2]  # 320x240
    full = localize(masks, make_frame(depth), scores=[0.9, 0.8])
    half = localize(small, make_frame(depth), scores=[0.9, 0.8])
    expected = resize_masks(small, 480, 640)
    np.testing.assert_array_equal(expected[0], np.repeat(np.repeat(small[0], 2, 0), 2, 1))
    for a, b in zip(full, half):
        assert b.pickable == a.pickable and b.score == a.score
        assert np.hypot(a.centre_px[0] - b.centre_px[0], a.centre_px[1] - b.centre_px[1]) < 2.0
        assert np.abs(np.subtract(a.picking_point, b.picking_point)).max() < 4e-3
    # boxes (e.g. from the model) only narrow the search; results are the same
    from pomona.ops.masks import masks_to_boxes

    boxed = localize(small, make_frame(depth), scores=[0.9, 0.8], boxes=masks_to_boxes(small))
    assert [(a.centre_px, a.picking_point) for a in boxed] == [(a.centre_px, a.picking_point) for a in half]
    with pytest.raises(SizeMismatchError, match="boxes"):
        localize(masks, make_frame(depth), boxes=np.zeros((1, 4)))
    with pytest.raises(SizeMismatchError, match="not a rescale"):
        localize(masks[:, :, :400], make_frame(depth))
    with pytest.raises(SizeMismatchError, match="scores"):
        localize(masks, make_frame(depth), scores=[0.5])


def test_occluded_by_a_leaf_and_picking_order():
    spheres = [((0.0, 0.0, 0.60), 0.035), ((0.10, 0.0, 0.62), 0.035), ((-0.12, 0.0, 0.90), 0.04)]
    # a leaf in front of half of sphere 1
    u1 = int(round(INTR.project(np.array([0.10, 0.0, 0.62]))[0]))
    depth, masks = ray_trace(INTR, spheres, occluders=[(u1 - 60, 0, u1 + 3, 480, 0.3)])
    apples = localize(masks, make_frame(depth), scores=[0.5, 0.9, 0.99])
    assert apples[1].reason == "occluded" and apples[1].order is None
    assert apples[0].order == 0 and apples[2].order == 1
    # same depth layer: the less occluded apple goes first
    depth, masks = ray_trace(INTR, spheres[:2], occluders=[(u1 + 25, 0, u1 + 60, 480, 0.3)])
    a, b = localize(masks, make_frame(depth))
    assert a.pickable and b.pickable and b.circle_iou < a.circle_iou and (a.order, b.order) == (0, 1)


def test_normal_approach_points_into_the_fruit():
    centre, radius = (0.15, 0.08, 0.55), 0.04
    depth, masks = ray_trace(INTR, [(centre, radius)])
    (ray,) = localize(masks, make_frame(depth), config=LocalizeConfig(sphere_fit=True, approach="ray"))
    (nrm,) = localize(masks, make_frame(depth), config=LocalizeConfig(sphere_fit=True, approach="normal"))
    pp = np.array(ray.picking_point)
    np.testing.assert_allclose(ray.approach, pp / np.linalg.norm(pp), atol=1e-12)
    inward = np.array(centre) - np.array(nrm.picking_point)
    np.testing.assert_allclose(nrm.approach, inward / np.linalg.norm(inward), atol=0.03)


def test_config_validation():
    with pytest.raises(ConfigError, match="method"):
        LocalizeConfig(method="magic")
    with pytest.raises(ConfigError, match="approach"):
        LocalizeConfig(approach="sideways")
    with pytest.raises(ConfigError, match="radius_range"):
        LocalizeConfig(radius_range_m=(0.06, 0.02))


ORCHARD_STEM = "20210927_121804_k_r2_e_000_150_138_2_0"


@pytest.mark.realdata
def test_real_reference_spheres_diameters(shared_data):
    """The two reference balls of the Azure Kinect orchard frame (60 and 120 mm).

    With the data authors' focal length (fx = fy = 1040) the cone-constrained sphere fit gives
    both within 8 % (measured 55.9 and 119.8 mm); the factory fx of intrinsics.json (917) makes
    every size ~12 % larger, so the larger focal length is the better one.
    """
    import dataclasses

    from pomona.data.formats._common import read_label_image
    from pomona.data.io import load_frame

    folder = shared_data / "azure-kinect-orchard"
    labels_of = json.loads((folder / f"{ORCHARD_STEM}_instances.json").read_text())["labels"]
    label = {tag: int(k) for k, tag in labels_of.items()}
    labels = read_label_image(folder / f"{ORCHARD_STEM}_instances.png")
    factory = Intrinsics.load(folder / "intrinsics.json")
    frame = load_frame(folder / f"{ORCHARD_STEM}_color.png", folder / f"{ORCHARD_STEM}_depth_mm.png", factory)
    masks = np.stack([labels == label["BALL_060"], labels == label["BALL_120"]])
    cfg = LocalizeConfig(sphere_fit=True, sphere_model="cone", radius_range_m=(0.015, 0.09), max_depth_m=2.0)
    authors = dataclasses.replace(frame, intrinsics=dataclasses.replace(factory, fx=1040.0, fy=1040.0))
    small, large = localize(masks, authors, config=cfg)
    assert small.size_source == large.size_source == "sphere_fit"
    assert small.diameter_m == pytest.approx(0.060, rel=0.08)
    assert large.diameter_m == pytest.approx(0.120, rel=0.08)
    small_f, large_f = localize(masks, frame, config=cfg)
    assert small_f.diameter_m > small.diameter_m and large_f.diameter_m > large.diameter_m


def test_apple_cut_by_the_image_border():
    # a sphere whose silhouette is cut by the left border but keeps IoU >= 0.5
    centre = INTR.deproject(12.0, 240.0, 0.6)
    depth, masks = ray_trace(INTR, [(centre, 0.03)])
    (paper,) = localize(masks, make_frame(depth), config=LocalizeConfig(method="paper"))
    (robust,) = localize(masks, make_frame(depth), config=LocalizeConfig(method="robust"))
    assert masks[0][:, 0].any() and paper.circle_iou >= 0.5
    assert paper.pickable  # the paper has no border rule
    assert robust.reason == "cut_by_border"
    (lenient,) = localize(masks, make_frame(depth), config=LocalizeConfig(method="robust", border_px=-1))
    assert lenient.pickable


def test_soft_masks_are_thresholded_at_half():
    depth, masks = ray_trace(INTR, SPHERES)
    soft = masks.astype(np.float32) * 0.8 + 0.2  # background 0.2, fruit 1.0
    hard = localize(masks, make_frame(depth))
    from_soft = localize(soft, make_frame(depth))
    assert [(a.centre_px, a.picking_point) for a in from_soft] == [(a.centre_px, a.picking_point) for a in hard]


def test_every_apple_carries_the_box_of_its_mask():
    masks = np.zeros((3, 60, 80), bool)
    masks[0, 10:20, 5:30] = True
    masks[1, 40:59, 60:80] = True
    frame = RGBDFrame(np.zeros((60, 80, 3), np.uint8), None, None, frame_id="boxes")
    apples = localize(masks, frame)
    assert apples[0].box_px == (5.0, 10.0, 30.0, 20.0) and apples[1].box_px == (60.0, 40.0, 80.0, 59.0)
    assert apples[2].box_px is None and apples[2].reason == "too_small"
    assert json.loads(json.dumps(apples[0].to_dict()))["box_px"] == [5.0, 10.0, 30.0, 20.0]
