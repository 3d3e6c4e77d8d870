"""Intrinsics: projection, distortion models, constructors from foreign formats, JSON forms."""

from __future__ import annotations

import json
import types
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pomona.camera import DISTORTION_MODELS, Intrinsics
from pomona.errors import CameraError, PomonaError

COEFFS = (0.12, -0.06, 0.004, -0.003, 0.015)


def camera(model: str = "none", coeffs=COEFFS) -> Intrinsics:
    return Intrinsics(640, 480, 612.5, 608.25, 318.4, 243.7, model, coeffs if model != "none" else (0,) * 5)


# ---------------------------------------------------------------- independent arithmetic (written here)
def opencv_polynomial(x, y, c):
    k1, k2, p1, p2, k3 = c
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    return x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y


def realsense_forward_polynomial(x, y, c):
    """librealsense's project() for the modified / inverse models: tangential on the radially distorted point."""
    k1, k2, p1, p2, k3 = c
    r2 = x * x + y * y
    f = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    x, y = x * f, y * f
    return x + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)


def grid_pixels(n=7):
    u, v = np.meshgrid(np.linspace(0, 639, n), np.linspace(0, 479, n))
    return u.ravel(), v.ravel()


# ---------------------------------------------------------------- pinhole
def test_pinhole_deproject_and_project_match_the_textbook_formula():
    cam = camera()
    u, v = grid_pixels()
    z = np.linspace(0.3, 4.0, u.size)
    xyz = cam.deproject(u, v, z)
    assert xyz.shape == (u.size, 3)
    np.testing.assert_allclose(xyz[:, 0], (u - 318.4) * z / 612.5, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(xyz[:, 1], (v - 243.7) * z / 608.25, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(xyz[:, 2], z)
    uv = cam.project(xyz)
    np.testing.assert_allclose(uv[:, 0], 612.5 * xyz[:, 0] / xyz[:, 2] + 318.4, atol=1e-9)
    np.testing.assert_allclose(uv[:, 1], 608.25 * xyz[:, 1] / xyz[:, 2] + 243.7, atol=1e-9)


def test_deproject_broadcasts_and_project_checks_shape():
    cam = camera("brown_conrady")
    xyz = cam.deproject(np.arange(5.0)[None, :], np.arange(3.0)[:, None], 1.5)
    assert xyz.shape == (3, 5, 3)
    assert cam.project(xyz).shape == (3, 5, 2)
    with pytest.raises(CameraError, match=r"\(\.\.\., 3\)"):
        cam.project(np.zeros((4, 2)))


# ---------------------------------------------------------------- distortion
def test_brown_conrady_project_is_the_opencv_polynomial_and_cv2_projectpoints():
    cam = camera("brown_conrady")
    rng = np.random.default_rng(1)
    xyz = np.column_stack([rng.uniform(-0.6, 0.6, 40), rng.uniform(-0.45, 0.45, 40), rng.uniform(0.5, 3.0, 40)])
    uv = cam.project(xyz)
    xd, yd = opencv_polynomial(xyz[:, 0] / xyz[:, 2], xyz[:, 1] / xyz[:, 2], COEFFS)
    np.testing.assert_allclose(uv, np.column_stack([612.5 * xd + 318.4, 608.25 * yd + 243.7]), atol=1e-9)
    cv_uv, _ = cv2.projectPoints(xyz, np.zeros(3), np.zeros(3), cam.K, np.array(COEFFS))
    np.testing.assert_allclose(uv, cv_uv[:, 0, :], atol=1e-6)


@pytest.mark.parametrize("model", ["inverse_brown_conrady", "modified_brown_conrady"])
def test_realsense_models_project_with_the_librealsense_polynomial(model):
    cam = camera(model)
    u, v = grid_pixels()
    xyz = np.column_stack([(u - 320) / 700, (v - 240) / 700, np.full(u.size, 2.0)])
    xd, yd = realsense_forward_polynomial(xyz[:, 0] / 2.0, xyz[:, 1] / 2.0, COEFFS)
    np.testing.assert_allclose(cam.project(xyz), np.column_stack([612.5 * xd + 318.4, 608.25 * yd + 243.7]), atol=1e-9)


@pytest.mark.parametrize("model", DISTORTION_MODELS)
def test_round_trip_project_deproject_for_every_model(model):
    cam = camera(model)
    u, v = grid_pixels(9)
    z = np.linspace(0.25, 6.0, u.size)
    xyz = cam.deproject(u, v, z)
    assert np.isfinite(xyz).all()
    np.testing.assert_allclose(xyz[:, 2], z)
    np.testing.assert_allclose(cam.project(xyz), np.column_stack([u, v]), atol=1e-6)
    # and the other way round
    np.testing.assert_allclose(cam.deproject(*cam.project(xyz).T, z), xyz, atol=1e-9)


@pytest.mark.parametrize("model", ["brown_conrady", "inverse_brown_conrady"])
def test_deprojected_ray_distorts_back_to_the_pixel(model):
    """deproject inverts the forward polynomial: checked with the polynomial written in this test."""
    cam = camera(model)
    forward = opencv_polynomial if model == "brown_conrady" else realsense_forward_polynomial
    u, v = grid_pixels()
    xyz = cam.deproject(u, v, 1.0)
    xd, yd = forward(xyz[:, 0], xyz[:, 1], COEFFS)
    np.testing.assert_allclose(612.5 * xd + 318.4, u, atol=1e-7)
    np.testing.assert_allclose(608.25 * yd + 243.7, v, atol=1e-7)
    assert np.abs(xyz[:, 0] - (u - 318.4) / 612.5).max() > 1e-3  # distortion really did something


def test_deproject_gives_nan_where_the_polynomial_cannot_be_inverted():
    # k1 negative folds the plane beyond a radius: pixels far off the image have no ideal ray. (With
    # k1 = -0.9 the fold lies inside the image, and such a camera is refused when it is built.)
    with pytest.raises(CameraError, match="not invertible"):
        Intrinsics(640, 480, 300, 300, 320, 240, "brown_conrady", (-0.9, 0, 0, 0, 0))
    cam = Intrinsics(640, 480, 600, 600, 320, 240, "brown_conrady", (-0.25, 0, 0, 0, 0))
    xyz = cam.deproject(np.array([320.0, 3000.0]), np.array([240.0, 240.0]), 1.0)
    np.testing.assert_allclose(xyz[0], [0, 0, 1])
    assert np.isnan(xyz[1, 0])


@settings(max_examples=50, deadline=None)
@given(
    model=st.sampled_from(["brown_conrady", "inverse_brown_conrady", "modified_brown_conrady"]),
    coeffs=st.tuples(*[st.floats(-0.15, 0.15)] * 2, *[st.floats(-0.01, 0.01)] * 2, st.floats(-0.05, 0.05)),
    u=st.floats(0, 639),
    v=st.floats(0, 479),
)
def test_round_trip_property_for_moderate_lenses(model, coeffs, u, v):
    cam = camera(model, coeffs)
    xyz = cam.deproject(u, v, 1.7)
    np.testing.assert_allclose(cam.project(xyz), [u, v], atol=1e-6)


# ---------------------------------------------------------------- scaled
def test_scaled_keeps_the_field_of_view_and_pixel_centres():
    cam = camera("brown_conrady")
    half = cam.scaled(320, 240)
    assert (half.width, half.height, half.model, half.coeffs) == (320, 240, cam.model, cam.coeffs)
    assert half.fx == pytest.approx(612.5 / 2) and half.fy == pytest.approx(608.25 / 2)
    assert half.cx == pytest.approx((318.4 + 0.5) / 2 - 0.5) and half.cy == pytest.approx((243.7 + 0.5) / 2 - 0.5)
    # the same 3D point lands on the same place of the image, in the other resolution's pixels
    xyz = cam.deproject(np.array([100.0, 500.0]), np.array([50.0, 400.0]), 2.0)
    full_uv, half_uv = cam.project(xyz), half.project(xyz)
    np.testing.assert_allclose((half_uv + 0.5) * 2 - 0.5, full_uv, atol=1e-9)
    back = half.scaled(640, 480)
    np.testing.assert_allclose([back.fx, back.fy, back.cx, back.cy], [cam.fx, cam.fy, cam.cx, cam.cy])


# ---------------------------------------------------------------- constructors
def test_from_realsense_dict_accepts_enum_names_and_values():
    base = dict(width=640, height=480, fx=600.0, fy=601.0, ppx=320.5, ppy=240.5, coeffs=list(COEFFS))
    for model, ours in [
        ("RS2_DISTORTION_INVERSE_BROWN_CONRADY", "inverse_brown_conrady"),
        ("Modified Brown Conrady", "modified_brown_conrady"),
        ("distortion.brown_conrady", "brown_conrady"),
        (2, "inverse_brown_conrady"),
        (0, "none"),
    ]:
        cam = Intrinsics.from_realsense({**base, "model": model})
        assert cam.model == ours
        assert (cam.cx, cam.cy, cam.fx, cam.coeffs) == (320.5, 240.5, 600.0, COEFFS)
    with pytest.raises(CameraError, match="not supported"):
        Intrinsics.from_realsense({**base, "model": "kannala_brandt4"})
    with pytest.raises(CameraError, match="unknown RealSense distortion"):
        Intrinsics.from_realsense({**base, "model": "fisheye_magic"})
    with pytest.raises(CameraError, match="'ppy'"):
        Intrinsics.from_realsense({k: v for k, v in base.items() if k != "ppy"})


def test_from_camera_info_ros1_dict_and_ros2_object():
    k = [610.0, 0.0, 321.0, 0.0, 611.0, 239.0, 0.0, 0.0, 1.0]
    cam = Intrinsics.from_camera_info(
        {"width": 640, "height": 480, "K": k, "D": list(COEFFS), "distortion_model": "plumb_bob"}
    )
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.model, cam.coeffs) == (610, 611, 321, 239, "brown_conrady", COEFFS)
    msg = types.SimpleNamespace(width=640, height=480, k=np.array(k), d=np.array(list(COEFFS) + [0, 0, 0]),
                                distortion_model="rational_polynomial")
    assert Intrinsics.from_camera_info(msg) == cam
    rectified = Intrinsics.from_camera_info({"width": 640, "height": 480, "K": k, "D": [], "distortion_model": ""})
    assert rectified.model == "none"


def test_from_camera_info_refuses_what_it_cannot_represent():
    info = {"width": 640, "height": 480, "K": [600, 0, 320, 0, 600, 240, 0, 0, 1]}
    with pytest.raises(CameraError, match="k4..k6"):
        Intrinsics.from_camera_info(
            {**info, "D": [0.1, 0, 0, 0, 0, 0.2, 0, 0], "distortion_model": "rational_polynomial"}
        )
    with pytest.raises(CameraError, match="equidistant"):
        Intrinsics.from_camera_info({**info, "D": [0.1, 0, 0, 0], "distortion_model": "equidistant"})
    with pytest.raises(CameraError, match="9 numbers"):
        Intrinsics.from_camera_info({**info, "K": [600, 320, 240], "distortion_model": "plumb_bob"})


def test_from_open3d_reads_the_matrix_column_major():
    data = {"width": 1280, "height": 720, "intrinsic_matrix": [900.0, 0, 0, 0, 901.0, 0, 640.5, 360.5, 1]}
    cam = Intrinsics.from_open3d(data)
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.size) == (900, 901, 640.5, 360.5, (1280, 720))


# ---------------------------------------------------------------- JSON forms
def test_load_recognises_every_json_form(tmp_path):
    expected = Intrinsics(640, 480, 600.0, 601.0, 320.5, 240.5, "brown_conrady", COEFFS)
    forms = {
        "ours.json": expected.to_dict(),
        "realsense.json": dict(width=640, height=480, fx=600.0, fy=601.0, ppx=320.5, ppy=240.5,
                               model="RS2_DISTORTION_BROWN_CONRADY", coeffs=list(COEFFS)),
        "ros.json": {"width": 640, "height": 480, "K": [600, 0, 320.5, 0, 601, 240.5, 0, 0, 1],
                     "D": list(COEFFS), "distortion_model": "plumb_bob"},
        "nested.json": {"width": 640, "height": 480, "intrinsics": expected.to_dict()},
    }
    for name, data in forms.items():
        (tmp_path / name).write_text(json.dumps(data))
        assert Intrinsics.load(tmp_path / name) == expected, name
    (tmp_path / "o3d.json").write_text(json.dumps({"width": 640, "height": 480,
                                                   "intrinsic_matrix": [600, 0, 0, 0, 601, 0, 320.5, 240.5, 1]}))
    assert Intrinsics.load(tmp_path / "o3d.json") == Intrinsics(640, 480, 600, 601, 320.5, 240.5)


def test_load_ros_calibration_yaml(tmp_path):
    (tmp_path / "ost.yaml").write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: head_camera\n"
        "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [600.0, 0.0, 320.5, 0.0, 601.0, 240.5, 0.0, 0.0, 1.0]\n"
        "distortion_model: plumb_bob\n"
        f"distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: {list(COEFFS)}\n"
    )
    expected = Intrinsics(640, 480, 600, 601, 320.5, 240.5, "brown_conrady", COEFFS)
    assert Intrinsics.load(tmp_path / "ost.yaml") == expected
    (tmp_path / "bad.yaml").write_text("camera_matrix: [unclosed\n")
    with pytest.raises(CameraError, match="bad.yaml: malformed YAML"):
        Intrinsics.load(tmp_path / "bad.yaml")


def test_save_load_round_trip(tmp_path):
    cam = camera("inverse_brown_conrady")
    cam.save(tmp_path / "sub" / "intrinsics.json")
    assert Intrinsics.load(tmp_path / "sub" / "intrinsics.json") == cam


def test_load_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"width": 640,')
    with pytest.raises(CameraError, match="bad.json: malformed JSON"):
        Intrinsics.load(bad)
    bad.write_text('{"focal": 3}')
    with pytest.raises(CameraError, match="bad.json: unrecognised intrinsics"):
        Intrinsics.load(bad)
    bad.write_text('[1, 2]')
    with pytest.raises(CameraError, match="JSON object"):
        Intrinsics.load(bad)
    bad.write_text('{"width": -4, "height": 480, "fx": 1, "fy": 1, "cx": 0, "cy": 0}')
    with pytest.raises(CameraError, match="bad.json: image size must be positive"):
        Intrinsics.load(bad)
    with pytest.raises(CameraError, match="not found"):
        Intrinsics.load(tmp_path / "absent.json")


def test_real_azure_kinect_intrinsics_load(shared_data):
    path = shared_data / "azure-kinect-orchard" / "intrinsics.json"
    raw = json.loads(path.read_text())
    cam = Intrinsics.load(path)
    # The file's caution: fx/fy are factory defaults, distortion unknown -> loaded as given, pinhole.
    assert cam.size == (1920, 1080) and cam.model == "none"
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (raw["fx"], raw["fy"], raw["cx"], raw["cy"])


# ---------------------------------------------------------------- parity with the RealSense SDK
def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as exc:  # also libusb missing: "libusb-1.0.so.0: cannot open shared object file"
        pytest.skip(f"pyrealsense2 is not importable ({exc}); install libusb-1.0-0 and pip install pyrealsense2")
    return rs


@pytest.mark.parametrize("model", ["none", "brown_conrady", "inverse_brown_conrady", "modified_brown_conrady"])
def test_parity_with_librealsense(model):
    rs = _rs()
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = 640, 480, 612.5, 608.25, 318.4, 243.7
    intr.model = getattr(rs.distortion, model)
    intr.coeffs = list(COEFFS)
    cam = Intrinsics.from_realsense(intr)
    expected = camera(model)  # librealsense stores float32: equal to that precision
    assert (cam.size, cam.model) == (expected.size, expected.model)
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy, *cam.coeffs],
                               [expected.fx, expected.fy, expected.cx, expected.cy, *COEFFS], rtol=1e-6)
    rng = np.random.default_rng(7)
    u, v, z = rng.uniform(0, 639, 60), rng.uniform(0, 479, 60), rng.uniform(0.2, 5.0, 60)
    xyz = cam.deproject(u, v, z)
    uv = cam.project(xyz)
    rs_uv = np.array([rs.rs2_project_point_to_pixel(intr, [float(c) for c in p]) for p in xyz])
    np.testing.assert_allclose(uv, rs_uv, atol=2e-3)  # librealsense computes in float32
    if model != "modified_brown_conrady":  # librealsense cannot deproject it (returns the pinhole ray)
        rs_xyz = np.array(
            [rs.rs2_deproject_pixel_to_point(intr, [float(a), float(b)], float(c)) for a, b, c in zip(u, v, z)]
        )
        np.testing.assert_allclose(xyz, rs_xyz, atol=1e-5 * 5.0)


def test_every_constructor_error_is_ours():
    for bad in [None, 3, "x", {"K": "abc", "width": 1, "height": 1}, {"intrinsic_matrix": [1, 2]},
                {"ppx": 1, "ppy": 2, "fx": "a", "fy": 1, "width": 1, "height": 1}]:
        with pytest.raises(PomonaError):
            Intrinsics.from_mapping(bad)


@pytest.mark.parametrize("model", ["brown_conrady", "inverse_brown_conrady"])
def test_distortion_that_folds_the_image_is_refused_when_built(model):
    base = dict(width=640, height=480, fx=600.0, fy=600.0, cx=319.5, cy=239.5)
    with pytest.raises(CameraError, match="not invertible over the 640x480 image"):
        Intrinsics(**base, model=model, coeffs=(-2.0, 0, 0, 0, 0))  # deprojection gave (nan, nan, z)
    mild = Intrinsics(**base, model=model, coeffs=(0.1, -0.2, 0.001, -0.001, 0.05))
    corner = mild.deproject(0.0, 0.0, 1.0)
    assert np.all(np.isfinite(corner)) and corner[0] < 0 and corner[1] < 0
    assert mild.scaled(320, 240).width == 320  # scaling re-checks and keeps a valid camera valid


def test_principal_point_far_off_the_image_is_refused():
    base = dict(width=640, height=480, fx=600.0, fy=600.0, model="none", coeffs=(0, 0, 0, 0, 0))
    with pytest.raises(CameraError, match=r"principal point cx=1e\+06"):
        Intrinsics(**base, cx=1e6, cy=240.0)  # gave x = -4004 m at 2.4 m
    with pytest.raises(CameraError, match="principal point cy"):
        Intrinsics(**base, cx=320.0, cy=-5000.0)
    assert Intrinsics(**base, cx=700.0, cy=-100.0).cx == 700.0  # off-centre crops stay allowed


def test_a_narrow_crop_at_the_image_edge_keeps_valid_intrinsics():
    """A 20 px wide crop at the right edge of a 640 px frame moves cx to -280: legitimate, it must load
    (a bound relative to the image side alone refused it and crashed training with small crop scales)."""
    from pomona.data.sample import Instances, Sample
    from pomona.data.transforms import crop

    intr = Intrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)
    empty = Instances(boxes=np.zeros((0, 4), np.float32), labels=np.zeros(0, np.int64))
    sample = Sample(image=np.zeros((480, 640, 3), np.uint8), instances=empty, intrinsics=intr)
    out = crop(sample, 620, 0, 20, 480)
    assert out.intrinsics.width == 20 and out.intrinsics.cx == pytest.approx(319.5 - 620)
    assert out.intrinsics.deproject(0.0, 239.5, 1.0)[0] == pytest.approx((620 - 319.5) / 600.0)


# ---------------------------------------------------------------- absurd values and hostile files (issue 15 part 4)
BASE = dict(width=640, height=480, fx=600.0, fy=600.0, cx=320.0, cy=240.0)


@pytest.mark.parametrize("field, value, message", [
    ("width", float("inf"), "width must be a whole number"),  # JSON 1e400 gave OverflowError
    ("height", float("-inf"), "height must be a whole number"),
    ("width", float("nan"), "width must be a whole number"),
    ("width", 640.5, "width must be a whole number"),  # was truncated to 640
    ("width", True, "width must be a whole number"),  # was a 1 px image
    ("height", "abc", "height must be a whole number"),
    ("width", None, "width must be a whole number"),
    ("width", [640], "width must be a whole number"),
    ("height", -480, "image size must be positive"),
    ("width", 10**400, "is implausible"),  # a 401-digit image side was accepted
    ("width", 2**64, "is implausible"),
    ("fx", 10**400, "fx is too large"),  # OverflowError: int too large to convert to float
    ("cy", -(10**400), "cy is too large"),
    ("fx", True, "fx must be a number"),  # was fx = 1.0
    ("fy", "x", "fy must be a number"),
    ("fx", {"a": 1}, "fx must be a number"),
    ("fx", 1e-320, "fx=.* is implausible"),  # (u - cx) / fx overflowed to inf
    ("coeffs", "0.1", "distortion coefficients must be a list"),  # was split into the digits (0, ., 1)
    ("coeffs", 5, "distortion coefficients must be a list"),
    ("coeffs", [0.1] * 6, "expected 5 finite distortion coefficients"),
    ("coeffs", [10**400, 0, 0, 0, 0], "too large"),
    ("coeffs", [True, 0, 0, 0, 0], "must be a number"),
    ("model", ["none"], "unknown distortion model"),
])
def test_absurd_values_raise_camera_error_built_directly_and_from_a_file(tmp_path, field, value, message):
    with pytest.raises(CameraError, match=message):
        Intrinsics(**{**BASE, field: value})
    path = tmp_path / "intrinsics.json"
    try:
        path.write_text(json.dumps({**BASE, field: value}))
    except (TypeError, ValueError):  # not JSON-representable (NaN is, as NaN)
        return
    with pytest.raises(CameraError, match=f"intrinsics.json: .*{message}"):
        Intrinsics.load(path)


def test_json_and_yaml_overflowing_numbers_are_camera_errors(tmp_path):
    fields = "height: 480\nfx: 600\nfy: 600\ncx: 320\ncy: 240\n"
    cases = {
        "inf.json": '{"width": 1e400, "height": 480, "fx": 600, "fy": 600, "cx": 320, "cy": 240}',
        "inf.yaml": "width: 1.0e+400\n" + fields,
        "text.yaml": "width: 1e400\n" + fields,  # PyYAML reads 1e400 (no dot) as a string
        "digits.json": '{"width": 1' + "0" * 5000 + ', "height": 480}',  # int() refuses > 4300 digits
        "digits.yaml": "width: 1" + "0" * 5000 + "\n" + fields,
        "date.yaml": "width: 2001-13-45\n" + fields,
    }
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(CameraError, match=name.replace(".", r"\.")):
            Intrinsics.load(tmp_path / name)


def test_numeric_strings_still_load(tmp_path):
    # PyYAML reads 6e2 and 1e-05 as strings; such files load as the numbers they spell.
    (tmp_path / "ost.yaml").write_text(
        "image_width: '640'\nimage_height: 480\ncamera_matrix:\n  data: [6e2, 0, 320, 0, 6e2, 240, 0, 0, 1]\n"
        "distortion_coefficients:\n  data: [1e-05, 0, 0, 0, 0]\n")
    cam = Intrinsics.load(tmp_path / "ost.yaml")
    assert (cam.width, cam.fx, cam.coeffs[0]) == (640, 600.0, 1e-05)
    assert Intrinsics(640.0, np.int64(480), np.float32(600), 600, 320, 240).size == (640, 480)


@pytest.mark.parametrize("name, text", [
    ("deep.yaml", "a: " + "[" * 5000 + "]" * 5000 + "\n"),  # RecursionError in PyYAML's composer
    ("deep400.yaml", "a: " + "[" * 400 + "]" * 400 + "\n"),  # parses, but nests far deeper than a calibration
    ("deep.json", '{"a": ' + "[" * 100000 + "]" * 100000 + "}"),
    ("deep_k.json", '{"width": 640, "height": 480, "K": ' + "[" * 500 + "]" * 500 + "}"),
    ("wrapped.json", '{"intrinsics": ' * 500 + '{"fx": 1}' + "}" * 500),
])
def test_deeply_nested_intrinsics_are_refused_naming_the_file(tmp_path, name, text):
    (tmp_path / name).write_text(text)
    with pytest.raises(CameraError, match=rf"{name.replace('.', '[.]')}: malformed .*nested more than 16 levels"):
        Intrinsics.load(tmp_path / name)


def test_intrinsics_wrapped_a_few_times_load_but_not_endlessly():
    inner = {**BASE}
    data = inner
    for _ in range(4):
        data = {"intrinsics": data}
    assert Intrinsics.from_mapping(data).fx == 600.0
    with pytest.raises(CameraError, match="more than 4 'intrinsics' keys"):
        Intrinsics.from_mapping({"intrinsics": data})


def test_yaml_aliases_are_refused(tmp_path):
    # 26 lines that expand to 9**9 numbers: np.asarray(K) alone would need 3 GB
    lines = ["a0: &a0 [1, 1, 1, 1, 1, 1, 1, 1, 1]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, 9)]
    lines += ["image_width: 640", "image_height: 480", "camera_matrix:", "  data: *a8"]
    (tmp_path / "bomb.yaml").write_text("\n".join(lines) + "\n")
    with pytest.raises(CameraError, match="bomb.yaml: malformed YAML at line 2 .*aliases"):
        Intrinsics.load(tmp_path / "bomb.yaml")


def test_large_intrinsics_files_are_refused_before_parsing(tmp_path, monkeypatch):
    import pomona.camera as camera_module

    big = tmp_path / "big.json"
    big.write_text(json.dumps({**BASE, "notes": "x" * (1 << 20)}))
    with pytest.raises(CameraError, match="big.json: intrinsics file is larger than 1 MiB"):
        Intrinsics.load(big)
    monkeypatch.setattr(camera_module, "MAX_INTRINSICS_FILE_BYTES", 4096)  # the read stops there
    if Path("/dev/zero").exists():
        with pytest.raises(CameraError, match="/dev/zero: intrinsics file is not a regular file"):
            Intrinsics.load("/dev/zero")  # refused before reading (was: the read stopped at the cap)
    (tmp_path / "ok.yaml").write_text("".join(f"{k}: {v}\n" for k, v in BASE.items()))
    assert Intrinsics.load(tmp_path / "ok.yaml") == Intrinsics(**BASE)


def test_foreign_forms_refuse_non_numbers_and_oversized_matrices():
    with pytest.raises(CameraError, match="CameraInfo K must hold at most 64 numbers, got 100000"):
        Intrinsics.from_camera_info({"width": 640, "height": 480, "K": [1.0] * 100000})
    with pytest.raises(CameraError, match="distortion_model must be a name"):
        Intrinsics.from_camera_info({"width": 640, "height": 480, "K": [600, 0, 320, 0, 600, 240, 0, 0, 1],
                                     "distortion_model": [1, 2]})
    with pytest.raises(CameraError, match="unknown RealSense distortion model"):
        Intrinsics.from_realsense({"width": 640, "height": 480, "fx": 600, "fy": 600, "ppx": 320, "ppy": 240,
                                   "model": [[1]]})
    with pytest.raises(CameraError, match="intrinsic_matrix entry must be a number"):
        Intrinsics.from_open3d({"width": 640, "height": 480, "intrinsic_matrix": [[[600]], 0, 0, 0, 600, 0, 1, 1, 1]})
    rows = Intrinsics.from_camera_info({"width": 640, "height": 480, "K": [[600, 0, 320], [0, 600, 240], [0, 0, 1]]})
    assert (rows.fx, rows.cx, rows.cy) == (600.0, 320.0, 240.0)


def test_intrinsics_fifo_is_refused_instead_of_blocking(tmp_path, watched_fifo):
    from pomona.data.io import read_frame_folder

    fifo = watched_fifo("intrinsics.json")
    with pytest.raises(CameraError, match=r"intrinsics\.json: intrinsics file is not a regular file"):
        Intrinsics.load(fifo)
    cv2.imwrite(str(tmp_path / "f_color.png"), np.zeros((48, 64, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "f_depth.png"), np.full((48, 64), 1500, np.uint16))
    with pytest.raises(CameraError, match="not a regular file"):  # the frame folder's intrinsics.json too
        read_frame_folder(tmp_path)
    assert len(read_frame_folder(tmp_path, intrinsics=camera())) == 1  # given intrinsics: the pipe is never opened
    with pytest.raises(CameraError, match="expected an intrinsics file, got a folder"):
        Intrinsics.load(tmp_path)
