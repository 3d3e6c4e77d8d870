"""Lens distortion in sizing and the self-calibration of focal length and k1 from reference spheres.

Spheres are ray-cast through a known Brown-Conrady lens with OpenCV's own inverse
(``cv2.undistortPoints`` gives each pixel's ray), independently of pomona's camera model; the
truth is the sphere's diameter and the lens.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pomona.camera import Intrinsics
from pomona.errors import DataError
from pomona.ops.sizing import centre_distance, fit_silhouette
from pomona.sizing import calibrate_from_spheres, radial_elongation

W, H, F = 1920, 1080, 900.0
LENS = Intrinsics(W, H, F, F, 960.4, 540.3, model="brown_conrady", coeffs=(0.12, 0.0, 0.0, 0.0, 0.0))
PINHOLE = Intrinsics(W, H, F, F, 960.4, 540.3)
# (centre in metres, diameter): a 60 mm sphere near the axis, a 120 mm one far off it
SPHERES = (((-0.12, 0.05, 1.35), 0.060), ((0.72, 0.40, 1.40), 0.120))


def cast(spheres, intr: Intrinsics):
    """Full-frame masks and depth (metres along the axis, 0 = none) of ``spheres`` seen through
    ``intr``; each pixel's ray from cv2.undistortPoints (only a window around each sphere is cast)."""
    depth = np.zeros((H, W), np.float32)
    masks = []
    dist = np.array(intr.coeffs if intr.model != "none" else (0.0,) * 5, np.float64)
    for centre, diameter in spheres:
        c = np.asarray(centre, np.float64)
        radius = diameter / 2.0
        u0, v0 = cv2.projectPoints(c[None], np.zeros(3), np.zeros(3), intr.K, dist)[0].reshape(2)
        half = int(2.0 * intr.fx * radius / c[2]) + 12
        u_lo, v_lo = max(int(u0) - half, 0), max(int(v0) - half, 0)
        u_hi, v_hi = min(int(u0) + half, W), min(int(v0) + half, H)
        vs, us = np.mgrid[v_lo:v_hi, u_lo:u_hi]
        pix = np.stack([us.ravel(), vs.ravel()], 1).astype(np.float64)[:, None]
        xy = cv2.undistortPoints(pix, intr.K, dist, criteria=(3, 100, 1e-14))[:, 0]
        rays = np.concatenate([xy, np.ones((len(xy), 1))], 1)
        along = rays @ c
        norm2 = (rays * rays).sum(1)
        disc = along * along - norm2 * (c @ c - radius * radius)
        hit = disc >= 0
        t = (along - np.sqrt(np.maximum(disc, 0.0))) / norm2  # nearer root; = z since the ray has z = 1
        mask = np.zeros((H, W), bool)
        mask[vs.ravel()[hit], us.ravel()[hit]] = True
        depth[vs.ravel()[hit], us.ravel()[hit]] = t[hit]
        masks.append(mask)
    return masks, depth


@pytest.fixture(scope="module")
def distorted():
    return cast(SPHERES, LENS)


def size(mask, depth, intr):
    cone = fit_silhouette(mask, intr, (0, 0), (W, H))
    d, _, _ = centre_distance(mask, depth, (0, 0), intr, cone.axis, cone.sin_half_angle)
    return 2.0 * d * cone.sin_half_angle, cone


def test_deprojection_matches_opencv_undistort_points():
    u, v = np.meshgrid(np.linspace(0, W - 1, 13), np.linspace(0, H - 1, 9))
    points = LENS.deproject(u.ravel(), v.ravel(), 1.0)
    cv = cv2.undistortPoints(np.stack([u.ravel(), v.ravel()], 1)[:, None].astype(np.float64), LENS.K,
                             np.array(LENS.coeffs), criteria=(3, 100, 1e-14))[:, 0]
    assert np.abs(points[:, :2] - cv).max() < 1e-7
    assert np.abs(LENS.project(points) - np.stack([u.ravel(), v.ravel()], 1)).max() < 1e-6  # round trip


def test_the_silhouette_undoes_the_lens_and_ignoring_it_misreads_off_axis_spheres(distorted):
    masks, depth = distorted
    for mask, (_, diameter) in zip(masks, SPHERES):
        right, cone = size(mask, depth, LENS)
        assert abs(right - diameter) < 0.01 * diameter
        assert abs(radial_elongation(cone)) < 0.015  # round through the right lens model
    wrong, cone = size(masks[1], depth, PINHOLE)  # the lens ignored: the far sphere looks bigger and stretched
    assert wrong > 1.04 * SPHERES[1][1]
    assert radial_elongation(cone) > 0.04


def test_zero_coefficients_give_exactly_the_pinhole_result():
    masks, depth = cast(SPHERES, PINHOLE)
    zero = Intrinsics(W, H, F, F, 960.4, 540.3, model="brown_conrady", coeffs=(0.0,) * 5)
    for mask in masks:
        a, cone_a = size(mask, depth, PINHOLE)
        b, cone_b = size(mask, depth, zero)
        assert a == b and np.array_equal(cone_a.axis, cone_b.axis)


def test_calibration_recovers_focal_length_and_k1(distorted):
    masks, depth = distorted
    start = Intrinsics(W, H, 1000.0, 1000.0, 960.4, 540.3)  # 11 % off, no distortion
    truth = [d for _, d in SPHERES]
    cal = calibrate_from_spheres(masks, depth, start, truth, fit_k1=True, k1_grid=np.arange(0.0, 0.25, 0.04))
    assert cal.intrinsics.fx == pytest.approx(F, rel=0.01)
    assert cal.k1 == pytest.approx(0.12, abs=0.03)
    assert (cal.parameters, cal.constraints) == (2, 4)
    assert np.allclose(cal.diameter_m, truth, rtol=0.01)
    # f alone cannot absorb the lens: the two spheres then disagree
    alone = calibrate_from_spheres(masks, depth, start, truth)
    assert alone.parameters == 1 and alone.k1 == 0.0
    err = np.array(alone.diameter_m) / np.array(truth) - 1.0
    assert err[1] - err[0] > 0.02


def test_calibration_of_the_focal_length_alone_on_a_pinhole_scene():
    masks, depth = cast(SPHERES, PINHOLE)
    cal = calibrate_from_spheres(masks, depth, Intrinsics(W, H, 820.0, 820.0, 960.4, 540.3), [0.06, 0.12])
    assert cal.intrinsics.fx == pytest.approx(F, rel=0.005)
    assert cal.intrinsics.model == "none"


def test_calibration_errors_name_the_problem(distorted):
    masks, depth = distorted
    with pytest.raises(DataError, match="one diameter per mask"):
        calibrate_from_spheres(masks, depth, LENS, [0.06])
    with pytest.raises(DataError, match="positive"):
        calibrate_from_spheres(masks, depth, LENS, [0.06, -1.0])
    with pytest.raises(DataError, match="sphere 0: no silhouette size"):
        calibrate_from_spheres([np.zeros((H, W), bool)], depth, LENS, [0.06])
