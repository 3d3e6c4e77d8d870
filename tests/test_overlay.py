"""The picking overlay (pomona.visualize.overlay): styles, labels, outlines, truth, parts, records."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from pomona.data.frame import RGBDFrame
from pomona.localize import REASONS, LocalizeConfig, localize
from pomona.visualize.overlay import (
    OKABE_ITO,
    STYLES,
    TRUTH_STYLE,
    draw_overlay,
    legend_states,
    place_labels,
    write_overlay,
)

sys.path.insert(0, str(Path(__file__).parent))
from test_sizing import INTR, cast  # noqa: E402

BALL = (0.035,) * 3


def black_frame(depth):
    return RGBDFrame(np.zeros((480, 640, 3), np.uint8), depth, INTR, frame_id="black")


def centre_at(u, v, z):
    return tuple(INTR.deproject(u, v, z))


def test_every_state_has_its_own_colour_blind_safe_style():
    assert set(STYLES) == {None, *REASONS}
    looks = {(s.rgb, s.dash, s.marker) for s in STYLES.values()}
    assert len(looks) == len(STYLES)  # no two states drawn alike
    assert {s.rgb for s in STYLES.values()} <= set(OKABE_ITO.values())
    # colour is never the only cue: states sharing a colour differ in line pattern or marker
    by_colour = {}
    for state, style in STYLES.items():
        by_colour.setdefault(style.rgb, []).append((style.dash, style.marker))
    assert all(len(set(v)) == len(v) for v in by_colour.values())


def test_labels_never_overlap_and_stay_in_the_image():
    rng = np.random.default_rng(0)
    anchors = [(float(u), float(v), float(r)) for u, v, r in
               zip(rng.normal(320, 40, 40), rng.normal(240, 30, 40), rng.uniform(5, 20, 40))]
    sizes = [(22, 16)] * len(anchors)
    rects = place_labels(anchors, sizes, (640, 480))
    assert len(rects) == len(anchors)
    for i, a in enumerate(rects):
        assert 0 <= a[0] and a[2] <= 640 and 0 <= a[1] and a[3] <= 480
        for b in rects[i + 1 :]:
            assert min(a[2], b[2]) <= max(a[0], b[0]) or min(a[3], b[3]) <= max(a[1], b[1])
    # alone, a tag sits right next to its apple (above it)
    (rect,) = place_labels([(320.0, 240.0, 30.0)], [(20, 14)], (640, 480))
    assert rect[3] <= 240 - 30 and rect[1] >= 240 - 30 - 4 - 14 - 1


def test_enclosing_circle_is_drawn_only_where_it_is_the_estimator():
    depth, masks = cast([(centre_at(320, 240, 0.8), BALL, None)])
    mask = masks[0].copy()
    mask[140:240, 319:321] = True  # a thin stem to the top: the enclosing circle grows, the fruit does not
    depth[140:240, 319:321] = 0.8
    frame = black_frame(depth)
    stem = mask[None]
    (sized,) = localize(stem, frame)
    (circled,) = localize(stem, frame, config=LocalizeConfig(size_estimator="circle"))
    assert sized.size_estimator == "silhouette" and circled.size_estimator == "circle"
    u, v, r = *circled.centre_px, circled.radius_px
    assert r > 45  # the circle reaches up the stem; the fruit is ~26 px in radius
    fruit_u, fruit_v = INTR.project(np.array(centre_at(320, 240, 0.8)))
    angles = np.deg2rad(np.arange(0, 360, 3))
    ring = [(int(round(u + r * np.cos(a))), int(round(v - r * np.sin(a)))) for a in angles]
    # the points of the big circle well away from the fruit (~26 px), its stem and the top-left legend
    ring = [(x, y) for x, y in ring if np.hypot(x - fruit_u, y - fruit_v) > 40 and abs(x - 320) > 8 and y > 120]
    assert len(ring) > 30
    plain_sized = draw_overlay(frame, [sized], panel=False)
    plain_circled = draw_overlay(frame, [circled], panel=False)
    drawn = lambda img: sum(int(img[y, x].max() > 60) for x, y in ring)  # noqa: E731
    assert drawn(plain_sized) == 0
    assert drawn(plain_circled) > len(ring) // 3  # dashes or solid, much of the ring is drawn


def test_apples_without_a_size_are_outlined_by_their_mask():
    depth, masks = cast([(centre_at(320, 240, 0.8), BALL, None)])
    frame = black_frame(np.zeros_like(depth))  # no depth: no_valid_depth, no size
    (apple,) = localize(masks, frame)
    assert apple.reason == "no_valid_depth" and apple.diameter_m is None
    image = draw_overlay(frame, [apple], masks=masks, panel=False)
    contour = cv2.findContours(masks[0].astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0][0][:, 0]
    colour = np.array(STYLES["no_valid_depth"].rgb)
    hits = sum(int(np.abs(image[y, x].astype(int) - colour).max() < 50) for x, y in contour)
    assert hits > len(contour) // 5  # a dotted line: part of the contour carries the style's colour


def test_ground_truth_is_drawn_beside_the_predictions():
    depth, masks = cast([(centre_at(200, 240, 0.8), BALL, None), (centre_at(450, 240, 0.8), BALL, None)])
    frame = black_frame(depth)
    apples = localize(masks[:1], frame)
    truth = masks[1:]  # an apple the prediction missed
    contour = cv2.findContours(truth[0].astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)[0][0][:, 0]
    without = draw_overlay(frame, apples, panel=False)
    with_truth = draw_overlay(frame, apples, truth=truth, panel=False)
    white = lambda img: sum(int(img[y, x].min() > 200) for x, y in contour)  # noqa: E731
    assert white(without) == 0 and white(with_truth) > len(contour) // 4
    assert TRUTH_STYLE.dash is not None


def test_parts_of_a_merged_mask_are_drawn_from_their_own_masks(tmp_path):
    z = 0.8
    r_px = 600 * 0.035 / np.sqrt(z * z - 0.035**2)
    scene = [(centre_at(320 - r_px, 240, z), BALL, None), (centre_at(320 + r_px + 1, 240, z), BALL, None)]
    depth, masks = cast(scene)
    merged = masks.any(axis=0)[None]
    frame = black_frame(depth)
    apples = localize(merged, frame)
    assert [a.reason for a in apples] == ["merged", None, None]
    image = draw_overlay(frame, apples, masks=merged, panel=False)  # parts index past the masks: no IndexError
    blue = np.array(STYLES[None].rgb) * 0.35  # the tint of a pickable part on black
    for part in apples[1:]:
        u, v = (int(round(c)) for c in part.centre_px)
        assert np.abs(image[v + 8, u + 8].astype(float) - blue).max() < 25
    write_overlay(frame, apples, tmp_path / "merged.png", masks=merged)
    assert cv2.imread(str(tmp_path / "merged.png")).shape[0] == 480


def test_records_draw_like_apples_and_the_frame_keeps_its_pixels():
    rng = np.random.default_rng(1)
    depth, masks = cast([(centre_at(200, 200, 0.8), BALL, None), (centre_at(460, 300, 0.9), BALL, None)])
    rgb = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    frame = RGBDFrame(rgb, depth, INTR)
    apples = localize(masks, frame, config=LocalizeConfig(max_depth_m=0.85))
    assert apples[0].pickable and apples[1].reason == "out_of_range"
    from_apples = draw_overlay(frame, apples, masks=masks)
    from_records = draw_overlay(frame, [a.to_dict() for a in apples], masks=masks)
    np.testing.assert_array_equal(from_apples, from_records)
    assert from_apples.shape[0] == 480 and from_apples.shape[1] > 640  # native resolution + panel
    np.testing.assert_array_equal(from_apples[440:, :100], rgb[440:, :100])  # far from every drawing
    plain = draw_overlay(frame, apples, masks=masks, panel=False)
    assert plain.shape == rgb.shape
    assert legend_states(apples) == [None, "out_of_range"]
    assert legend_states([]) == [None]


def test_an_empty_frame_and_tiny_images_draw():
    depth, _ = cast([(centre_at(320, 240, 0.8), BALL, None)])
    frame = black_frame(depth)
    assert draw_overlay(frame, []).shape[0] == 480
    tiny = RGBDFrame(np.zeros((3, 3, 3), np.uint8), None, None)
    assert draw_overlay(tiny, []).shape == (3, 3, 3)
