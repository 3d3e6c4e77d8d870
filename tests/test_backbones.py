"""The backbone contract: named features with channels and strides, weights from a local file."""

from __future__ import annotations

import logging

import pytest
import torch
import torchvision

from pomona.errors import CheckpointError, ModelError
from pomona.models.backbones import FeatureSpec, build_backbone, list_backbones

torch.set_num_threads(2)


@pytest.mark.parametrize("name,channels", [
    ("resnet18", [64, 128, 256, 512]),
    ("mobilenet_v3_large", [24, 40, 112, 960]),
    ("tiny_convnet", [32, 48, 64, 96]),
])
def test_output_shape_matches_the_features(name, channels):
    backbone = build_backbone(name).eval()
    shape = backbone.output_shape()
    assert list(shape) == ["c2", "c3", "c4", "c5"]
    assert [s.channels for s in shape.values()] == channels
    assert [s.stride for s in shape.values()] == [4, 8, 16, 32]
    with torch.no_grad():
        feats = backbone(torch.zeros(1, 3, 96, 160))
    for (name_, feat), spec in zip(feats.items(), shape.values()):
        assert feat.shape[1:] == (spec.channels, 96 // spec.stride, 160 // spec.stride), name_
    assert backbone.size_divisibility == 32
    assert len(backbone.pixel_mean) == 3 and len(backbone.pixel_std) == 3


def test_efficientnet_v2_s_uses_all_of_torchvision_features():
    backbone = build_backbone("efficientnet_v2_s")
    reference = torchvision.models.efficientnet_v2_s(weights=None).features
    assert sum(p.numel() for p in backbone.parameters()) == sum(p.numel() for p in reference.parameters())
    assert backbone.output_shape()["c5"] == FeatureSpec(1280, 32)


def test_random_init_says_so_once(caplog):
    with caplog.at_level(logging.WARNING, logger="pomona.models"):
        build_backbone("resnet18")
    lines = [r for r in caplog.records if "random initialisation" in r.getMessage()]
    assert len(lines) == 1 and "resnet18" in lines[0].getMessage()


def test_weights_load_from_a_local_state_dict(tmp_path):
    reference = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(reference.state_dict(), path)  # the full classifier, fc included
    backbone = build_backbone("resnet18", weights_path=path)
    torch.testing.assert_close(backbone.body[0][0].weight, reference.conv1.weight)
    torch.testing.assert_close(backbone.body[4][1].conv2.weight, reference.layer4[1].conv2.weight)


def test_bad_weight_files_name_the_file(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        build_backbone("resnet18", weights_path=tmp_path / "none.pth")
    wrong = tmp_path / "wrong.pth"
    torch.save(torchvision.models.resnet34(weights=None).state_dict(), wrong)
    with pytest.raises(CheckpointError, match="wrong.pth.*do not fit"):
        build_backbone("resnet18", weights_path=wrong)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="garbage.pth"):
        build_backbone("resnet18", weights_path=garbage)


def test_norm_eval_keeps_batchnorm_in_eval_mode_while_training():
    backbone = build_backbone("resnet18").train()
    bns = [m for m in backbone.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert bns and not any(bn.training for bn in bns)
    assert backbone.training
    free = build_backbone("resnet18", norm_eval=False).train()
    assert all(m.training for m in free.modules() if isinstance(m, torch.nn.BatchNorm2d))


def test_frozen_stages_freeze_the_stem_and_first_stage_of_resnet50():
    backbone = build_backbone("resnet50")  # mmdetection's SOLOv2 default: frozen_stages=1
    frozen = [not p.requires_grad for p in backbone.body[0].parameters()] + [
        not p.requires_grad for p in backbone.body[1].parameters()]
    assert all(frozen)
    assert all(p.requires_grad for p in backbone.body[2].parameters())


def test_unknown_backbone_lists_the_known_ones():
    with pytest.raises(ModelError, match="resnet50"):
        build_backbone("vgg99")
    assert {"resnet50", "resnet18", "efficientnet_v2_s", "mobilenet_v3_large"} <= set(list_backbones())
