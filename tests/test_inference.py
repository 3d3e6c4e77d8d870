"""Inference paths (pomona.inference): each fast path against the fp32 eager reference.

Tolerances, on the built-in demo model (trained, so its masks are real apples) over synthetic
scenes, for detections scoring >= 0.3 in the reference:
* fp32 + channels_last + fused BatchNorm, onnxruntime, openvino fp32 and compile: every reference mask has a fast-path
  mask with IoU >= 0.99 and a score within 1e-3 (only float rounding differs);
* bf16 (PyTorch and openvino): IoU >= 0.9 for 95 % of masks, median >= 0.97; scores within 0.06 for 90 % of them,
  median change <= 0.02, and the number of confident detections per image within 1. bf16
  keeps 8 bits of mantissa; Matrix NMS can then decay the other one of two near-duplicate masks,
  which moves single scores further (measured here: 1 of 28 detections went 0.42 -> 0.16 while
  its duplicate rose; median IoU 0.995, median score change 0.003).
Box-only pasting is exact: the same pixels and boxes as full-size pasting.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision.ops import masks_to_boxes

from pomona.cli import main
from pomona.data.frame import RGBDFrame
from pomona.data.synthetic import SyntheticDataset
from pomona.demo import demo_checkpoint_path, mask_iou_matrix
from pomona.engine.checkpoint import load_model
from pomona.errors import ConfigError, ModelError
from pomona.inference import REFERENCE, InferenceConfig, fuse_conv_bn, prepare_inference
from pomona.models import build_model
from pomona.models.backbones import build_backbone
from pomona.models.solov2.postprocess import bilinear_matrix, paste_masks, paste_masks_in_boxes

CONFIDENT = 0.3


@pytest.fixture(scope="module")
def demo_model():
    return load_model(demo_checkpoint_path())


@pytest.fixture(scope="module")
def scenes():
    return [torch.from_numpy(s.image).permute(2, 0, 1).float() / 255 for s in SyntheticDataset(3, seed=77, size=(320, 240))]


@pytest.fixture(scope="module")
def reference_outputs(demo_model, scenes):
    runner = prepare_inference(demo_model, REFERENCE)
    return [runner([img])[0] for img in scenes]


def _binary(masks: torch.Tensor) -> np.ndarray:
    masks = masks[:, 0]
    return (masks if masks.dtype == torch.bool else masks > 0.5).numpy()


def _compare(reference, outputs, same_apple: float = 0.8):
    """Best-match IoU and score difference of every confident reference detection.

    The score is compared with the closest one among the outputs whose mask overlaps the reference
    mask by IoU >= ``same_apple`` (the best-IoU match where none does): Matrix NMS keeps several
    near-identical masks of one apple from neighbouring grid cells, and which of them keeps the high
    score and which is decayed flips with rounding (bf16, a different summation order), while the
    apple and its score are both still there."""
    ious, score_diffs = [], []
    for ref, out in zip(reference, outputs):
        keep = ref["scores"].numpy() >= CONFIDENT
        ref_masks, ref_scores = _binary(ref["masks"])[keep], ref["scores"].numpy()[keep]
        if not keep.any():
            continue
        assert len(out["scores"]) > 0, "the fast path lost every detection of an image"
        iou = mask_iou_matrix(ref_masks, _binary(out["masks"]))
        best = iou.argmax(1)
        ious += list(iou.max(1))
        diffs = np.abs(ref_scores[:, None] - out["scores"].numpy()[None, :])
        same = (iou >= same_apple) | (np.arange(iou.shape[1])[None, :] == best[:, None])
        score_diffs += list(np.where(same, diffs, np.inf).min(1))
    assert ious, "no confident detections to compare: the demo model or the scenes changed"
    return np.array(ious), np.array(score_diffs)


# ------------------------------------------------------------------------------- exact pieces
@pytest.mark.parametrize("src,dst", [(7, 28), (120, 480), (60, 480), (100, 37), (5, 5)])
def test_bilinear_matrix_is_torch_bilinear_resize(src, dst):
    x = torch.rand(1, 1, src, 6, dtype=torch.float64)
    ref = F.interpolate(x, size=(dst, 6), mode="bilinear", align_corners=False)[0, 0]
    assert torch.allclose(bilinear_matrix(src, dst) @ x[0, 0], ref, atol=1e-12)


@pytest.mark.parametrize("low,padded,resized,original", [
    ((60, 80), (240, 320), (240, 320), (240, 320)),  # native size: no resize
    ((30, 40), (120, 160), (120, 160), (240, 320)),  # network at half the frame size
    ((25, 42), (100, 168), (94, 168), (180, 321)),  # padding, odd sizes, non-integer scale
])
def test_box_paste_gives_the_reference_pixels_and_boxes(low, padded, resized, original):
    gen = torch.Generator().manual_seed(3)
    n = 12
    yy, xx = torch.meshgrid(torch.arange(low[0]).float(), torch.arange(low[1]).float(), indexing="ij")
    cy, cx = torch.rand(n, generator=gen) * low[0], torch.rand(n, generator=gen) * low[1]
    radius = torch.rand(n, generator=gen) * low[0] / 4 + 0.6
    dist = ((yy - cy[:, None, None]) ** 2 + (xx - cx[:, None, None]) ** 2).sqrt()
    probs = torch.sigmoid((radius[:, None, None] - dist) * 2)
    probs[0] = 0.2  # nothing on
    probs[1, :, :] = 0.0
    probs[1, -1, -1] = 0.9  # on only in the bottom-right corner (in the padding when there is some)
    ref = paste_masks(probs, padded, resized, original)[:, 0] > 0.5
    fast, boxes = paste_masks_in_boxes(probs, probs > 0.5, padded, resized, original)
    assert fast.shape == ref.shape and fast.dtype == torch.bool
    assert torch.equal(fast, ref)
    present = ref.flatten(1).any(1)
    assert torch.equal(boxes[present], masks_to_boxes(ref[present]) + torch.tensor([0.0, 0.0, 1.0, 1.0]))
    assert torch.all(boxes[~present] == 0)


@pytest.mark.parametrize("name", ["resnet18", "mobilenet_v3_large", "efficientnet_lite0"])
def test_fuse_conv_bn_keeps_backbone_outputs(name):
    kwargs = {"pretrained": False} if "lite" in name else {}
    backbone = build_backbone(name, **kwargs).eval()
    for module in backbone.modules():  # non-trivial statistics, so a wrong fold shows
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.2, 0.2)
    x = torch.randn(1, 3, 96, 128)
    with torch.no_grad():
        ref = backbone(x)
        fused = fuse_conv_bn(backbone)
        out = backbone(x)
    assert fused > 10
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in backbone.modules())
    for key in ref:
        assert torch.allclose(out[key], ref[key], rtol=1e-4, atol=1e-4 * float(ref[key].abs().max())), key


def test_fuse_conv_bn_refuses_training_mode():
    with pytest.raises(ValueError, match="eval mode"):
        fuse_conv_bn(build_backbone("resnet18").train())


def test_inference_config_errors():
    with pytest.raises(ConfigError, match="precision"):
        InferenceConfig(precision="fp16")
    with pytest.raises(ConfigError, match="backend"):
        InferenceConfig(backend="tensorrt")
    with pytest.raises(ConfigError, match="onnxruntime path runs fp32"):
        InferenceConfig(precision="bf16", backend="onnxruntime")
    with pytest.raises(ConfigError, match="unknown inference option"):
        InferenceConfig.from_dict({"precison": "bf16"})
    assert InferenceConfig(precision="fp32").label() == "fp32+cl+fuse/eager"
    assert InferenceConfig(backend="onnxruntime").resolved_precision() == "fp32"


# ------------------------------------------------------------------------------- paths vs reference
def test_reference_path_is_the_model_itself(demo_model, scenes, reference_outputs):
    with torch.no_grad():
        direct = demo_model([scenes[0]])[0]
    for key in ("scores", "boxes", "masks", "labels"):
        assert torch.equal(direct[key], reference_outputs[0][key]), key


def test_fp32_fused_channels_last_path_matches_reference(demo_model, scenes, reference_outputs):
    runner = prepare_inference(demo_model, InferenceConfig(precision="fp32"))
    assert runner.num_fused > 20 and runner.precision == "fp32"
    outputs = [runner([img])[0] for img in scenes]
    assert all(o["masks"].dtype == torch.bool for o in outputs if len(o["scores"]))
    ious, diffs = _compare(reference_outputs, outputs)
    assert ious.min() >= 0.99 and diffs.max() <= 1e-3
    assert set(runner.last_timing) == {"preprocess_s", "model_s", "postprocess_s"}


def test_bf16_path_matches_reference_within_tolerance(demo_model, scenes, reference_outputs):
    runner = prepare_inference(demo_model, InferenceConfig(precision="bf16"))
    assert next(runner.network.parameters()).dtype == torch.bfloat16
    outputs = [runner([img])[0] for img in scenes]
    ious, diffs = _compare(reference_outputs, outputs)
    assert np.mean(ious >= 0.9) >= 0.95 and np.median(ious) >= 0.97, ious
    assert np.mean(diffs <= 0.06) >= 0.9 and np.median(diffs) <= 0.02, diffs
    for ref, out in zip(reference_outputs, outputs):
        assert abs(int((ref["scores"] >= CONFIDENT).sum()) - int((out["scores"] >= CONFIDENT).sum())) <= 1
    assert all(o["scores"].dtype == torch.float32 for o in outputs)


def test_onnxruntime_path_matches_reference(demo_model, scenes, reference_outputs, tmp_path):
    pytest.importorskip("onnxruntime")
    runner = prepare_inference(demo_model, InferenceConfig(backend="onnxruntime", onnx_dir=str(tmp_path)))
    outputs = [runner([img])[0] for img in scenes]
    ious, diffs = _compare(reference_outputs, outputs)
    assert ious.min() >= 0.99 and diffs.max() <= 1e-3
    assert len(list(tmp_path.glob("*.onnx"))) == 1  # exported once for the one input size


def test_openvino_paths_match_reference(demo_model, scenes, reference_outputs):
    pytest.importorskip("openvino")
    runner = prepare_inference(demo_model, InferenceConfig(precision="fp32", backend="openvino"))
    ious, diffs = _compare(reference_outputs, [runner([img])[0] for img in scenes])
    assert ious.min() >= 0.99 and diffs.max() <= 1e-3
    runner = prepare_inference(demo_model, InferenceConfig(precision="bf16", backend="openvino"))
    assert runner.describe()["precision"] == "bf16"
    ious, diffs = _compare(reference_outputs, [runner([img])[0] for img in scenes])
    # the same tolerance as PyTorch's bf16 path (see the module docstring)
    assert np.mean(ious >= 0.9) >= 0.95 and np.median(ious) >= 0.97, ious
    assert np.mean(diffs <= 0.06) >= 0.9 and np.median(diffs) <= 0.02, diffs


def test_candidate_masks_in_chunks_give_the_same_detections(demo_model, scenes, monkeypatch):
    """Large frames make the candidates' soft masks a chunk at a time and remake the kept ones:
    forced here at 320x240, the same detections as keeping them all, pasted either way (a matmul
    over fewer rows may round differently in the last bit: scores to 1e-6, masks to a pixel)."""
    import pomona.models.solov2.postprocess as post

    for fast in (True, False):
        runner = prepare_inference(demo_model, InferenceConfig(fast_postprocess=fast))
        whole = [runner([img])[0] for img in scenes]
        monkeypatch.setattr(post, "CANDIDATE_BYTES", 0)
        chunked = [runner([img])[0] for img in scenes]
        monkeypatch.undo()
        assert sum(len(w["scores"]) for w in whole) > 0
        for a, b in zip(whole, chunked):
            torch.testing.assert_close(b["scores"], a["scores"], rtol=0, atol=1e-6)
            assert torch.equal(a["labels"], b["labels"])
            assert (a["boxes"] - b["boxes"]).abs().max() <= 1
            differing = (a["masks"] > 0.5) != (b["masks"] > 0.5)
            assert int(differing.flatten(1).sum(1).max()) <= 1


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_exported_outputs_from_run_network_outlive_the_next_call(demo_model, scenes, backend):
    """run_network() hands out outputs that a caller may keep while the next frame runs, and
    forward() gives what the stages give one by one."""
    pytest.importorskip(backend)
    runner = prepare_inference(demo_model, InferenceConfig(backend=backend))
    x0, sizes, originals = runner.preprocess([scenes[0]])
    x1, _, _ = runner.preprocess([scenes[1]])
    first = runner.run_network(x0)
    kept = [t.clone() for group in first[:2] for t in group] + [first[2].clone()]
    second = runner.run_network(x1)
    again = [t for group in first[:2] for t in group] + [first[2]]
    assert all(torch.equal(a, b) for a, b in zip(again, kept))
    assert not torch.equal(second[2], first[2])
    staged = runner.postprocess(runner.run_network(x0), tuple(x0.shape[-2:]), sizes, originals)[0]
    direct = runner([scenes[0]])[0]
    assert len(direct["scores"]) > 0
    assert torch.equal(direct["scores"], staged["scores"]) and torch.equal(direct["masks"], staged["masks"])
    runner([scenes[1]])  # the next frame reuses the buffers: the results already returned stay
    assert torch.equal(direct["scores"], staged["scores"]) and torch.equal(direct["masks"], staged["masks"])


def test_score_floor_drops_only_low_scores(demo_model, scenes, reference_outputs):
    floor = 0.3
    runner = prepare_inference(demo_model, InferenceConfig(precision="fp32", score_floor=floor))
    for img, ref in zip(scenes, reference_outputs):
        out = runner([img])[0]
        assert torch.all(out["scores"] >= floor)
        assert len(out["scores"]) == int((ref["scores"] >= floor).sum())


def test_generic_path_for_rcnn_baselines():
    # seeded: with random weights the 100th and 101st boxes can tie, and either path may keep either
    torch.manual_seed(0)
    model = build_model("faster_rcnn_lite0_fpn", pretrained=False, min_size=128, max_size=160).eval()
    image = torch.rand(3, 120, 160)
    with torch.no_grad():
        ref = model([image])[0]
    runner = prepare_inference(model, InferenceConfig(precision="fp32"))
    out = runner([image])[0]
    assert runner.num_fused > 10
    assert torch.allclose(out["scores"], ref["scores"], atol=1e-3) and torch.allclose(out["boxes"], ref["boxes"], atol=0.05)
    with pytest.raises(ModelError, match="only available for SOLOv2"):
        prepare_inference(model, InferenceConfig(backend="compile"))
    with pytest.raises(ModelError, match="already prepared"):
        prepare_inference(runner)


def test_predictor_on_the_fast_path_reports_it(demo_model):
    from pomona.predict import Predictor

    sample = SyntheticDataset(1, seed=78, size=(320, 240))[0]
    frame = RGBDFrame(sample.image, sample.depth, sample.intrinsics)
    fast = Predictor(demo_model, score_threshold=0.3, inference=InferenceConfig(precision="fp32"))
    plain = Predictor(demo_model, score_threshold=0.3)
    result, apples, masks = fast.predict_frame(frame)
    ref_result, _, ref_masks = plain.predict_frame(frame)
    assert result["inference"]["precision"] == "fp32" and result["inference"]["fast_postprocess"]
    assert ref_result["inference"] is None
    assert set(result["timings_ms"]) == {"preprocess", "model", "postprocess", "localize"}
    assert result["num_apples"] == ref_result["num_apples"] > 0
    assert mask_iou_matrix(masks, ref_masks).max(1).min() >= 0.99


def test_val_reports_the_path_it_used(tmp_path, capsys):
    ckpt = str(demo_checkpoint_path())
    data = ["data.val.source=synthetic", "data.val.kwargs={num: 2, seed: 91, size: [320, 240]}", "eval.flops=false"]
    assert main(["val", ckpt, *data, "--out", str(tmp_path / "ref"), "--json"]) == 0
    ref = json.loads(capsys.readouterr().out)
    assert main(["val", ckpt, *data, "--precision", "bf16", "--out", str(tmp_path / "bf16"), "--json"]) == 0
    fast = json.loads(capsys.readouterr().out)
    assert ref["inference"]["precision"] == "fp32" and not ref["inference"]["fast_postprocess"]
    assert fast["inference"]["precision"] == "bf16" and fast["inference"]["fast_postprocess"]
    written = json.loads((tmp_path / "bf16" / "metrics.json").read_text())
    assert written["inference"]["precision"] == "bf16"
    assert ref["segm"]["AP50"] > 0.05
    assert abs(fast["segm"]["AP50"] - ref["segm"]["AP50"]) <= 0.05
    assert main(["val", ckpt, *data, "--reference", "--precision", "bf16"]) == 2
    assert "--reference" in capsys.readouterr().err


def test_compile_backend_matches_reference(demo_model, scenes, reference_outputs):
    runner = prepare_inference(demo_model, InferenceConfig(precision="fp32", backend="compile"))
    assert runner.rewrites == []  # graph-breaking rewrites stay out of compiled graphs
    outputs = [runner([img])[0] for img in scenes]
    ious, diffs = _compare(reference_outputs, outputs)
    assert ious.min() >= 0.99 and diffs.max() <= 1e-3


def test_bench_cli_measures_every_stage(tmp_path, capsys, monkeypatch):
    from pomona.bench import peers

    monkeypatch.setattr(peers, "_ultralytics", lambda: None)  # as where the benchmark-only peer is absent
    out = tmp_path / "bench.json"
    code = main(["bench", "--models", "solov2_tiny", "--peers", "mask_rcnn_r50_fpn", "yolov8n-seg", "--size", "160x128",
                 "--repeats", "2", "--warmup", "1", "--detections", "5", "--memory", "160x128", "--out", str(out),
                 "--json"])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text())["rows"] == result["rows"]
    rows = {r["name"]: r for r in result["rows"]}
    tiny, rcnn, yolo = rows["solov2_tiny"], rows["mask_rcnn_r50_fpn"], rows["yolov8n-seg"]
    assert "ultralytics is not installed" in yolo["skipped"]
    for row in (tiny, rcnn):
        assert set(row["stages_ms"]) == {"preprocess", "model", "postprocess", "localize"}
        assert all(v > 0 for v in row["stages_ms"].values())
        assert row["total_ms"] == pytest.approx(sum(row["stages_ms"].values()))
        assert 0 < row["detections"] <= 5 and row["gflops"] > 0
        assert "fp32 eager" in row["forward_ms"] and row["stages_ms"]["model"] == min(row["forward_ms"].values())
        memory = row["memory_mb"]["160x128"]
        assert memory["peak_mb"] >= memory["after_build_mb"] > memory["after_import_mb"] > 50
        # measured on the row's timed path and on eager; the leaner one reported
        assert "eager" in memory["paths"] and memory["backend"] in memory["paths"]
        assert all(memory[key] <= v for v in memory["paths"].values() if isinstance(v, float)
                   for key in ["inference_peak_mb" if "inference_peak_mb" in memory else "peak_mb"])
        if "inference_peak_mb" in memory:  # (Linux) the high-water mark reset after building
            assert memory["after_build_mb"] * 0.9 <= memory["inference_peak_mb"] <= memory["peak_mb"]
    assert rcnn["params"] > 40e6
    import importlib.util  # Mask R-CNN's exported paths (pomona.bench.mask_rcnn): timed, or why not
    from pomona.bench.common import _bf16_fast

    openvino = ("bf16" if _bf16_fast() else "fp32") + "/openvino"
    for label, module in (("fp32/onnxruntime", "onnxruntime"), (openvino, "openvino")):
        if importlib.util.find_spec(module) is not None:
            assert label in rcnn["forward_ms"], rcnn["path_errors"]
        else:
            assert "not installed" in rcnn["path_errors"][label]
    assert rcnn["path"] in rcnn["forward_ms"]
    assert {p["part"] for p in tiny["profile"]} == {"backbone", "neck", "mask_branch", "head"}
    assert result["matmul_peak_gflops"]["fp32"] > 0 and result["threads"] >= 1
    fp32_target = [t for t in result["targets"] if t["target"].startswith("solov2_tiny forward")]
    assert len(fp32_target) == 1 and fp32_target[0]["ratio"] > 0
    assert main(["bench", "--models", "solov2_tiny", "--peers", "--repeats", "0"]) == 2
    assert main(["bench", "--models", "solov2_tiny", "--peers", "detr", "--memory", "--repeats", "1"]) == 2
    assert "unknown peer" in capsys.readouterr().err


@pytest.mark.parametrize("attention", ["none", "kernel", "both"])
def test_rewrites_keep_the_network_function(attention):
    import copy

    from pomona.inference.rewrite import FoldedSOLOv2Head, rewrite_solov2_network

    model = build_model("solov2_tiny", attention=attention).eval()
    for module in model.modules():  # non-trivial GroupNorm affine terms
        if isinstance(module, torch.nn.GroupNorm):
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.3, 0.3)
    network = copy.deepcopy(model.network)
    done = rewrite_solov2_network(network)
    assert isinstance(network.head, FoldedSOLOv2Head) and done
    for layout in (torch.contiguous_format, torch.channels_last):
        network.to(memory_format=layout)
        for size in ((128, 128), (96, 160)):  # the cached coordinate terms follow the input size
            x = torch.randn(1, 3, *size).contiguous(memory_format=layout)
            with torch.no_grad():
                ref, out = model.network(x), network(x)
            for a, b in zip(ref[0] + ref[1], out[0] + out[1]):
                assert torch.allclose(a, b, rtol=1e-4, atol=1e-5), (attention, layout, size)
            assert torch.allclose(ref[2], out[2], rtol=1e-4, atol=1e-5)  # the mask branch: only its layout differs


def test_conv_activation_fusion_is_exact_for_relu6_and_keeps_tf_padding():
    from pomona.inference.fusion import FusedConvAct, fuse_conv_activation

    backbone = build_backbone("efficientnet_lite0", pretrained=False).eval()
    fuse_conv_bn(backbone)
    x = torch.randn(1, 3, 97, 131)  # odd sizes: the TF "SAME" convs pad asymmetrically
    with torch.no_grad():
        ref = backbone(x)
        count = fuse_conv_activation(backbone)
        out = backbone(x)
    if count == 0:
        pytest.skip("oneDNN's fused convolution is not available in this torch build")
    assert any(isinstance(m, FusedConvAct) and type(m.conv).__name__ == "Conv2dSame" for m in backbone.modules())
    for key in ref:
        assert torch.allclose(out[key], ref[key], rtol=1e-5, atol=1e-5), key


def test_fused_conv_that_falls_back_keeps_tf_padding_once():
    """When oneDNN's fused kernel fails (it does for some bf16 convs), the fallback convolves the
    *unpadded* input: Conv2dSame pads it itself (padding it twice grew the maps by 2 px on the first
    call of every bf16 runner and broke that call's masks)."""
    from pomona.inference.fusion import FusedConvAct
    from pomona.models.efficientnet_lite import Conv2dSame

    conv = Conv2dSame(3, 4, 3, stride=2).eval()
    fused = FusedConvAct(conv, nn.ReLU6())
    calls = []

    def failing_kernel(x, *args):
        calls.append(tuple(x.shape))
        raise RuntimeError("this oneDNN build cannot run it")

    fused._kernel = failing_kernel
    x = torch.randn(1, 3, 97, 131)
    with torch.no_grad():
        ref = F.relu6(conv(x))
        out = fused(x)
        again = fused(x)
    assert calls == [(1, 3, 99, 133)]  # the kernel was tried once, on the padded input
    assert out.shape == ref.shape == (1, 4, 49, 66) and torch.equal(out, ref) and torch.equal(again, ref)


@pytest.mark.parametrize("flags,precision,backend", [
    (["--reference"], "fp32", "eager"),
    (["--precision", "fp32", "--backend", "onnxruntime"], "fp32", "onnxruntime"),
    (["--backend", "openvino"], None, "openvino"),
])
def test_cli_predict_runs_and_reports_the_path(tmp_path, capsys, flags, precision, backend):
    from pomona.data.synthetic import write_synthetic

    pytest.importorskip({"onnxruntime": "onnxruntime", "openvino": "openvino"}.get(backend, "torch"))
    write_synthetic(tmp_path / "scenes", num=1, seed=93, size=(320, 240))
    data = tmp_path / "scenes" / "annotations.json"
    out = tmp_path / "out"
    code = main(["predict", "--model", str(demo_checkpoint_path()), str(data), "--out", str(out), "--no-overlay",
                 *flags])
    assert code == 0
    results = [json.loads(p.read_text()) for p in out.glob("*.json") if p.name != "summary.json"]
    results = [r for r in results if r.get("schema") == "pomona.picking/1"]
    assert len(results) == 1 and results[0]["num_apples"] > 0
    path = results[0]["inference"]
    assert path["backend"] == backend and path["fast_postprocess"] == (flags != ["--reference"])
    if precision:
        assert path["precision"] == precision


def test_preprocess_is_the_transforms_batch_and_shrinks_frames_before_normalising(monkeypatch):
    model = build_model("solov2_edge_p34_slim", pretrained=False, min_size=480, max_size=640).eval()
    runner = prepare_inference(model, InferenceConfig(backend="openvino"))
    gen = torch.Generator().manual_seed(0)
    for shapes in ([(480, 640)], [(480, 640), (480, 600)], [(470, 630)], [(240, 320)]):  # kept or enlarged
        images = [torch.rand(3, h, w, generator=gen) for h, w in shapes]
        expected, _ = model.transform(images)
        x, sizes, originals = runner.preprocess(images)
        assert torch.equal(x, expected.tensors), shapes  # bit for bit, resized or not
        assert sizes == [tuple(s) for s in expected.image_sizes] and originals == shapes
    for shapes in ([(960, 1280)], [(720, 1280)], [(600, 900), (480, 640)], [(1080, 1920), (700, 1000)]):  # shrunk
        images = [torch.rand(3, h, w, generator=gen) for h, w in shapes]
        expected, _ = model.transform(images)
        with monkeypatch.context() as m:  # resized first, then normalised: not the transform's normalise-then-resize
            m.setattr(runner.transform, "normalize", lambda image: pytest.fail("the transform ran"))
            x, sizes, originals = runner.preprocess(images)
        assert x.shape == expected.tensors.shape and sizes == [tuple(s) for s in expected.image_sizes], shapes
        assert originals == shapes
        # the same numbers to float rounding (normalised values span about -2.1..2.6), the padding zero
        assert float((x - expected.tensors).abs().max()) < 1e-5, shapes
        assert bool((expected.tensors == 0).eq(x == 0).all())


def test_eager_cpu_runner_computes_the_wide_blocks_of_large_frames_in_groups_with_the_same_numbers():
    from pomona.inference.fusion import FusedConvAct
    from pomona.models.channel_groups import ChannelGroupedMBConv

    torch.manual_seed(0)
    model = build_model("solov2_edge_p34_slim", pretrained=False, min_size=720, max_size=1280).eval()
    runner = prepare_inference(model, InferenceConfig(precision="fp32"))
    grouped = [m for m in runner.network.modules() if isinstance(m, ChannelGroupedMBConv)]
    assert len(grouped) == 3 and any("channel groups" in r for r in runner.describe()["rewrites"])
    if any(isinstance(m, FusedConvAct) for m in runner.network.modules()):  # the groups' convs are fused too
        assert all(isinstance(m.expand[0][0], FusedConvAct) for m in grouped)
    whole_calls = []
    hooks = [m.whole.register_forward_hook(lambda *a: whole_calls.append(1)) for m in grouped]
    try:
        # fp32 wide tensors: 33-88 MB at 1280x720 (in groups), 2.8-7.4 MB at 320x240 (each block whole)
        for size, wholes in [((720, 1280), 0), ((240, 320), 3)]:
            x = torch.randn(1, 3, *size).contiguous(memory_format=torch.channels_last)
            whole_calls.clear()
            out = runner.run_network(x)
            assert len(whole_calls) == wholes, size
            with torch.no_grad():
                ref = model.network(x.contiguous())
            for a, b in zip([*ref[0], *ref[1], ref[2]], [*out[0], *out[1], out[2]]):
                torch.testing.assert_close(b.float(), a, atol=2e-4, rtol=1e-4)
    finally:
        for hook in hooks:
            hook.remove()
