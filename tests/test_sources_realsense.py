"""A RealSense recording made here with pyrealsense2's software_device + recorder plays back through
RealSensePlayback; `pomona predict --source` streams it (and a ROS bag) to JSON Lines."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

rs = pytest.importorskip("pyrealsense2")

from pomona.camera import Intrinsics  # noqa: E402
from pomona.cli import main  # noqa: E402
from pomona.data.frame import RGBDFrame  # noqa: E402
from pomona.data.synthetic.dataset import generate_scene  # noqa: E402
from pomona.sources import open_source  # noqa: E402
from pomona.sources.realsense import RealSensePlayback  # noqa: E402
from pomona.sources.recording import write_realsense_recording  # noqa: E402

W, H = 80, 60


def frames(n, model="inverse_brown_conrady"):
    out = []
    for i in range(n):
        s = generate_scene(i, seed=5, size=(W, H))
        intr = s.intrinsics.to_dict()
        intr.update(model=model, coeffs=[0.02, -0.01, 0.001, 0.0, 0.003])
        # a smooth slanted surface (the synthetic sensor's noise would hide what align does)
        v, u = np.mgrid[0:H, 0:W].astype(np.float32)
        depth = (0.6 + 0.002 * u + 0.001 * v + 0.01 * i).astype(np.float32)
        depth[:6, :10] = 0  # a hole: no reading
        out.append(RGBDFrame(s.image, depth, Intrinsics.from_dict(intr), timestamp=20.0 + i / 30))
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rs") / "rec.db3"
    try:
        written = frames(4)
        write_realsense_recording(path, written, depth_scale=0.00025)
    except RuntimeError as exc:  # pragma: no cover - depends on the pyrealsense2 build
        pytest.skip(f"pyrealsense2 cannot record with a software_device here: {exc}")
    return path, written


def test_recording_plays_back_with_depth_scale_intrinsics_and_timestamps(recording):
    path, written = recording
    with open_source(path) as source:
        assert isinstance(source, RealSensePlayback) and source.length == 4
        assert source.depth_scale == pytest.approx(0.00025, rel=1e-6)  # read from the device's depth sensor
        got = list(source)
    assert len(got) == 4 and source.stats.skipped == {}
    want_intr = written[0].intrinsics
    for frame, ref in zip(got, written):
        assert frame.intrinsics.model == "inverse_brown_conrady"
        assert frame.intrinsics.coeffs == pytest.approx(want_intr.coeffs, abs=1e-7)
        assert (frame.intrinsics.fx, frame.intrinsics.fy, frame.intrinsics.cx, frame.intrinsics.cy) == pytest.approx(
            (want_intr.fx, want_intr.fy, want_intr.cx, want_intr.cy), rel=1e-6)
        assert frame.timestamp == pytest.approx(ref.timestamp, abs=1e-6)
        np.testing.assert_array_equal(frame.rgb, ref.rgb)
        # librealsense's align rasterises each depth pixel's footprint with a z-buffer, and with a lens
        # model its reprojection moves pixels by one or two: away from holes an aligned value lies
        # within its 5x5 neighbourhood's range (the wrong depth scale would be off by far more)
        units = np.round(ref.depth / 0.00025)
        want = (units * 0.00025).astype(np.float32)
        shifted = [np.roll(np.roll(want, dy, 0), dx, 1) for dy in range(-2, 3) for dx in range(-2, 3)]
        low, high = np.min(shifted, 0), np.max(shifted, 0)
        smooth = (high - low < 0.02) & (low > 0)  # no hole nearby
        smooth[[0, 1, -2, -1]] = smooth[:, [0, 1, -2, -1]] = False
        assert smooth.sum() > 0.8 * smooth.size
        got_d, lo, hi = frame.depth[smooth], low[smooth], high[smooth]
        assert np.mean(got_d == 0) < 0.05  # align leaves a few uncovered pixels (no reading)
        hit = got_d > 0
        assert np.all((got_d[hit] >= lo[hit] - 1e-6) & (got_d[hit] <= hi[hit] + 1e-6))
        valid = (frame.depth > 0) & (want > 0)
        assert np.median(frame.depth[valid] / want[valid]) == pytest.approx(1.0, abs=2e-3)
        assert not frame.depth[:4, :8].any()


def test_depth_scale_follows_the_recording(tmp_path):
    path = tmp_path / "mm.db3"
    written = frames(2, model="none")
    write_realsense_recording(path, written, depth_scale=0.001)
    with open_source(path) as source:
        assert source.depth_scale == pytest.approx(0.001, rel=1e-6)
        frame = next(iter(source))
    assert frame.intrinsics.model == "none"
    # without a lens model aligning depth to an identical colour camera is (nearly) the identity
    ok = np.isclose(frame.depth, np.round(written[0].depth * 1000) / 1000, atol=1e-6)
    assert ok.mean() > 0.9


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from pomona.engine.checkpoint import save_checkpoint
    from pomona.models import build_model

    torch.manual_seed(0)
    model = build_model("solov2_tiny", num_classes=1)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    return save_checkpoint(path, model, model_name="solov2_tiny", model_kwargs={"num_classes": 1})


def test_cli_predict_streams_a_recording_to_json_lines(recording, tiny_checkpoint, tmp_path, capsys):
    path, written = recording
    out = tmp_path / "out.jsonl"
    code = main(["predict", "--model", str(tiny_checkpoint), "--source", str(path), "--jsonl", str(out),
                 "--score-threshold", "0.0", "--overlay-dir", str(tmp_path / "ov"), "--json"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(records) == len(written) == report["frames"]
    assert [r["timestamp"] for r in records] == pytest.approx([f.timestamp for f in written], abs=1e-6)
    for r in records:
        assert r["schema"] == "pomona.picking/1" and r["model"] == "solov2_tiny"
        assert r["image"] == {"width": W, "height": H} and r["num_apples"] == len(r["apples"])
    assert len(list((tmp_path / "ov").glob("*.png"))) == len(written)
    assert report["fps"] > 0 and set(report["time_s"]) == {"model", "localize", "io"}
    assert report["time_s"]["model"] > 0


def test_cli_predict_streams_a_ros_bag_and_reports_errors(tiny_checkpoint, tmp_path, capsys):
    sys.path.insert(0, str(Path(__file__).parent))
    from test_sources_rosbag import COLOR, scenes, write_bag

    expected = write_bag(tmp_path / "b.bag", 1, scenes(3))
    out = tmp_path / "b.jsonl"
    assert main(["predict", "--model", str(tiny_checkpoint), "--source", str(tmp_path / "b.bag"),
                 "--color-topic", COLOR, "--sync-tolerance", "5", "--jsonl", str(out)]) == 0
    text = capsys.readouterr().out
    assert "throughput" in text and "frames/s" in text and f"{COLOR} (given)" in text
    stamps = [json.loads(line)["timestamp"] for line in out.read_text().splitlines()]
    assert stamps == pytest.approx([t for _, _, t in expected])
    assert main(["predict", "--model", str(tiny_checkpoint), "--source", str(tmp_path / "b.bag"),
                 "--color-topic", "/none", "--jsonl", str(out)]) == 2
    assert "/none" in capsys.readouterr().err


def test_truncated_recording_is_a_one_line_source_error(recording, tmp_path):
    from pomona.errors import SourceError

    path, _ = recording
    data = path.read_bytes()
    cut = tmp_path / "cut.db3"
    cut.write_bytes(data[: len(data) // 3])
    with pytest.raises(SourceError) as e:
        with open_source(cut) as source:
            list(source)
    assert str(cut) in str(e.value) and "\n" not in str(e.value)

