"""The synthetic orchard: geometry truth checked against independent computations, determinism, files."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pomona.camera import Intrinsics
from pomona.data.synthetic import (
    CAMERA_PRESETS,
    SensorModel,
    SyntheticDataset,
    generate_scene,
    paper_pickable,
    resolve_camera,
    write_synthetic,
)
from pomona.errors import CameraError, ConfigError
from pomona.ops.masks import masks_to_boxes, rle_to_mask

# pycocotools' annToMask trips numpy 2's copy-keyword deprecation; not ours to fix.
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

SIZE = (320, 240)
NUM = 8


@pytest.fixture(scope="module")
def ideal_set():
    return [generate_scene(i, seed=0, size=SIZE, sensor=SensorModel.ideal()) for i in range(NUM)]


@pytest.fixture(scope="module")
def noisy_set():
    return [generate_scene(i, seed=0, size=SIZE) for i in range(NUM)]


def _ray_ellipsoid_z(intrinsics: Intrinsics, us, vs, centre, semi_axes, axes):
    """Independent float64 ray-ellipsoid intersection: z of the first hit for pixel centres (u, v)."""
    rays = np.stack([(us - intrinsics.cx) / intrinsics.fx, (vs - intrinsics.cy) / intrinsics.fy, np.ones(len(us))], 1)
    rot = np.asarray(axes, float)  # columns = local axes in the camera frame
    scale = np.asarray(semi_axes, float)
    d = (rays @ rot) / scale  # ray in the unit-sphere frame
    o = -(np.asarray(centre, float) @ rot) / scale
    a = (d * d).sum(1)
    b = 2 * (d * o).sum(1)
    c = (o * o).sum() - 1
    disc = b * b - 4 * a * c
    return (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), disc


def _all_instances(samples):
    for sample in samples:
        for k, attrs in enumerate(sample.instances.attributes):
            yield sample, k, attrs


# ------------------------------------------------------------------------------------------- geometry truth
def test_centre_of_unoccluded_apple_projects_inside_its_mask(ideal_set):
    checked = 0
    for sample, k, attrs in _all_instances(ideal_set):
        if attrs["visible_fraction"] < 1.0 or attrs["truncated"]:
            continue
        u, v = sample.intrinsics.project(np.asarray(attrs["centre_m"]))
        assert sample.instances.masks[k][int(np.floor(v + 0.5)), int(np.floor(u + 0.5))], attrs["apple_index"]
        checked += 1
    assert checked >= 5


def test_depth_in_masks_equals_analytic_ray_ellipsoid_depth_without_noise(ideal_set):
    worst = 0.0
    for sample, k, attrs in _all_instances(ideal_set):
        vs, us = np.nonzero(sample.instances.masks[k])
        z, disc = _ray_ellipsoid_z(sample.intrinsics, us, vs, attrs["centre_m"], attrs["semi_axes_m"], attrs["axes"])
        assert (disc >= -1e-9).all()
        worst = max(worst, float(np.abs(sample.depth[vs, us] - z).max()))
    # Attributes are rounded to 1 um and depth is float32: agreement to well below a millimetre.
    assert worst < 2e-5


def test_depth_in_masks_within_sensor_noise(noisy_set):
    camera = resolve_camera("realsense-d435", SIZE)
    checked = 0
    for sample, k, attrs in _all_instances(noisy_set):
        vs, us = np.nonzero(sample.instances.masks[k] & (sample.depth > 0))
        if len(vs) == 0:
            continue
        z, _ = _ray_ellipsoid_z(sample.intrinsics, us, vs, attrs["centre_m"], attrs["semi_axes_m"], attrs["axes"])
        sigma = camera.noise_a + camera.noise_b * z * z
        error = sample.depth[vs, us] - z
        # Gaussian noise: nothing beyond 6 sigma (+ half a millimetre of quantisation), spread close to sigma.
        assert (np.abs(error) <= 6 * sigma + 0.0005).all()
        checked += len(vs)
    assert checked > 1000


def test_noise_grows_with_distance(noisy_set, ideal_set):
    near, far = [], []
    for noisy, ideal in zip(noisy_set, ideal_set):
        valid = (noisy.depth > 0) & np.isfinite(ideal.depth) & (ideal.depth > 0)
        err = (noisy.depth - ideal.depth)[valid]
        z = ideal.depth[valid]
        near.append(err[(z > 0.5) & (z < 1.0)])
        far.append(err[(z > 2.5) & (z < 3.5)])
    assert np.std(np.concatenate(far)) > 2 * np.std(np.concatenate(near))


def test_visible_fraction_is_visible_over_amodal_area(ideal_set):
    for sample, k, attrs in _all_instances(ideal_set):
        visible = sample.instances.masks[k]
        amodal = attrs["amodal_mask"]
        assert amodal.shape == visible.shape and amodal.dtype == bool
        assert not (visible & ~amodal).any(), "visible pixels must lie inside the amodal mask"
        assert attrs["visible_area"] == visible.sum() and attrs["amodal_area"] == amodal.sum()
        assert attrs["visible_fraction"] == pytest.approx(visible.sum() / amodal.sum(), abs=1e-6)


def test_hidden_amodal_pixels_are_covered_by_a_nearer_named_occluder(ideal_set):
    names = set()
    for sample, k, attrs in _all_instances(ideal_set):
        hidden = attrs["amodal_mask"] & ~sample.instances.masks[k]
        vs, us = np.nonzero(hidden)
        if len(vs) == 0:
            assert attrs["occluder_types"] == []
            continue
        z, _ = _ray_ellipsoid_z(sample.intrinsics, us, vs, attrs["centre_m"], attrs["semi_axes_m"], attrs["axes"])
        assert (sample.depth[vs, us] < z + 1e-5).all(), "something nearer must hide each hidden pixel"
        assert sum(attrs["occluder_pixels"].values()) == len(vs)
        names.update(attrs["occluder_types"])
    assert {"leaf", "fruit"} <= names and names <= {"leaf", "branch", "wire", "fruit"}


def test_picking_point_is_the_first_surface_point_on_the_centre_ray(ideal_set):
    visible_checked = 0
    for sample, k, attrs in _all_instances(ideal_set):
        point = np.asarray(attrs["picking_point_m"])
        centre = np.asarray(attrs["centre_m"])
        # On the ray through the centre, in front of the centre, on the surface.
        assert np.linalg.norm(np.cross(point, centre)) / np.linalg.norm(centre) < 1e-5
        assert point[2] < centre[2]
        local = (point - centre) @ np.asarray(attrs["axes"]) / np.asarray(attrs["semi_axes_m"])
        assert np.linalg.norm(local) == pytest.approx(1.0, abs=1e-3)
        u, v = (int(np.floor(x + 0.5)) for x in attrs["picking_point_px"])
        inside = 0 <= u < sample.width and 0 <= v < sample.height
        assert attrs["picking_point_visible"] == (inside and bool(sample.instances.masks[k][v, u]))
        if attrs["picking_point_visible"]:
            assert sample.depth[v, u] == pytest.approx(point[2], abs=0.003)
            visible_checked += 1
    assert visible_checked >= 5


def test_default_set_has_occluded_apples_and_flagged_next_row_apples(ideal_set):
    attrs = [a for s in ideal_set for a in s.instances.attributes]
    near = [a for a in attrs if not a["background_row"]]
    far = [a for a in attrs if a["background_row"]]
    assert any(a["visible_fraction"] < 0.5 for a in near)
    assert far and all(a["centre_m"][2] > 1.2 for a in far)
    assert near and all(a["centre_m"][2] < 1.2 for a in near)
    assert {a["variety"] for a in attrs} == {"red", "green", "bicolour", "blushed"}
    diameters = [a["diameter_mm"] for a in attrs]
    assert 55 <= min(diameters) and max(diameters) <= 100


def test_instances_boxes_labels_and_pickable_rule(ideal_set):
    for sample in ideal_set:
        inst = sample.instances
        assert inst.masks.shape == (len(inst), sample.height, sample.width)
        assert (inst.labels == 0).all()
        for k, attrs in enumerate(inst.attributes):
            vs, us = np.nonzero(inst.masks[k])
            assert tuple(inst.boxes[k]) == (us.min(), vs.min(), us.max() + 1, vs.max() + 1)
            assert attrs["pickable"] == paper_pickable(inst.masks[k])["pickable"]
            json.dumps({key: value for key, value in attrs.items() if key != "amodal_mask"})


# ------------------------------------------------------------------------------------------- pickability rule
def _disk(h, w, centre, radius):
    mask = np.zeros((h, w), np.uint8)
    cv2.circle(mask, centre, radius, 1, -1)
    return mask.astype(bool)


def test_paper_pickable_rule_cases():
    full = _disk(100, 100, (50, 50), 20)
    result = paper_pickable(full)
    assert result["pickable"] and result["iou"] > 0.9
    assert result["circle"][:2] == pytest.approx([50, 50], abs=0.6)
    # A crescent left by a leaf over most of the apple: the enclosing circle is far larger than the mask.
    crescent = full & ~_disk(100, 100, (58, 50), 20)
    assert paper_pickable(crescent)["iou"] < 0.5 and not paper_pickable(crescent)["pickable"]
    # A thin sliver (a fruit seen through a gap) has a tiny IoU with its circle.
    sliver = np.zeros((100, 100), bool)
    sliver[48:52, 20:80] = True
    assert paper_pickable(sliver)["iou"] == pytest.approx(240 / (np.pi * 30 ** 2), rel=0.1)
    # A ring: round, but the circle's centre falls in the hole (the centre must lie on the apple).
    ring = full & ~_disk(100, 100, (50, 50), 8)
    ring_result = paper_pickable(ring)
    assert ring_result["iou"] >= 0.5 and not ring_result["centre_on_mask"] and not ring_result["pickable"]
    assert paper_pickable(np.zeros((10, 10), bool)) == {"pickable": False, "circle": None, "iou": 0.0,
                                                       "centre_on_mask": False}
    # A crop with an offset gives the same answer and a shifted circle.
    crop = paper_pickable(full[20:90, 25:80], offset=(25, 20))
    assert crop["iou"] == pytest.approx(result["iou"]) and crop["circle"][:2] == pytest.approx(result["circle"][:2])


# ------------------------------------------------------------------------------------------- determinism
def test_dataset_renders_scene_i_identically_in_any_order():
    dataset = SyntheticDataset(5, seed=3, size=(160, 120))
    late = dataset[3]
    again = [dataset[i] for i in (0, 3)][1]
    direct = generate_scene(3, seed=3, size=(160, 120))
    for other in (again, direct):
        np.testing.assert_array_equal(late.image, other.image)
        np.testing.assert_array_equal(late.depth, other.depth)
        np.testing.assert_array_equal(late.instances.masks, other.instances.masks)
    assert not np.array_equal(dataset[2].image, late.image)
    assert not np.array_equal(SyntheticDataset(5, seed=4, size=(160, 120))[3].image, late.image)
    with pytest.raises(IndexError):
        dataset[5]


def test_scene_does_not_depend_on_image_size():
    small = generate_scene(1, seed=0, size=(160, 120), sensor=SensorModel.ideal())
    large = generate_scene(1, seed=0, size=(320, 240), sensor=SensorModel.ideal())
    assert small.meta["scene"] == large.meta["scene"]


def _files(folder: Path):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_files(tmp_path):
    first = write_synthetic(tmp_path / "a", 2, seed=5, size=(160, 120))
    write_synthetic(tmp_path / "b", 2, seed=5, size=(160, 120))
    write_synthetic(tmp_path / "c", 2, seed=6, size=(160, 120))
    a, b, c = _files(tmp_path / "a"), _files(tmp_path / "b"), _files(tmp_path / "c")
    assert set(a) == {"rgb/000000.png", "rgb/000001.png", "depth/000000.png", "depth/000001.png",
                      "intrinsics.json", "annotations.json", "synthetic.json"}
    assert a == b
    assert a["rgb/000000.png"] != c["rgb/000000.png"]
    assert first["images"] == 2


def test_written_files_round_trip_through_pycocotools(tmp_path):
    from pycocotools.coco import COCO

    summary = write_synthetic(tmp_path, 2, seed=1, camera="azure-kinect", size=(192, 108), preview=True)
    coco = COCO(str(tmp_path / "annotations.json"))
    assert len(coco.getImgIds()) == 2 and summary["apples"] == len(coco.getAnnIds())
    intrinsics = Intrinsics.load(tmp_path / "intrinsics.json")
    assert intrinsics.size == (192, 108)
    for image_id in coco.getImgIds():
        entry = coco.loadImgs(image_id)[0]
        sample = generate_scene(image_id - 1, seed=1, camera="azure-kinect", size=(192, 108))
        colour = cv2.cvtColor(cv2.imread(str(tmp_path / entry["file_name"])), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(colour, sample.image)
        depth_png = cv2.imread(str(tmp_path / entry["depth_file"]), cv2.IMREAD_UNCHANGED)
        assert depth_png.dtype == np.uint16
        np.testing.assert_array_equal(depth_png, np.round(sample.depth * 1000).astype(np.uint16))
        anns = coco.loadAnns(coco.getAnnIds(imgIds=image_id))
        assert len(anns) == len(sample.instances)
        for ann, mask, attrs in zip(anns, sample.instances.masks, sample.instances.attributes):
            np.testing.assert_array_equal(coco.annToMask(ann).astype(bool), mask)
            np.testing.assert_array_equal(rle_to_mask(ann["amodal_mask"]), attrs["amodal_mask"])
            assert ann["centre_m"] == attrs["centre_m"] and ann["background_row"] == attrs["background_row"]
    assert cv2.imread(str(tmp_path / "preview.png")) is not None


# ------------------------------------------------------------------------------------------- cameras, sensor
def test_camera_presets_sizes_and_errors(tmp_path):
    assert set(CAMERA_PRESETS) == {"realsense-d435", "realsense-l515", "kinect-v2", "azure-kinect"}
    assert resolve_camera("kinect-v2").intrinsics.size == (1920, 1080)
    scaled = resolve_camera("realsense-l515", "640x360").intrinsics
    assert scaled.size == (640, 360) and scaled.fx == pytest.approx(906.5 / 2)
    path = tmp_path / "cam.json"
    Intrinsics(200, 100, 150.0, 150.0, 99.5, 49.5).save(path)
    assert resolve_camera(path).intrinsics.fx == 150.0
    with pytest.raises(CameraError, match="unknown camera"):
        resolve_camera("webcam")
    with pytest.raises(CameraError, match="not found"):
        resolve_camera(tmp_path / "missing.json")
    with pytest.raises(ConfigError, match="640x480"):
        resolve_camera("kinect-v2", "big")


def test_sensor_effects_sky_borders_and_misregistration():
    ideal = generate_scene(0, seed=2, camera="kinect-v2", size=(192, 108), sensor=SensorModel.ideal())
    kinect = generate_scene(0, seed=2, camera="kinect-v2", size=(192, 108))
    assert np.isfinite(ideal.depth).all() and (ideal.depth >= 0).all()  # sky reads 0, never inf
    cols = int(round(0.1 * 192))
    assert (kinect.depth[:, :cols] == 0).all() and (kinect.depth[:, -cols:] == 0).all()
    assert (kinect.depth[:, cols:-cols] > 0).mean() > 0.3
    assert (kinect.depth[kinect.depth > 0] <= 4.5 + 0.05).all()  # the Kinect V2 reads nothing beyond 4.5 m
    shifted_model = dataclasses.replace(SensorModel.ideal(), misregistration_px=2)
    shifted = generate_scene(0, seed=2, camera="kinect-v2", size=(192, 108), sensor=shifted_model)
    matches = [(dx, dy) for dx in range(-2, 3) for dy in range(-2, 3)
               if np.array_equal(np.roll(ideal.depth, (dy, dx), (0, 1))[2:-2, 2:-2], shifted.depth[2:-2, 2:-2])]
    assert len(matches) == 1
    np.testing.assert_array_equal(shifted.image, ideal.image)  # only depth moves


def test_bad_knobs_raise_config_errors():
    with pytest.raises(ConfigError, match="overlap_rate"):
        generate_scene(0, overlap_rate=2.0, size=(64, 48))
    with pytest.raises(ConfigError, match="unknown synthetic scene knob"):
        generate_scene(0, apple_colour="blue", size=(64, 48))
    with pytest.raises(ConfigError, match="unknown synthetic preset"):
        generate_scene(0, preset="impossible", size=(64, 48))
    with pytest.raises(ConfigError, match=">= 0"):
        generate_scene(-1, size=(64, 48))


def test_cli_writes_a_set_and_reports_errors(tmp_path, capsys):
    from pomona.cli import main

    out = tmp_path / "set"
    assert main(["synth", "--out", str(out), "--num", "1", "--size", "160x120", "--preset", "hard-occlusion",
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["images"] == 1 and (out / "rgb" / "000000.png").is_file()
    assert main(["synth", "--out", str(out), "--num", "1", "--camera", "nonsense"]) == 2
    assert "unknown camera" in capsys.readouterr().err


def test_culling_and_leaf_spans_change_no_pixel():
    from pomona.data.synthetic import SyntheticOrchard
    from pomona.data.synthetic.render import cast_scene
    from pomona.data.synthetic.shading import hedge_visible

    orchard = SyntheticOrchard(size=(320, 240))
    for index in (0, 1):
        scene = orchard.scene(index, seed=0)
        culled = cast_scene(scene, orchard.intrinsics, orchard.rays, hedge_visible(scene, orchard.rays))
        full = cast_scene(scene, orchard.intrinsics, orchard.rays, hedge_visible(scene, orchard.rays),
                          cull_hidden=False, leaf_spans=False)
        np.testing.assert_array_equal(culled.depth, full.depth)
        np.testing.assert_array_equal(culled.object_id, full.object_id)


def test_distorted_camera_depth_follows_the_deprojected_rays():
    camera = Intrinsics(240, 180, 200.0, 200.0, 119.5, 89.5, model="brown_conrady", coeffs=(-0.08, 0.01, 0, 0, 0))
    sample = generate_scene(0, seed=4, camera=camera, sensor=SensorModel.ideal())
    assert len(sample.instances) > 0
    for k, attrs in enumerate(sample.instances.attributes):
        vs, us = np.nonzero(sample.instances.masks[k])
        rays = camera.deproject(us, vs, 1.0)
        centre, rot, scale = (np.asarray(attrs[key], float) for key in ("centre_m", "axes", "semi_axes_m"))
        d, o = (rays @ rot) / scale, -(centre @ rot) / scale
        a, b, c = (d * d).sum(1), 2 * (d * o).sum(1), (o * o).sum() - 1
        z = (-b - np.sqrt(np.maximum(b * b - 4 * a * c, 0))) / (2 * a)
        np.testing.assert_allclose(sample.depth[vs, us], z, atol=1e-4)


def test_scene_without_apples_and_hard_occlusion_preset():
    empty = generate_scene(0, seed=0, size=(160, 120), apple_density=0.0, next_row_distance=None)
    assert len(empty.instances) == 0 and empty.instances.masks.shape == (0, 120, 160)
    default = [a["visible_fraction"] for i in range(3)
               for a in generate_scene(i, seed=9, size=(160, 120)).instances.attributes if not a["background_row"]]
    hard = [a["visible_fraction"] for i in range(3)
            for a in generate_scene(i, seed=9, size=(160, 120), preset="hard-occlusion").instances.attributes
            if not a["background_row"]]
    assert np.mean(hard) < np.mean(default)


def test_written_set_reads_back_with_the_dataset_readers(tmp_path):
    from pomona.data.formats import load_dataset

    write_synthetic(tmp_path, 1, seed=2, size=(160, 120))
    dataset = load_dataset(tmp_path / "annotations.json")
    sample, original = dataset[0], generate_scene(0, seed=2, size=(160, 120))
    assert sample.intrinsics == original.intrinsics
    np.testing.assert_allclose(sample.depth, original.depth, atol=1e-6)
    np.testing.assert_array_equal(sample.instances.masks, original.instances.masks)
    assert [a["pickable"] for a in sample.instances.attributes] == [a["pickable"] for a in
                                                                   original.instances.attributes]


# ------------------------------------------------------------------------------------------- look-alikes
@pytest.fixture(scope="module")
def lookalike_pairs():
    """The same scenes without and with round look-alikes (hard negatives), exact depth."""
    plain = [generate_scene(i, seed=3, size=SIZE, sensor=SensorModel.ideal()) for i in range(4)]
    busy = [generate_scene(i, seed=3, size=SIZE, sensor=SensorModel.ideal(), distractor_density=25.0)
            for i in range(4)]
    return list(zip(plain, busy))


def test_lookalikes_are_in_colour_and_depth_but_never_instances(lookalike_pairs):
    kinds = set()
    for plain, busy in lookalike_pairs:
        shown = busy.meta["distractor_mask"]
        records = busy.meta["distractors"]
        assert shown.any() and sum(r["visible_area"] for r in records) == shown.sum()
        kinds.update(r["kind"] for r in records if r["visible_area"])
        # Their depth is the nearest analytic ray-ellipsoid hit among them.
        vs, us = np.nonzero(shown)
        nearest = np.full(len(vs), np.inf)
        for r in records:
            z, disc = _ray_ellipsoid_z(busy.intrinsics, us, vs, r["centre_m"], r["semi_axes_m"], r["axes"])
            nearest = np.where(disc >= 0, np.minimum(nearest, z), nearest)
        assert np.abs(busy.depth[vs, us] - nearest).max() < 2e-5
        # No instance covers a look-alike pixel; away from them, nothing changes.
        assert not (busy.instances.masks & shown[None]).any()
        np.testing.assert_array_equal(busy.depth[~shown], plain.depth[~shown])
        near = cv2.dilate(shown.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)  # the optical blur
        np.testing.assert_array_equal(busy.image[~near], plain.image[~near])
        assert (busy.image[shown] != plain.image[shown]).any(axis=1).mean() > 0.9
        assert busy.meta["scene"]["num_distractors"] == len(records)
        assert {k: v for k, v in busy.meta["scene"].items() if k != "num_distractors"} == plain.meta["scene"]
    assert kinds == {"ball", "peach", "plum", "leaf-clump"}


def test_apples_hidden_by_lookalikes_lose_exactly_those_pixels(lookalike_pairs):
    hidden_total = vanished = 0
    for plain, busy in lookalike_pairs:
        shown = busy.meta["distractor_mask"]
        after = {a["apple_index"]: k for k, a in enumerate(busy.instances.attributes)}
        for k, attrs in enumerate(plain.instances.attributes):
            before = plain.instances.masks[k]
            expected = before & ~shown
            if not expected.any():
                assert attrs["apple_index"] not in after  # hidden completely: no instance
                vanished += 1
                continue
            j = after.pop(attrs["apple_index"])
            np.testing.assert_array_equal(busy.instances.masks[j], expected)
            busy_attrs = busy.instances.attributes[j]
            assert tuple(busy.instances.boxes[j]) == tuple(masks_to_boxes(expected[None])[0])
            amodal = busy_attrs["amodal_mask"]
            np.testing.assert_array_equal(amodal, attrs["amodal_mask"])
            assert busy_attrs["occluder_pixels"].get("distractor", 0) == (amodal & shown).sum()
            assert sum(busy_attrs["occluder_pixels"].values()) == (amodal & ~busy.instances.masks[j]).sum()
            # Each lost pixel is one where a look-alike's surface lies in front of the apple's.
            vs, us = np.nonzero(before & shown)
            if len(vs):
                z, _ = _ray_ellipsoid_z(busy.intrinsics, us, vs, attrs["centre_m"], attrs["semi_axes_m"], attrs["axes"])
                assert (busy.depth[vs, us] < z).all()
                hidden_total += len(vs)
        assert not after, "look-alikes never add apples"
    assert hidden_total > 0


def test_lookalikes_off_is_the_plain_generator_and_bad_knobs_raise():
    from pomona.data.synthetic import SyntheticOrchard
    from pomona.data.synthetic.render import cast_scene
    from pomona.data.synthetic.shading import hedge_visible

    default = generate_scene(2, seed=1, size=(160, 120))
    off = generate_scene(2, seed=1, size=(160, 120), distractor_density=0.0)
    np.testing.assert_array_equal(default.image, off.image)
    np.testing.assert_array_equal(default.depth, off.depth)
    assert default.meta == off.meta and "distractors" not in default.meta
    assert "num_distractors" not in default.meta["scene"]
    with pytest.raises(ConfigError, match="distractor_density"):
        generate_scene(0, size=(64, 48), distractor_density=-1.0)
    with pytest.raises(ConfigError, match="distractor_weights"):
        generate_scene(0, size=(64, 48), distractor_density=1.0, distractor_weights=(1.0, 0.0))
    # Culling the next row behind the near row stays exact with look-alikes in the near row.
    orchard = SyntheticOrchard(size=(240, 180), knobs={"distractor_density": 25.0})
    scene = orchard.scene(0, seed=3)
    assert len(scene.distractors) > 0
    culled = cast_scene(scene, orchard.intrinsics, orchard.rays, hedge_visible(scene, orchard.rays))
    full = cast_scene(scene, orchard.intrinsics, orchard.rays, hedge_visible(scene, orchard.rays),
                      cull_hidden=False, leaf_spans=False)
    np.testing.assert_array_equal(culled.object_id, full.object_id)
    np.testing.assert_array_equal(culled.depth, full.depth)


def test_next_row_apples_can_stay_unlabelled():
    from pomona.data.synthetic import SyntheticDataset

    labelled = SyntheticDataset(2, seed=5, size=(160, 120))
    near_only = SyntheticDataset(2, seed=5, size=(160, 120), label_next_row=False)
    for a, b in zip(labelled, near_only):
        assert np.array_equal(a.image, b.image) and np.array_equal(a.depth, b.depth)  # same pixels
        rows = [bool(x.get("background_row")) for x in a.instances.attributes]
        assert any(rows)  # the scene has next-row apples to drop
        assert len(b.instances) == rows.count(False)
        assert not any(x.get("background_row") for x in b.instances.attributes)
        keep = [i for i, r in enumerate(rows) if not r]
        assert np.array_equal(b.instances.masks, a.instances.masks[keep])


def test_a_scene_whose_apples_are_all_in_the_next_row_has_no_instances():
    from pomona.data.sample import Instances

    inst = Instances(np.zeros((2, 4), np.float32), np.zeros(2, np.int64), np.zeros((2, 5, 5), bool), [{}, {}])
    empty = inst.select([])
    assert len(empty) == 0 and empty.masks.shape == (0, 5, 5) and empty.boxes.shape == (0, 4)
