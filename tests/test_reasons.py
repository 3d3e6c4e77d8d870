"""Reason codes on constructed cases: merged (and split), cut_by_border, occluded, low_score,
no_valid_depth, out_of_range, and the working-range warning; pomona.ops.merge on its own."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pomona.localize import LocalizeConfig, localize, summary_warnings, working_range_warning
from pomona.ops.merge import part_circle_iou, split_by_depth, split_by_shape

sys.path.insert(0, str(Path(__file__).parent))
from test_sizing import INTR, cast, degrade, frame_of  # noqa: E402

BALL = (0.035,) * 3


def union(masks):
    return masks.any(axis=0)[None]


def centre_at(u, v, z):
    return tuple(INTR.deproject(u, v, z))


# ---------------------------------------------------------------------------- merged and split
def test_two_touching_discs_are_merged_and_split_in_two():
    z = 0.8
    r_px = 600 * 0.035 / np.sqrt(z * z - 0.035**2)
    left, right = centre_at(320 - r_px, 240, z), centre_at(320 + r_px + 1, 240, z)  # touching in the image
    depth, masks = cast([(left, BALL, None), (right, BALL, None)])
    apples = localize(union(masks), frame_of(depth))
    parent, *parts = apples
    assert parent.reason == "merged" and not parent.pickable and parent.split_from is None
    assert len(parts) == 2 and [p.split_from for p in parts] == [0, 0] and [p.index for p in parts] == [1, 2]
    truth = sorted([left, right], key=lambda c: c[0])
    for part, centre in zip(sorted(parts, key=lambda a: a.centre_px[0]), truth):
        assert part.pickable and part.reason is None
        assert part.diameter_m == pytest.approx(0.070, abs=2e-3)
        assert np.linalg.norm(np.subtract(part.fruit_centre, centre)) < 3e-3
    assert sorted(a.order for a in parts) == [0, 1] and parent.order is None
    record = json.loads(json.dumps([a.to_dict() for a in apples]))
    assert [r["split_from"] for r in record] == [None, 0, 0]


def test_three_in_a_row_split_in_three():
    z = 0.9
    r_px = 600 * 0.035 / z
    centres = [centre_at(320 + k * (2 * r_px + 1), 240, z) for k in (-1, 0, 1)]
    depth, masks = cast([(c, BALL, None) for c in centres])
    parent, *parts = localize(union(masks), frame_of(depth))
    assert parent.reason == "merged" and len(parts) == 3 and all(p.pickable for p in parts)


def test_one_fruit_in_front_of_another_is_merged_by_depth():
    # the same image position and size band, 12 cm apart in depth: one mask over both
    front = centre_at(300, 240, 0.7)
    back = centre_at(345, 250, 0.85)
    depth, masks = cast([(front, BALL, None), (back, BALL, None)])
    parent, *parts = localize(union(masks), frame_of(depth), config=LocalizeConfig(merge_iou=0.0))
    assert parent.reason == "merged" and len(parts) == 2
    near, far = sorted(parts, key=lambda a: a.depth_m)
    assert near.depth_m == pytest.approx(0.7 - 0.035, abs=5e-3) and far.depth_m > 0.8
    assert near.pickable


def test_single_round_and_elongated_fruit_are_not_merged():
    ellipsoid = ((0.0, 0.0, 0.8), (0.045, 0.030, 0.035), None)  # 1.5 : 1 in the image
    for scene in ([(centre_at(320, 240, 0.8), BALL, None)], [ellipsoid]):
        depth, masks = cast(scene)
        (apple,) = localize(masks, frame_of(depth))
        assert apple.reason is None and apple.split_from is None
        noisy_depth, noisy_masks = degrade(depth, masks, seed=5)
        (apple,) = localize(noisy_masks, frame_of(noisy_depth))
        assert apple.reason != "merged"


def test_a_registration_offset_crescent_is_not_a_depth_merge():
    """Real time-of-flight masks read the background along one side (colour/depth offset of a
    few pixels): a crescent of far depth is not a second fruit."""
    depth, masks = cast([(centre_at(320, 240, 0.8), BALL, None)], background=1.0)
    shifted = np.zeros_like(depth)
    shifted[:, 6:] = depth[:, :-6]  # depth registered 6 px to the right of the colour mask
    (apple,) = localize(masks, frame_of(shifted))
    assert apple.reason != "merged"
    assert split_by_depth(masks[0], shifted) is None


def test_split_functions_on_their_own():
    canvas = np.zeros((80, 140), np.uint8)
    cv2.circle(canvas, (40, 40), 25, 1, -1)
    cv2.circle(canvas, (92, 40), 25, 1, -1)
    parts = split_by_shape(canvas > 0)
    assert parts is not None and len(parts) == 2
    assert all(part_circle_iou(p) > 0.85 for p in parts)
    assert np.logical_or(*parts).sum() == (canvas > 0).sum() and not np.logical_and(*parts).any()
    one = np.zeros((80, 80), bool)
    cv2.circle(one.view(np.uint8), (40, 40), 30, 1, -1)
    assert split_by_shape(one) is None and split_by_shape(np.zeros((5, 5), bool)) is None
    flat = np.full(one.shape, 0.9, np.float32)
    assert split_by_depth(one, flat) is None  # one layer
    two = flat.copy()
    two[:, 40:] = 1.1
    halves = split_by_depth(one, two, min_part_iou=0.3)  # two half discs, 20 cm apart
    assert halves is not None and len(halves) == 2


# ---------------------------------------------------------------------------- the other reasons
def test_a_disc_at_the_border_is_cut_by_border():
    depth, masks = cast([(centre_at(8, 240, 0.8), BALL, None)])
    assert masks[0][:, 0].any()
    (robust,) = localize(masks, frame_of(depth))
    assert robust.reason == "cut_by_border" and not robust.pickable
    (paper,) = localize(masks, frame_of(depth), config=LocalizeConfig(method="paper"))
    assert paper.reason != "cut_by_border"  # the paper's method has no border rule
    everything = np.ones((1, 480, 640), bool)  # spans the frame: cut on every side, for both methods
    for method in ("paper", "robust"):
        (apple,) = localize(everything, frame_of(depth), config=LocalizeConfig(method=method))
        assert apple.reason == "cut_by_border"


def test_partial_silhouette_is_occluded_and_low_score_and_missing_depth():
    leaf = (312, 0, 640, 480, 0.6)  # hides more than half of the fruit
    depth, masks = cast([(centre_at(320, 240, 0.8), BALL, None)], occluders=[leaf])
    (hidden,) = localize(masks, frame_of(depth))
    assert hidden.reason == "occluded"
    depth, masks = cast([(centre_at(320, 240, 0.8), BALL, None)])
    (low,) = localize(masks, frame_of(depth), scores=[0.3], config=LocalizeConfig(min_score=0.5))
    (fine,) = localize(masks, frame_of(depth), scores=[0.7], config=LocalizeConfig(min_score=0.5))
    assert low.reason == "low_score" and fine.pickable
    (blind,) = localize(masks, frame_of(np.zeros_like(depth)))
    assert blind.reason == "no_valid_depth"


def test_working_range_and_its_warning():
    scene = [(centre_at(200, 240, 1.5), BALL, None), (centre_at(440, 240, 1.7), BALL, None)]
    depth, masks = cast(scene, background=3.0)
    assert all(a.pickable for a in localize(masks, frame_of(depth)))  # default: no working range
    paper_range = LocalizeConfig(max_depth_m=1.2)  # the detection paper's background threshold as a range
    apples = localize(masks, frame_of(depth), config=paper_range)
    assert [a.reason for a in apples] == ["out_of_range", "out_of_range"]
    message = working_range_warning(apples, paper_range)
    assert message and "2 of 2" in message and "0-1.2 m" in message and "--working-range" in message
    assert working_range_warning([a.to_dict() for a in apples], paper_range) == message
    assert summary_warnings(apples, paper_range) == [message]
    near_range = LocalizeConfig(min_depth_m=1.6, max_depth_m=2.0)
    near, far = localize(masks, frame_of(depth), config=near_range)
    assert near.reason == "out_of_range" and far.pickable
    assert working_range_warning([near, far], near_range) is None  # one of two is not "most"
    assert working_range_warning(apples, LocalizeConfig()) is None


def test_split_parts_in_the_picking_record_and_the_coco_results(tmp_path):
    from pomona.ops.masks import rle_to_mask
    from pomona.pipeline.record import FrameMasks, InputFrame, make_record
    from pomona.pipeline.sinks import CocoResultsSink

    z = 0.8
    r_px = 600 * 0.035 / np.sqrt(z * z - 0.035**2)
    depth, masks = cast([(centre_at(320 - r_px, 240, z), BALL, None), (centre_at(320 + r_px + 1, 240, z), BALL, None)])
    merged = union(masks)
    record = make_record(InputFrame(frame_of(depth), "cast"), FrameMasks(merged, scores=np.array([0.9])),
                         LocalizeConfig())
    entries = record.data["apples"]
    assert [e["split_from"] for e in entries] == [None, 0, 0] and record.data["num_apples"] == 3
    for entry in entries[1:]:
        part = rle_to_mask(entry["mask"])
        assert part.shape == (480, 640) and part.any() and not (part & ~merged[0]).any()
        x1, y1, x2, y2 = entry["box"]
        vs, us = np.nonzero(part)
        assert (x1, y1, x2, y2) == (us.min(), vs.min(), us.max() + 1, vs.max() + 1)
        assert entry["category_id"] == 1
    parts = [rle_to_mask(e["mask"]) for e in entries[1:]]
    assert not (parts[0] & parts[1]).any() and (parts[0] | parts[1]).sum() == merged.sum()
    sink = CocoResultsSink(tmp_path / "coco.json")
    sink.write(record)
    sink.close()
    assert len(json.loads((tmp_path / "coco.json").read_text())) == 1  # the model's mask, not its parts


def test_predict_cli_working_range_prior_and_their_messages(tmp_path, capsys):
    from pomona.cli import main

    scene = [(centre_at(200, 240, 1.5), BALL, None), (centre_at(440, 240, 1.7), BALL, None)]
    depth, masks = cast(scene, background=3.0)
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "a_color.png"), np.zeros((480, 640, 3), np.uint8))
    cv2.imwrite(str(folder / "a_depth.png"), np.round(depth * 1000).astype(np.uint16))
    INTR.save(folder / "intrinsics.json")
    labels = np.zeros((480, 640), np.uint8)
    for k, m in enumerate(masks):
        labels[m] = k + 1
    cv2.imwrite(str(tmp_path / "labels.png"), labels)
    base = ["predict", "--masks", str(tmp_path / "labels.png"), str(folder), "--no-overlay", "--json"]

    def run(*extra):
        assert main([*base, "--out", str(tmp_path / f"out{len(extra)}"), *extra]) == 0
        summary = json.loads(capsys.readouterr().out)
        return summary, json.loads(Path(summary["frames"][0]["json"]).read_text())

    summary, record = run()  # default: no working range
    assert [a["reason"] for a in record["apples"]] == [None, None] and not summary["warnings"]
    assert record["localization"]["max_depth_m"] is None and record["apples"][0]["size_estimator"] == "silhouette"
    summary, record = run("--working-range", "1.2")
    assert [a["reason"] for a in record["apples"]] == ["out_of_range"] * 2
    assert any("outside the working range" in w for w in summary["warnings"])
    summary, record = run("--working-range", "1.6,2.0", "--fruit-diameter-range", "10,40")
    assert [a["reason"] for a in record["apples"]] == ["out_of_range", None]
    far = record["apples"][1]  # 70 mm against a 10-40 mm prior: the circle model's size, and the apple says so
    assert far["size_estimator"] == "circle" and "prior" in far["size_note"]
    assert far["diameter_m"] == pytest.approx(0.070, abs=6e-3)
    for bad, message in ((["--working-range", "near"], "--working-range"),
                         (["--fruit-diameter-range", "200,30"], "MIN < MAX"),
                         (["--working-range", "1", "--max-depth", "2"], "once")):
        assert main([*base, "--out", str(tmp_path / "bad"), *bad]) == 2
        assert message in capsys.readouterr().err
