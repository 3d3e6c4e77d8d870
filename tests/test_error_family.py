"""Inputs that used to escape the PomonaError family as tracebacks (issue 15 part 4): images the model
cannot take (extreme aspect ratio, not H x W x 3), tiny images, and the command line's one-line errors."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from pomona.cli import main
from pomona.engine.input_size import MIN_RESIZED_SIDE, check_image_fits, resized_size
from pomona.errors import ModelError, PomonaError
from pomona.models import build_model
from pomona.predict import Predictor

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _write(path, height, width, seed=0):
    rgb = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), rgb)
    return str(path)


def _one_line_error(capsys, *names):
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for name in names:
        assert name in lines[0]
    return lines[0]


@pytest.mark.parametrize("height, width, min_size, max_size", [
    (10, 10000, 320, 320), (10000, 10, 320, 320), (10, 3200, 320, 320), (3, 1000, 320, 320), (480, 640, 480, 640),
    (1, 1, 320, 320), (7, 5, 96, 128), (10, 1100, 320, 320), (33, 1000, 320, 320),
])
def test_resized_size_is_torchvisions(height, width, min_size, max_size):
    from torchvision.models.detection.transform import GeneralizedRCNNTransform

    transform = GeneralizedRCNNTransform(min_size, max_size, [0.0] * 3, [1.0] * 3).eval()
    expected = resized_size(height, width, min_size, max_size)
    if min(expected) < 1:
        with pytest.raises(RuntimeError, match="greater than 0"):  # what escaped as a traceback
            transform([torch.zeros(3, height, width)])
    else:
        image_list, _ = transform([torch.zeros(3, height, width)])
        assert tuple(image_list.image_sizes[0]) == expected


def test_check_image_fits_states_the_limit():
    check_image_fits(10, 800, 320, 320)  # resized to 320x4: the smallest allowed
    check_image_fits(1, 1, 320, 320)  # a tiny image is upscaled
    with pytest.raises(ModelError, match=r"x\.png: the image is 10000x10 px \(aspect ratio 1000:1\).*320x0 px.*"
                                         rf"at least {MIN_RESIZED_SIDE} px a side.*at most 80:1.*--input-size"):
        check_image_fits(10, 10000, 320, 320, "x.png")
    with pytest.raises(ModelError, match="3x1100 px"):
        check_image_fits(1100, 3, 320, 320)
    with pytest.raises(ModelError, match="no pixels"):
        check_image_fits(0, 0, 320, 320)


def test_solov2_refuses_an_image_it_cannot_resize_in_eval_and_training():
    torch.manual_seed(0)
    model = build_model("solov2_r18_lite", num_classes=1, min_size=64, max_size=64).eval()
    with pytest.raises(ModelError, match="aspect ratio 1000:1"):  # was RuntimeError from interpolate
        model([torch.zeros(3, 10, 10000)])
    model.train()
    target = {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.int64),
              "masks": torch.zeros(0, 10000, 10, dtype=torch.uint8)}
    with pytest.raises(ModelError, match="10x10000 px"):
        model([torch.zeros(3, 10000, 10)], [target])


def test_prepared_solov2_refuses_it_too():
    from pomona.inference import REFERENCE, prepare_inference

    torch.manual_seed(0)
    model = build_model("solov2_r18_lite", num_classes=1, min_size=64, max_size=64).eval()
    prepared = prepare_inference(model, REFERENCE)
    with pytest.raises(ModelError, match="aspect ratio 500:1"):
        prepared([torch.zeros(3, 2, 1000)])


def test_predictor_refuses_an_image_that_is_not_rgb_naming_it():
    class Nothing:
        def __call__(self, images):
            raise AssertionError("not reached")

    predictor = Predictor(Nothing())
    for bad in (np.zeros((8, 8), np.uint8), np.zeros((8, 8, 4), np.uint8)):  # permute(2, 0, 1) failed on these
        with pytest.raises(ModelError, match=r"frame\.png: expected an RGB image of shape \(H, W, 3\)"):
            predictor.segment(bad, source="frame.png")


def test_cli_predict_extreme_aspect_ratio_is_one_line_naming_the_file(tmp_path, capsys):
    wide = _write(tmp_path / "strip.png", 10, 10000)  # RuntimeError traceback from torchvision's resize
    assert main(["predict", wide, "--out", str(tmp_path / "out"), "--no-overlay"]) == 2
    line = _one_line_error(capsys, "pomona predict: error:", "strip.png", "aspect ratio 1000:1", "--input-size")
    assert "RuntimeError" not in line


def test_cli_predict_tiny_images_work(tmp_path, capsys):
    images = [_write(tmp_path / f"tiny{s}.png", s, s, seed=s) for s in (1, 2, 10)]
    out = tmp_path / "out"
    assert main(["predict", *images, "--out", str(out), "--score-threshold", "0", "--json"]) == 0
    frames = json.loads(capsys.readouterr().out)["frames"]
    assert [f["frame_id"] for f in frames] == ["tiny1", "tiny2", "tiny10"]
    for f, s in zip(frames, (1, 2, 10)):
        result = json.loads(open(f["json"]).read())
        assert result["image"] == {"width": s, "height": s}
        overlay = cv2.imread(f["overlay"])
        assert overlay.shape == (s, s, 3)


def test_cli_prints_any_pomona_error_as_one_line(monkeypatch, capsys):
    import pomona.cli.cmd_predict as cmd_predict

    def fail(args):
        raise ModelError("first line\n  second line\n", "x.png")

    monkeypatch.setattr(cmd_predict, "run", fail)
    assert main(["predict", "x.png", "--out", "o"]) == 2
    line = _one_line_error(capsys)
    assert line == "pomona predict: error: x.png: first line second line"
    with pytest.raises(PomonaError):  # --debug shows the traceback instead
        main(["--debug", "predict", "x.png", "--out", "o"])
