"""Pure geometry: enclosing circle, circle IoU, robust depth, sphere fits (independent arithmetic)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pomona.camera import Intrinsics
from pomona.ops.geometry import (
    Circle,
    circle_mask,
    fit_sphere_lstsq,
    fit_sphere_ransac,
    mask_bbox,
    mask_circle_iou,
    min_enclosing_circle,
    robust_disc_depth,
    sphere_radius_from_circle,
)


def disc(h, w, u, v, r):
    vs, us = np.mgrid[:h, :w]
    return (us - u) ** 2 + (vs - v) ** 2 <= r * r


def test_deproject_matches_eq_12_13_by_hand():
    intr = Intrinsics(640, 480, fx=600.0, fy=590.0, cx=320.5, cy=239.0)
    u, v, z = np.array([100.0, 320.5, 600.0]), np.array([50.0, 239.0, 470.0]), np.array([0.5, 0.8, 1.1])
    got = intr.deproject(u, v, z)
    for i in range(3):  # Eq. 12-13 written out
        x = (u[i] - 320.5) * z[i] / 600.0
        y = (v[i] - 239.0) * z[i] / 590.0
        assert got[i] == pytest.approx([x, y, z[i]], abs=1e-12)
    back = intr.project(got)  # and the round trip
    np.testing.assert_allclose(back, np.stack([u, v], 1), atol=1e-9)


def test_min_enclosing_circle_of_a_disc_and_of_two_pieces():
    mask = disc(100, 120, 60.0, 40.0, 20.0)
    c = min_enclosing_circle(mask)
    assert c.u == pytest.approx(60.0, abs=0.6) and c.v == pytest.approx(40.0, abs=0.6)
    assert c.radius == pytest.approx(20.0, abs=1.0)
    # two squares: the circle must enclose both (pooled outer contours)
    two = np.zeros((50, 100), bool)
    two[10:20, 10:20] = True
    two[30:40, 80:90] = True
    c2 = min_enclosing_circle(two)
    vs, us = np.nonzero(two)
    assert np.sqrt((us - c2.u) ** 2 + (vs - c2.v) ** 2).max() <= c2.radius + 1e-3
    # offset is added for cropped masks
    c3 = min_enclosing_circle(two[5:45, 5:95], offset=(5, 5))
    assert (c3.u, c3.v, c3.radius) == pytest.approx((c2.u, c2.v, c2.radius), abs=1e-4)
    assert min_enclosing_circle(np.zeros((10, 10), bool)) is None
    assert mask_bbox(np.zeros((10, 10), bool)) is None
    assert mask_bbox(two) == (10, 10, 80, 30)


def test_min_enclosing_circle_equals_cv2_on_all_pixels():
    rng = np.random.default_rng(3)
    for _ in range(5):
        mask = np.zeros((80, 80), np.uint8)
        pts = rng.integers(10, 70, size=(6, 2)).astype(np.int32)
        cv2.fillPoly(mask, [cv2.convexHull(pts)], 1)
        vs, us = np.nonzero(mask)
        (u, v), r = cv2.minEnclosingCircle(np.stack([us, vs], 1).astype(np.float32))
        c = min_enclosing_circle(mask > 0)
        assert (c.u, c.v, c.radius) == pytest.approx((u, v, r), abs=1e-3)


def test_circle_iou_full_disc_near_one_half_disc_near_half():
    full = disc(200, 200, 100.0, 100.0, 40.0)
    c = min_enclosing_circle(full)
    assert mask_circle_iou(full, c) > 0.97
    # a half disc with its chord kept: the enclosing circle of the half is the same circle
    half = full.copy()
    half[:, 101:] = False
    ch = min_enclosing_circle(half)
    assert ch.radius == pytest.approx(40.0, abs=1.0)
    iou = mask_circle_iou(half, ch)
    assert iou == pytest.approx(half.sum() / circle_mask(200, 200, ch).sum(), abs=1e-9)
    assert 0.45 < iou < 0.56
    # a disc cut by the image border counts the disc outside the image
    cut = disc(200, 200, 10.0, 100.0, 40.0)
    assert mask_circle_iou(cut, Circle(10.0, 100.0, 40.0)) == pytest.approx(cut.sum() / (math.pi * 1600), rel=0.03)


def test_robust_disc_depth_handles_holes_and_falls_back():
    depth = np.full((60, 60), 0.8, np.float32)
    mask = disc(60, 60, 30, 30, 20)
    circle = Circle(30.0, 30.0, 20.0)
    depth[25:36, 25:36] = 0  # hole over the centre (bigger than the disc of radius 6)
    depth[10, 30] = 5.0  # flying pixel
    z, n, source = robust_disc_depth(depth, mask, circle, disc_fraction=0.3)
    assert source == "mask" and z == pytest.approx(0.8)
    depth[25:36, 25:36] = 0.8
    depth[30, 30] = 0
    z, n, source = robust_disc_depth(depth, mask, circle, disc_fraction=0.3)
    assert source == "disc" and z == pytest.approx(0.8) and n == circle_mask(60, 60, Circle(30, 30, 6)).sum() - 1
    z, n, source = robust_disc_depth(np.zeros_like(depth), mask, circle)
    assert z is None and source == "none"


def test_sphere_radius_from_circle_matches_projection():
    intr = Intrinsics(640, 480, 600.0, 600.0, 320.0, 240.0)
    for radius, distance in [(0.03, 0.5), (0.04, 0.9), (0.06, 0.4)]:
        r_px = 600.0 * math.tan(math.asin(radius / distance))  # silhouette cone of an on-axis sphere
        assert sphere_radius_from_circle(r_px, intr.fx, distance - radius) == pytest.approx(radius, rel=1e-9)


def visible_cap(rng, centre, radius, n, noise, outlier_fraction):
    """Points on the part of a sphere the camera at the origin sees, with noise and outliers."""
    d = rng.normal(size=(n * 6, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = centre + radius * d
    towards_camera = -p / np.linalg.norm(p, axis=1, keepdims=True)
    p = p[(d * towards_camera).sum(1) > 0.3][:n]  # the cap within ~72 deg of the view ray
    p = p + rng.normal(scale=noise, size=p.shape)
    k = int(outlier_fraction * len(p))
    p[:k] += rng.normal(scale=0.03, size=(k, 3))
    return p


def test_sphere_fit_recovers_noisy_caps_with_outliers():
    # Stated tolerance: 1 mm noise, 15 % outliers, caps of 72 deg -> centre within 2 mm, radius within 1.5 mm.
    rng = np.random.default_rng(7)
    for _ in range(10):
        centre = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.4, 1.0)])
        radius = rng.uniform(0.03, 0.05)
        pts = visible_cap(rng, centre, radius, 1500, 0.001, 0.15)
        fit = fit_sphere_ransac(pts, radius_range=(0.025, 0.06), inlier_threshold=0.003)
        assert fit is not None
        assert np.linalg.norm(fit.centre - centre) < 0.002
        assert abs(fit.radius - radius) < 0.0015
    # without noise the least-squares fit is exact
    pts = visible_cap(rng, np.array([0.1, 0.0, 0.7]), 0.04, 300, 0.0, 0.0)
    exact = fit_sphere_lstsq(pts)
    assert exact.radius == pytest.approx(0.04, abs=1e-9)
    np.testing.assert_allclose(exact.centre, [0.1, 0.0, 0.7], atol=1e-9)


def test_sphere_fit_radius_gate_and_degenerate_input():
    rng = np.random.default_rng(1)
    big = visible_cap(rng, np.array([0.0, 0.0, 1.0]), 0.2, 800, 0.0005, 0.0)  # a 40 cm ball is no apple
    assert fit_sphere_ransac(big, radius_range=(0.025, 0.06)) is None
    plane = np.stack([rng.uniform(-1, 1, 200), rng.uniform(-1, 1, 200), np.ones(200)], 1)
    assert fit_sphere_ransac(plane) is None
    assert fit_sphere_lstsq(plane) is None or fit_sphere_lstsq(plane).radius > 10
    assert fit_sphere_ransac(np.zeros((3, 3))) is None
    assert fit_sphere_lstsq(np.zeros((0, 3))) is None


def test_cone_sphere_fit_from_silhouette_and_noisy_depth():
    from pomona.ops.geometry import fit_sphere_in_cone

    rng = np.random.default_rng(11)
    for _ in range(5):
        centre = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.5, 1.2)])
        radius = rng.uniform(0.03, 0.05)
        pts = visible_cap(rng, centre, radius, 800, 0.002, 0.1)
        distance = np.linalg.norm(centre)
        fit = fit_sphere_in_cone(pts, centre / distance, math.asin(radius / distance))
        assert np.linalg.norm(fit.centre - centre) < 0.002 and abs(fit.radius - radius) < 0.0002
    assert fit_sphere_in_cone(np.array([[1.0, 0.0, 0.0]]), np.array([0.0, 0.0, 1.0]), 0.01) is None


def test_disc_pixel_count_matches_rasterised_disc():
    from pomona.ops.geometry import disc_pixel_count

    rng = np.random.default_rng(5)
    for _ in range(20):
        c = Circle(rng.uniform(30, 70), rng.uniform(30, 70), rng.uniform(0.5, 25))
        assert disc_pixel_count(c) == circle_mask(100, 100, c).sum()
    assert disc_pixel_count(Circle(10.0, 10.0, 0.0)) == 1


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(2, 37), st.integers(2, 37), st.integers(1, 6)), min_size=1, max_size=4))
def test_enclosing_circle_and_iou_properties(blobs):
    """Random unions of discs: the circle encloses every pixel centre, is no larger than the
    circle around the mask's bounding box, and the IoU agrees with a brute-force count."""
    mask = np.zeros((40, 40), bool)
    for u, v, r in blobs:
        mask |= disc(40, 40, u, v, r)
    c = min_enclosing_circle(mask)
    vs, us = np.nonzero(mask)
    assert np.sqrt((us - c.u) ** 2 + (vs - c.v) ** 2).max() <= c.radius + 1e-3
    assert c.radius <= 0.5 * np.hypot(us.max() - us.min(), vs.max() - vs.min()) + 1e-3
    iou = mask_circle_iou(mask, c)
    big = np.zeros((120, 120), bool)  # the same mask far from any border: brute force on a full grid
    big[40:80, 40:80] = mask
    disc_big = circle_mask(120, 120, Circle(c.u + 40, c.v + 40, c.radius))
    brute = (big & disc_big).sum() / (big | disc_big).sum()
    assert 0.0 < iou <= 1.0 and iou == pytest.approx(brute, abs=1e-9)
