"""Size estimators (pomona.sizing, pomona.ops.sizing) against ray-cast spheres and ellipsoids with exact truth.

Every scene is cast under the pinhole model (z-buffered, exact surface depth), so the truth is the
ellipsoid's own centre and semi-axes. "Noisy" scenes add what a real time-of-flight frame has: the
mask's boundary pixels flipped at random (edge noise of a segmenter), 75 % of the depth missing, 2 mm
depth noise and flying pixels (the background's depth) on the mask's two-pixel rim.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pomona.camera import Intrinsics
from pomona.data.frame import RGBDFrame
from pomona.errors import ConfigError
from pomona.localize import LocalizeConfig, localize
from pomona.ops.sizing import (
    centre_distance,
    cone_distances,
    consistent_median,
    fit_circle,
    fit_silhouette,
    fit_silhouettes,
    outline_points,
    rectify,
)
from pomona.sizing import SIZE_ESTIMATORS

INTR = Intrinsics(640, 480, 600.0, 600.0, 320.0, 240.0)
BACKGROUND_M = 1.5


def rotation(yaw: float, pitch: float) -> np.ndarray:
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    rx = np.array([[1.0, 0, 0], [0, cp, -sp], [0, sp, cp]])
    return rz @ rx


def cast(objects, intr=INTR, background=BACKGROUND_M, occluders=()):
    """Depth and visible masks of ellipsoids ``(centre, semi_axes, rotation or None)`` (columns of
    the rotation = local axes), z-buffered, in front of a wall at ``background`` metres;
    ``occluders`` = ``(u0, v0, u1, v1, z)`` fronto-parallel rectangles (leaves)."""
    vs, us = np.mgrid[: intr.height, : intr.width].astype(np.float64)
    rays = np.stack([(us - intr.cx) / intr.fx, (vs - intr.cy) / intr.fy, np.ones_like(us)], -1)  # z = 1
    depth = np.full(us.shape, np.inf)
    owner = np.full(us.shape, -1)
    for k, (centre, semi, rot) in enumerate(objects):
        rot = np.eye(3) if rot is None else np.asarray(rot, np.float64)
        semi = np.asarray(semi, np.float64)
        origin = (-np.asarray(centre, np.float64) @ rot) / semi  # camera centre in the unit-sphere frame
        direction = (rays @ rot) / semi
        a = (direction * direction).sum(-1)
        b = 2.0 * (direction * origin).sum(-1)
        c = origin @ origin - 1.0
        disc = b * b - 4 * a * c
        t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)  # = depth (ray z = 1)
        nearer = t < depth
        depth[nearer], owner[nearer] = t[nearer], k
    for u0, v0, u1, v1, z in occluders:
        region = np.zeros(us.shape, bool)
        region[v0:v1, u0:u1] = True
        nearer = region & (z < depth)
        depth[nearer], owner[nearer] = z, -2
    masks = np.stack([owner == k for k in range(len(objects))])
    depth = np.where(np.isfinite(depth), depth, background).astype(np.float32)
    return depth, masks


def degrade(depth, masks, seed=0, holes=0.75):
    """Edge noise on the first mask, depth holes, noise and flying rim pixels (see the module docstring)."""
    rng = np.random.default_rng(seed)
    depth, masks = depth.copy(), masks.copy()
    mask = masks[0].astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    ring = (cv2.dilate(mask, kernel) > 0) & (cv2.erode(mask, kernel) == 0)
    masks[0] ^= ring & (rng.random(ring.shape) < 0.3)
    rim = (mask > 0) & (cv2.erode(mask, kernel, iterations=2) == 0)
    depth[rim & (rng.random(rim.shape) < 0.5)] = BACKGROUND_M
    depth += (rng.normal(0.0, 0.002, depth.shape) * (depth > 0)).astype(np.float32)
    depth[rng.random(depth.shape) < holes] = 0
    return depth, masks


def frame_of(depth, intr=INTR):
    return RGBDFrame(np.zeros((intr.height, intr.width, 3), np.uint8), depth, intr, frame_id="cast")


def run(estimator, depth, masks, **kwargs):
    (apple,) = localize(masks[:1], frame_of(depth), config=LocalizeConfig(size_estimator=estimator, **kwargs))
    return apple


SPHERE_CENTRE = ((0.0, 0.0, 0.7), (0.035,) * 3, None)
SPHERE_CORNER = ((0.28, 0.20, 0.7), (0.035,) * 3, None)  # 36 degrees off the axis
ELLIPSOID = ((0.1, 0.05, 0.8), (0.040, 0.032, 0.036), None)
ELLIPSOID_CORNER = ((-0.31, 0.22, 0.75), (0.040, 0.032, 0.036), None)


# ---------------------------------------------------------------------------- geometry pieces
def test_rectify_maps_a_cone_to_a_circle_of_radius_tan_theta():
    rng = np.random.default_rng(1)
    axis = np.array([0.3, -0.2, 1.0])
    axis /= np.linalg.norm(axis)
    theta = 0.05
    helper = np.cross(axis, [0.0, 1.0, 0.0])
    helper /= np.linalg.norm(helper)
    other = np.cross(axis, helper)
    phi = rng.uniform(0, 2 * np.pi, 50)
    rays = np.cos(theta) * axis + np.sin(theta) * (np.cos(phi)[:, None] * helper + np.sin(phi)[:, None] * other)
    xy, e1, e2 = rectify(rays, axis)
    np.testing.assert_allclose(np.linalg.norm(xy, axis=1), np.tan(theta), rtol=1e-12)
    assert abs(e1 @ axis) < 1e-12 and abs(e2 @ axis) < 1e-12 and abs(e1 @ e2) < 1e-12


def test_fit_circle_is_exact_and_trims_a_stem():
    angles = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    circle = np.stack([3.0 + 25.0 * np.cos(angles), -2.0 + 25.0 * np.sin(angles)], 1)
    stem = np.stack([np.full(15, 3.0), -2.0 - 25.0 - np.arange(3, 18)], 1)  # a 15-point spike
    centre, radius, inliers = fit_circle(np.concatenate([circle, stem]))
    np.testing.assert_allclose(centre, (3.0, -2.0), atol=1e-6)
    assert radius == pytest.approx(25.0, abs=1e-6)
    assert inliers[:120].all() and not inliers[120:].any()
    assert fit_circle(circle[:4]) is None


def test_cone_distances_are_exact_on_a_sphere():
    rng = np.random.default_rng(2)
    centre, radius = np.array([0.1, -0.05, 0.9]), 0.04
    distance = np.linalg.norm(centre)
    axis = centre / distance
    normals = rng.normal(size=(200, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    points = centre + radius * normals
    visible = points[(normals @ axis) < -0.3]  # the front of the sphere
    np.testing.assert_allclose(cone_distances(visible, axis, radius / distance), distance, rtol=1e-9)
    assert np.isnan(cone_distances(np.array([[1.0, 0.0, 0.0]]), axis, radius / distance)).all()
    d, used = consistent_median(np.r_[np.full(9, 1.0), 5.0, np.nan], band=0.1)
    assert d == 1.0 and used == 9


def test_outline_points_drop_the_image_border_and_mark_the_hull():
    mask = np.zeros((40, 60), bool)
    cv2.circle(mask.view(np.uint8), (10, 20), 15, 1, -1)  # cut by the left border
    mask[16:25, 17:30] = False  # a bite out of the right side: concave, not on the hull
    points, on_hull = outline_points(mask, image_size=(60, 40))
    assert len(points) and (points[:, 0] > 0).all()
    deep_in_bite = (points[:, 0] <= 20) & (points[:, 1] >= 15) & (points[:, 1] <= 25) & (points[:, 0] >= 16)
    assert deep_in_bite.any() and not on_hull[deep_in_bite].any()
    assert on_hull[points[:, 1] < 8].all()  # the round top is


# ---------------------------------------------------------------------------- estimators on exact scenes
@pytest.mark.parametrize("estimator,tolerance_mm", [("silhouette", 0.5), ("circle", 0.5), ("cone", 0.5),
                                                    ("free", 0.5), ("naive", 3.0)])
def test_each_estimator_on_a_clean_sphere_on_the_axis(estimator, tolerance_mm):
    depth, masks = cast([SPHERE_CENTRE])
    apple = run(estimator, depth, masks)
    assert apple.size_estimator == estimator and apple.size_note is None
    assert apple.diameter_m == pytest.approx(0.070, abs=tolerance_mm / 1000)
    np.testing.assert_allclose(apple.fruit_centre, SPHERE_CENTRE[0], atol=2 * tolerance_mm / 1000)


def test_perspective_the_silhouette_holds_off_axis_where_circles_overestimate():
    depth, masks = cast([SPHERE_CORNER])
    silhouette, circle, cone = (run(e, depth, masks) for e in ("silhouette", "circle", "cone"))
    assert silhouette.pickable
    assert silhouette.diameter_m == pytest.approx(0.070, abs=0.3e-3)
    np.testing.assert_allclose(silhouette.fruit_centre, SPHERE_CORNER[0], atol=0.5e-3)
    # the image of an off-axis sphere is stretched radially by 1 / cos(36 deg) = 1.24: the enclosing
    # circle (and the cone fitted in it) take the stretch for size
    assert circle.diameter_m - 0.070 > 6e-3 and cone.diameter_m - 0.070 > 3e-3
    np.testing.assert_allclose(silhouette.axes_m, (0.070, 0.070), atol=0.5e-3)


@pytest.mark.parametrize("scene", [SPHERE_CENTRE, SPHERE_CORNER])
@pytest.mark.parametrize("seed", [0, 1])
def test_silhouette_with_edge_noise_holes_and_flying_pixels(scene, seed):
    depth, masks = degrade(*cast([scene]), seed=seed)
    apple = run("silhouette", depth, masks)
    truth = 2 * np.mean(scene[1])
    assert apple.size_estimator == "silhouette"
    assert apple.diameter_m == pytest.approx(truth, abs=1.0e-3)
    assert np.linalg.norm(np.subtract(apple.fruit_centre, scene[0])) < 1.5e-3
    # the enclosing circle grows with every noisy pixel outside the silhouette
    circle = run("circle", depth, masks)
    assert abs(circle.diameter_m - truth) > abs(apple.diameter_m - truth)


@pytest.mark.parametrize("scene", [ELLIPSOID, ELLIPSOID_CORNER])
@pytest.mark.parametrize("noisy", [False, True])
def test_silhouette_reports_the_two_axes_of_an_ellipsoid(scene, noisy):
    depth, masks = cast([scene])
    if noisy:
        depth, masks = degrade(depth, masks, seed=3)
    apple = run("silhouette", depth, masks)
    major, minor = apple.axes_m
    # seen along its third axis, an ellipsoid's outline has (nearly: 0.1 % at this distance) its other two
    assert major == pytest.approx(0.080, rel=0.02) and minor == pytest.approx(0.064, rel=0.02)
    assert apple.diameter_m == pytest.approx(0.072, rel=0.02)  # the circle between them
    assert np.linalg.norm(np.subtract(apple.fruit_centre, scene[0])) < 2e-3
    circle = run("circle", depth, masks)
    assert circle.diameter_m > 0.080  # the enclosing circle takes the major axis, and more off the axis


def test_rotated_ellipsoid_orientation_follows_its_major_axis():
    rot = rotation(np.deg2rad(30), 0.0)  # local x (the 40 mm semi-axis) turned 30 degrees towards +v
    depth, masks = cast([((0.0, 0.0, 0.8), (0.040, 0.030, 0.034), rot)])
    cone = fit_silhouette(masks[0], INTR, image_size=(640, 480))
    assert cone.orientation_deg == pytest.approx(30.0, abs=2.0)


def test_silhouette_of_a_half_hidden_sphere_uses_the_arc_it_sees():
    centre, semi, _ = SPHERE_CENTRE
    u_centre = int(round(INTR.cx))
    depth, masks = cast([SPHERE_CENTRE], occluders=[(u_centre + 8, 0, 640, 480, 0.5)])  # a leaf hides the right part
    apple = run("silhouette", depth, masks, iou_threshold=0.0)
    assert apple.diameter_m == pytest.approx(0.070, abs=1.5e-3)
    cone = fit_silhouette(masks[0], INTR, image_size=(640, 480))
    assert cone.coverage < 0.75 and cone.tan_axes is None  # two axes only from a whole outline
    assert apple.axes_m is None


def test_silhouette_ignores_the_image_border():
    depth, masks = cast([((-0.37, 0.0, 0.7), (0.035,) * 3, None)])  # cut by the left border
    assert masks[0][:, 0].any()
    apple = run("silhouette", depth, masks, border_px=-1)
    assert apple.diameter_m == pytest.approx(0.070, abs=1.0e-3)


def test_free_fit_is_biased_by_flying_pixels_and_the_silhouette_is_not():
    depth, masks = degrade(*cast([SPHERE_CENTRE]), seed=4, holes=0.0)
    free, silhouette = run("free", depth, masks), run("silhouette", depth, masks)
    assert abs(silhouette.diameter_m - 0.070) < 1e-3
    assert abs(free.diameter_m - 0.070) > abs(silhouette.diameter_m - 0.070)


def test_centre_distance_falls_back_to_the_whole_mask_and_to_none():
    depth, masks = cast([SPHERE_CENTRE])
    cone = fit_silhouette(masks[0], INTR)
    only_rim = np.where(cv2.erode(masks[0].astype(np.uint8), np.ones((3, 3), np.uint8), iterations=2) > 0, 0, depth)
    d, used, source = centre_distance(masks[0], only_rim, (0, 0), INTR, cone.axis, cone.sin_half_angle)
    assert source == "mask" and used > 0 and d == pytest.approx(0.7, abs=5e-3)
    assert centre_distance(masks[0], np.zeros_like(depth), (0, 0), INTR, cone.axis, cone.sin_half_angle) == (
        None, 0, "none")


# ---------------------------------------------------------------------------- the prior and the record
def test_a_size_outside_the_prior_falls_back_to_the_circle_and_says_so():
    depth, masks = cast([SPHERE_CENTRE])
    apple = run("silhouette", depth, masks, radius_range_m=(0.005, 0.02))  # a 70 mm fruit, prior 10-40 mm
    assert apple.size_estimator == "circle" and apple.size_source == "circle"
    assert "silhouette" in apple.size_note and "prior" in apple.size_note and "70 mm" in apple.size_note
    record = json.loads(json.dumps(apple.to_dict()))
    assert record["size_estimator"] == "circle" and record["size_note"] == apple.size_note
    # the sphere fits keep the first records' size_source name
    assert run("cone", depth, masks).size_source == "sphere_fit"
    assert run("silhouette", depth, masks).to_dict()["axes_m"] == pytest.approx([0.070, 0.070], abs=5e-4)


def test_default_estimators_and_the_older_switches():
    from pomona.localize import size_estimator_of

    assert size_estimator_of(LocalizeConfig()) == "silhouette"
    assert size_estimator_of(LocalizeConfig(method="paper")) == "circle"
    assert size_estimator_of(LocalizeConfig(sphere_fit=True, sphere_model="free")) == "free"
    assert size_estimator_of(LocalizeConfig(sphere_fit=True, size_estimator="naive")) == "naive"
    assert set(SIZE_ESTIMATORS) >= {"silhouette", "circle", "cone", "free", "naive"}
    lo, hi = LocalizeConfig().radius_range_m
    assert 2 * lo <= 0.040 and 2 * hi >= 0.120  # the prior takes small apples and the 120 mm sphere
    with pytest.raises(ConfigError, match="size estimator"):
        LocalizeConfig(size_estimator="tape-measure")
    with pytest.raises(ConfigError, match="depth_bias_m"):
        LocalizeConfig(depth_bias_m=0.5)


def test_depth_bias_is_taken_off_every_reading():
    depth, masks = cast([SPHERE_CENTRE])
    biased = np.where(depth > 0, depth + np.float32(0.006), 0).astype(np.float32)  # reads 6 mm deep
    plain, corrected = run("silhouette", biased, masks), run("silhouette", biased, masks, depth_bias_m=0.006)
    assert plain.fruit_centre[2] - 0.7 == pytest.approx(0.006, abs=1e-3)
    assert corrected.fruit_centre[2] == pytest.approx(0.7, abs=0.5e-3)
    # the size barely depends on it: 2 R b / d = 0.6 mm
    assert abs(plain.diameter_m - corrected.diameter_m) < 1e-3


# ---------------------------------------------------------------------------- real reference spheres
def test_real_reference_spheres_and_calipered_apples(shared_data):
    """On the real Azure Kinect frame at the factory focal length the silhouette estimator sizes the
    60 mm sphere within 1.5 mm, and every calipered object within 20 % (see the sizing experiment)."""
    from pomona.experiments.sizing import load_calipered

    scene = load_calipered(shared_data)
    apples = localize(scene.masks, scene.frame, config=LocalizeConfig())
    by_tag = dict(zip(scene.tags, apples))
    assert by_tag["BALL_060"].diameter_m == pytest.approx(0.060, abs=1.5e-3)
    for tag, apple in by_tag.items():
        assert apple.size_estimator == "silhouette" and apple.reason != "merged"
        assert apple.diameter_m == pytest.approx(scene.caliper_m[tag], rel=0.2)


def test_closed_form_3x3_solves_match_lapack_and_refuse_singular_systems():
    from pomona.ops.sizing import _solve3s

    rng = np.random.default_rng(3)
    a = rng.normal(size=(50, 6, 3))
    m = np.einsum("nki,nkj->nij", a, a)  # symmetric, as the normal equations of the circle fits
    v = rng.normal(size=(50, 3))
    singular = np.outer([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    m = np.concatenate([m, singular[None], np.full((1, 3, 3), np.nan)])
    v = np.concatenate([v, np.ones((2, 3))])
    upper = [m[:, 0, 0], m[:, 0, 1], m[:, 0, 2], m[:, 1, 1], m[:, 1, 2], m[:, 2, 2]]
    solution, ok = _solve3s(*upper, v[:, 0], v[:, 1], v[:, 2])
    assert ok.tolist() == [True] * 50 + [False, False]
    np.testing.assert_allclose(solution[:50], np.linalg.solve(m[:50], v[:50, :, None])[..., 0], rtol=1e-9, atol=1e-12)


def _silhouette_fields(cone):
    return None if cone is None else (cone.axis, cone.tan_radius, cone.tan_axes, cone.orientation_deg, cone.coverage,
                                      cone.num_points, cone.rms_px)


def test_the_silhouettes_of_a_frame_fitted_together_equal_one_fit_each():
    """Fitting a frame's outlines in one batch must not mix them up: fruit that converge in different
    rounds, a half-hidden one, one cut by the border, an ellipsoid, edge noise, and masks too small
    for a fit (None, in their place) give each the cone it gets alone."""
    objects = [SPHERE_CENTRE, SPHERE_CORNER, ELLIPSOID, ELLIPSOID_CORNER, ((-0.37, 0.0, 0.7), (0.035,) * 3, None),
               ((0.2, -0.15, 0.9), (0.03,) * 3, None)]
    depth, masks = cast(objects, occluders=[(200, 120, 236, 175, 0.5)])
    _, noisy = degrade(depth, masks, seed=5)
    tiny = np.zeros_like(masks[0])
    tiny[10:12, 10:12] = True
    masks = list(masks) + [noisy[0], tiny, np.zeros_like(tiny)]
    windows, offsets = [], []
    for mask in masks:  # each in its own window of the frame, as localize passes them
        vs, us = np.nonzero(mask) if mask.any() else (np.array([0]), np.array([0]))
        y0, x0 = max(vs.min() - 3, 0), max(us.min() - 3, 0)
        windows.append(mask[y0: vs.max() + 4, x0: us.max() + 4])
        offsets.append((x0, y0))
    together = fit_silhouettes(windows, INTR, offsets, (640, 480))
    alone = [fit_silhouette(w, INTR, o, (640, 480)) for w, o in zip(windows, offsets)]
    assert [c is None for c in together] == [c is None for c in alone] == [False] * 7 + [True, True]
    for a, b in zip(together, alone):
        if a is None:
            continue
        for x, y in zip(_silhouette_fields(a), _silhouette_fields(b)):
            if x is None or y is None:
                assert x is None and y is None
            else:
                np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12)
    # and the half-hidden, cut and noisy fruit converged in other rounds than the whole ones
    assert len({c.num_points for c in together if c is not None}) > 3


def test_localize_sizes_a_frame_in_one_batch_with_the_results_of_one_call_per_apple(monkeypatch):
    from pomona import sizing

    objects = [SPHERE_CENTRE, SPHERE_CORNER, ELLIPSOID, ((0.2, -0.15, 0.9), (0.03,) * 3, None)]
    depth, masks = degrade(*cast(objects), seed=6)
    batched = localize(masks, frame_of(depth))
    calls = []
    single = sizing.SIZE_ESTIMATORS["silhouette"]
    monkeypatch.delitem(sizing.BATCH_ESTIMATORS, "silhouette")  # every apple on its own
    monkeypatch.setitem(sizing.SIZE_ESTIMATORS, "silhouette", lambda ctx: calls.append(ctx) or single(ctx))
    alone = localize(masks, frame_of(depth))
    assert len(calls) == len(objects)
    assert [a.size_estimator for a in batched] == ["silhouette"] * len(objects)
    for a, b in zip(batched, alone):
        assert a.size_estimator == b.size_estimator and a.reason == b.reason
        np.testing.assert_allclose(a.fruit_centre, b.fruit_centre, rtol=1e-9, atol=1e-12)
        assert a.diameter_m == pytest.approx(b.diameter_m, rel=1e-9)


def test_an_estimator_registered_again_replaces_its_batch_form(monkeypatch):
    from pomona import sizing

    monkeypatch.setitem(sizing.SIZE_ESTIMATORS, "silhouette", sizing.SIZE_ESTIMATORS["silhouette"])
    monkeypatch.setitem(sizing.BATCH_ESTIMATORS, "silhouette", sizing.BATCH_ESTIMATORS["silhouette"])
    depth, masks = cast([SPHERE_CENTRE])
    sizing.register_size_estimator("silhouette")(lambda ctx: sizing.SizeEstimate(np.array([0.0, 0.0, 0.7]), 0.05))
    assert "silhouette" not in sizing.BATCH_ESTIMATORS
    assert run("silhouette", depth, masks).diameter_m == pytest.approx(0.05)
