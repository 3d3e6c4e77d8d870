"""pomona.pipeline: one loop for batch, stream and demo; its sinks; predict's COCO output scored like `pomona val`."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pomona.cli import main
from pomona.data.frame import RGBDFrame
from pomona.errors import ModelError
from pomona.localize import LocalizeConfig, localize
from pomona.ops.masks import masks_to_boxes, rle_to_mask
from pomona.pipeline import (
    NO_DEPTH_NOTE, CocoResultsSink, FileMasks, InputFrame, JsonLinesSink, OverlaySink, Pipeline, PickingRecord,
    Predictor, TruthMasks,
)

sys.path.insert(0, str(Path(__file__).parent))
from test_localize import INTR, ray_trace  # noqa: E402
from test_predict import MasksModel  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SPHERES = [((0.05, -0.02, 0.60), 0.035), ((-0.12, 0.06, 0.85), 0.040), ((0.15, 0.1, 0.7), 0.03)]


def scene(frame_id="f0", depth=True):
    z, masks = ray_trace(INTR, SPHERES)
    rgb = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    rgb[..., 1] = 90
    for m in masks:
        rgb[m] = (200, 30, 30)
    return RGBDFrame(rgb, z if depth else None, INTR, frame_id=frame_id), masks


def builtin_or_skip():
    from pomona.resources import builtin_model_path

    try:
        return builtin_model_path()
    except ModelError as exc:
        pytest.skip(f"no built-in model in this install: {exc}")


def comparable(record):
    """A record without what differs between runs (timings) or paths (the demo's truth section)."""
    return {k: v for k, v in record.items() if k not in ("timings_ms", "truth")}


def test_process_gives_the_localize_result_plus_box_label_and_rle():
    frame, masks = scene()
    model = MasksModel(masks, [0.95, 0.8, 0.2])
    predictor = Predictor(model, score_threshold=0.5, model_name="fake")
    record = Pipeline(predictor).process(frame)
    assert isinstance(record, PickingRecord) and record.stem == "f0"
    data = record.to_dict()
    assert data["schema"] == "pomona.picking/1" and data["model"] == "fake" and data["num_apples"] == 2
    want = localize(masks[:2], frame, [0.95, 0.8], LocalizeConfig())
    for entry, apple, mask in zip(data["apples"], want, masks):
        assert entry["picking_point"] == pytest.approx(list(apple.picking_point))
        assert entry["box"] == pytest.approx(list(masks_to_boxes(mask[None])[0]), abs=0.01)
        assert entry["category_id"] == 1
        assert np.array_equal(rle_to_mask(entry["mask"]), mask)  # the RLE decodes to the mask
    # predict_frame is the same step
    same, _, _ = predictor.predict_frame(frame)
    assert comparable(same) == comparable(data)
    assert "mask" not in Pipeline(predictor, rle=False).process(frame).data["apples"][0]


def test_file_truth_and_model_sources_agree_on_the_same_masks(tmp_path):
    frame, masks = scene()
    labels = np.zeros((480, 640), np.uint8)
    for k, m in enumerate(masks):
        labels[m] = k + 1
    cv2.imwrite(str(tmp_path / "labels.png"), labels)
    from pomona.data.sample import Instances

    truth = Instances(boxes=masks_to_boxes(masks), labels=np.zeros(3, np.int64), masks=masks)
    item = InputFrame(frame, "f0.png", truth=truth)
    by_file = Pipeline(FileMasks(tmp_path / "labels.png")).process(item).data
    by_truth = Pipeline(TruthMasks()).process(item).data
    by_model = Pipeline(Predictor(MasksModel(masks, [1.0, 1.0, 1.0]), score_threshold=0.0)).process(item).data
    assert by_file["model"] == "masks:labels.png" and by_truth["model"] == "masks:gt"
    for other in (by_truth, by_model):
        assert [a["picking_point"] for a in other["apples"]] == [a["picking_point"] for a in by_file["apples"]]
        assert [a["mask"] for a in other["apples"]] == [a["mask"] for a in by_file["apples"]]


def test_sinks_write_json_lines_coco_and_overlays_with_unique_stems(tmp_path):
    frame, masks = scene(frame_id="a/b")  # a frame id that is no file name, twice
    predictor = Predictor(MasksModel(masks, [0.9, 0.8, 0.7]), score_threshold=0.0)
    sinks = [JsonLinesSink(tmp_path / "r.jsonl"), CocoResultsSink(tmp_path / "coco.json"),
             OverlaySink(tmp_path / "ov", suffix="")]
    report = Pipeline(predictor, sinks=sinks).run([frame, frame])
    assert report["frames"] == 2 and report["apples"] == 6
    lines = (tmp_path / "r.jsonl").read_text().splitlines()
    assert len(lines) == 2 and json.loads(lines[0])["num_apples"] == 3
    assert sorted(p.name for p in (tmp_path / "ov").iterdir()) == ["a_b.png", "a_b_1.png"]
    results = json.loads((tmp_path / "coco.json").read_text())
    assert [r["image_id"] for r in results] == [1, 1, 1, 2, 2, 2]
    assert [r["score"] for r in results[:3]] == pytest.approx([0.9, 0.8, 0.7])
    x, y, w, h = results[0]["bbox"]
    assert [x, y, x + w, y + h] == pytest.approx(list(masks_to_boxes(masks[:1])[0]))


def test_no_depth_is_said_once(tmp_path):
    frame, masks = scene(depth=False)
    pipeline = Pipeline(Predictor(MasksModel(masks, [0.9, 0.9, 0.9])))
    pipeline.run([frame, frame])
    assert pipeline.notes() == [NO_DEPTH_NOTE.format(count=2, frames=2)]
    with_depth = Pipeline(Predictor(MasksModel(masks, [0.9, 0.9, 0.9])))
    with_depth.run([scene()[0]])
    assert with_depth.notes() == []


def test_cli_predict_without_depth_says_so_once(tmp_path, capsys):
    frame, masks = scene()
    cv2.imwrite(str(tmp_path / "a.png"), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "b.png"), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
    labels = np.zeros((480, 640), np.uint8)
    labels[masks[0]] = 1
    cv2.imwrite(str(tmp_path / "labels.png"), labels)
    code = main(["predict", "--masks", str(tmp_path / "labels.png"), str(tmp_path / "a.png"),
                 "--out", str(tmp_path / "o"), "--json", "--threads", "1"])
    captured = capsys.readouterr()
    assert code == 0
    assert captured.err.count("no depth was given") == 1
    data = json.loads(captured.out)
    assert data["threads"] == 1 and len(data["notes"]) == 1 and "no_valid_depth" in data["notes"][0]
    record = json.loads(Path(data["frames"][0]["json"]).read_text())
    assert record["apples"][0]["reason"] == "no_valid_depth"


def write_frame_folder(folder: Path, frames):
    folder.mkdir()
    for frame in frames:
        cv2.imwrite(str(folder / f"{frame.frame_id}_color.png"), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
        np.save(folder / f"{frame.frame_id}_depth.npy", frame.depth.astype(np.float32))  # metres, exact
    frames[0].intrinsics.save(folder / "intrinsics.json")


@pytest.mark.slow
def test_batch_stream_and_demo_give_identical_records(tmp_path, capsys):
    """The same synthetic scenes through `pomona demo`, `pomona predict FOLDER` and `pomona predict --source
    FOLDER` with the built-in model: the same records, timings aside."""
    builtin_or_skip()
    from pomona.demo import demo_frame, run_demo

    run_demo(tmp_path / "demo", num=2, seed=5, size=(320, 240), real_photos=0)
    frames = [demo_frame(i, seed=5, size=(320, 240))[0] for i in range(2)]
    write_frame_folder(tmp_path / "frames", frames)
    assert main(["predict", str(tmp_path / "frames"), "--out", str(tmp_path / "batch"), "--no-overlay"]) == 0
    assert main(["predict", "--model", "builtin", "--source", str(tmp_path / "frames"),
                 "--jsonl", str(tmp_path / "s.jsonl"), "--no-progress"]) == 0
    stream = [json.loads(line) for line in (tmp_path / "s.jsonl").read_text().splitlines()]
    assert len(stream) == 2
    apples = 0
    for frame, streamed in zip(frames, stream):
        demo = json.loads((tmp_path / "demo" / "frames" / f"{frame.frame_id}.json").read_text())
        batch = json.loads((tmp_path / "batch" / f"{frame.frame_id}.json").read_text())
        assert "truth" in demo and demo["model"] == batch["model"] == "solov2_lite0_att"
        assert comparable(demo) == comparable(batch) == comparable(streamed)
        apples += demo["num_apples"]
    assert apples > 0  # the model found apples, so the comparison covers picking points and masks


@pytest.mark.slow
def test_predict_coco_output_scores_like_pomona_val(tmp_path, capsys):
    """`pomona predict --format coco` on a COCO dataset, scored by pycocotools against that dataset's own json,
    gives the AP `pomona val` reports for the same model, data and inference path."""
    import contextlib
    import io

    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    ckpt = builtin_or_skip()
    assert main(["synth", "--out", str(tmp_path / "scenes"), "--num", "3", "--seed", "1", "--size", "320x240"]) == 0
    data = tmp_path / "scenes" / "annotations.json"
    capsys.readouterr()
    assert main(["val", str(ckpt), "--data", str(data), "--out", str(tmp_path / "val"), "--json"]) == 0
    val = json.loads(capsys.readouterr().out)
    assert main(["predict", "--model", "builtin", str(data), "--out", str(tmp_path / "p"), "--format", "coco",
                 "--reference", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert not list((tmp_path / "p").glob("*_overlay.png"))
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO(str(data))
        stats = {}
        for iou_type in ("segm", "bbox"):
            evaluator = COCOeval(gt, gt.loadRes(out["coco_results"]), iou_type)
            evaluator.evaluate(), evaluator.accumulate(), evaluator.summarize()
            stats[iou_type] = evaluator.stats
    assert val["num_predictions"] == len(json.loads(Path(out["coco_results"]).read_text())) > 0
    assert val["segm"]["AP"] > 0.1  # a real score, not two zeros
    assert stats["segm"][0] == pytest.approx(val["segm"]["AP"], abs=1e-9)
    assert stats["segm"][1] == pytest.approx(val["segm"]["AP50"], abs=1e-9)
    assert stats["bbox"][0] == pytest.approx(val["bbox"]["AP"], abs=1e-9)


@pytest.fixture(scope="module")
def exported_onnx(tmp_path_factory):
    pytest.importorskip("onnx", reason="onnx is not installed (pip install pomona[deploy])")
    pytest.importorskip("onnxruntime", reason="onnxruntime is not installed (pip install pomona[deploy])")
    import torch

    from pomona.models import build_model
    from pomona.models.export import export_onnx

    torch.manual_seed(0)
    model = build_model("solov2_tiny", num_classes=1).eval()
    torch.nn.init.normal_(model.network.head.kernel_out.weight, std=0.2)  # masks that are not constant
    torch.nn.init.constant_(model.network.head.cate_out.bias, 1.0)  # and scores that keep detections
    model.pomona_name = "solov2_tiny"
    path = tmp_path_factory.mktemp("onnx") / "tiny.onnx"
    export_onnx(model, path, input_size=(96, 128))
    return model, path


def test_predict_serves_a_file_written_by_export_onnx(exported_onnx, tmp_path, capsys):
    """`--model x.onnx`: the export's own runner on onnxruntime (and OpenVINO where installed) gives the
    records the same runner gives around the PyTorch network."""
    from pomona.inference import InferenceConfig
    from pomona.models.export import SOLOv2Runner
    from pomona.pipeline import load_predictor

    model, path = exported_onnx
    frame = RGBDFrame(scene()[0].rgb[::5, ::5].copy(), None, INTR.scaled(128, 96), frame_id="small")
    reference = Pipeline(Predictor(SOLOv2Runner.from_model(model, (96, 128)), score_threshold=0.0)).process(frame)
    assert reference.data["num_apples"] > 0
    backends = ["onnxruntime"]
    try:
        import openvino  # noqa: F401

        backends.append("openvino")
    except ImportError:
        pass
    for backend in backends:
        predictor = load_predictor(path, score_threshold=0.0, inference=InferenceConfig(backend=backend,
                                                                                        precision="fp32"))
        record = Pipeline(predictor).process(frame)
        assert record.data["model"] == "solov2_tiny" and record.data["inference"]["backend"] == backend
        assert record.data["num_apples"] == reference.data["num_apples"]
        np.testing.assert_allclose(record.scores, reference.scores, atol=1e-3)
        agree = np.mean(record.masks == reference.masks)
        assert agree > 0.999, (backend, agree)
    cv2.imwrite(str(tmp_path / "small.png"), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
    assert main(["predict", "--model", str(path), str(tmp_path / "small.png"), "--out", str(tmp_path / "o"),
                 "--score-threshold", "0", "--no-overlay", "--json"]) == 0
    record = json.loads(Path(json.loads(capsys.readouterr().out)["frames"][0]["json"]).read_text())
    assert record["model"] == "solov2_tiny" and record["num_apples"] == reference.data["num_apples"]
    assert main(["predict", "--model", str(path), str(tmp_path / "small.png"), "--out", str(tmp_path / "o"),
                 "--input-size", "320"]) == 2
    assert "exported at" in capsys.readouterr().err


def test_threads_is_applied_and_reported_by_demo_and_val(tmp_path, capsys):
    import torch

    from pomona.demo import run_demo
    from pomona.engine.checkpoint import save_checkpoint
    from pomona.models import build_model

    before = torch.get_num_threads()
    try:
        summary = run_demo(tmp_path / "d", num=1, size=(160, 120), use_truth_masks=True, threads=1)
        assert summary["settings"]["threads"] == 1 and "1 CPU thread(s)" in (tmp_path / "d" / "report.md").read_text()
        torch.manual_seed(0)
        ckpt = save_checkpoint(tmp_path / "m.pt", build_model("solov2_tiny", num_classes=1), model_name="solov2_tiny",
                               model_kwargs={"num_classes": 1})
        assert main(["synth", "--out", str(tmp_path / "s"), "--num", "1", "--size", "160x120"]) == 0
        capsys.readouterr()
        torch.set_num_threads(before)
        assert main(["val", str(ckpt), "--data", str(tmp_path / "s" / "annotations.json"), "--out",
                     str(tmp_path / "v"), "--threads", "1"]) == 0
        assert "threads: 1" in capsys.readouterr().out
        assert torch.get_num_threads() == 1
        assert main(["val", str(ckpt), "--data", str(tmp_path / "s"), "--threads", "0"]) == 2
        assert "--threads" in capsys.readouterr().err
    finally:
        torch.set_num_threads(before)
