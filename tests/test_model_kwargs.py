"""model.kwargs checked against the builders' signatures: every shipped config, a misspelt key, a stale checkpoint."""

import inspect
from pathlib import Path

import pytest
import torch
import yaml

from pomona.engine.config import _read_yaml, load_config
from pomona.errors import CheckpointError, ConfigError
from pomona.models import build_model, list_models
from pomona.models.builder_kwargs import accepted_kwargs, check_model_kwargs, unknown_kwargs

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _placeholder_paths(path: Path) -> list:
    """Overrides giving folder datasets a path (nothing is read: only the model section is checked)."""
    raw = _read_yaml(path.resolve(), [])
    data = raw.get("data") or {}
    return [f"data.{split}.path=placeholder.json" for split in ("train", "val")
            if (data.get(split) or {}).get("source") == "folder" and not data[split].get("path")]


def _shipped_model_sections():
    from pomona.experiments.tables import load_experiment, row_config

    for path in sorted(CONFIGS.rglob("*.yaml")):
        if path.parent.name == "experiments":
            base = (path.parent / yaml.safe_load(path.read_text())["base_config"]).resolve()
            spec = load_experiment(path, _placeholder_paths(base))
            for row in spec["rows"]:
                yield f"{path.name}: {row.name}", row_config(spec["base"], row)["model"]
        else:
            yield path.name, load_config(path, _placeholder_paths(path))["model"]


def test_every_shipped_config_names_only_keys_its_builder_accepts():
    checked = 0
    for where, model in _shipped_model_sections():
        if not model["name"]:
            continue
        kwargs = {"num_classes": model["num_classes"], **model["kwargs"]}
        assert unknown_kwargs(model["name"], kwargs) == (), where
        checked += 1
    assert checked >= 30  # the top-level configs and every experiment row


def test_every_builder_states_where_its_kwargs_go():
    # A builder taking **kwargs must say where they go (pomona.models.builder_kwargs), else nothing is checked.
    for name in list_models():
        accepted = accepted_kwargs(name)
        assert accepted is not None, f"{name}: **kwargs with no stated receiver"
        assert "num_classes" in accepted and "self" not in accepted, name


def test_accepted_keys_follow_the_forwarding_chain():
    from torchvision.models.detection import MaskRCNN

    from pomona.models.solov2.model import SOLOv2, build_solov2

    solov2 = accepted_kwargs("solov2_tiny")
    assert {"fpn_channels", "num_grids", "min_size"} <= solov2  # build_solov2's
    assert {"scale_ranges", "test_cfg", "dice_weight"} <= solov2  # SOLOv2's, through build_solov2's **kwargs
    assert {"backbone", "network", "transform"}.isdisjoint(solov2)  # supplied by the builders
    own = {p for p in inspect.signature(build_solov2).parameters if p not in ("backbone", "kwargs")}
    assert own <= solov2 and set(inspect.signature(SOLOv2).parameters) - {"network", "transform"} <= solov2
    mask_rcnn = accepted_kwargs("mask_rcnn_r50_fpn")
    assert {"box_score_thresh", "mask_head", "size_divisible", "trainable_backbone_layers"} <= mask_rcnn
    assert set(inspect.signature(MaskRCNN).parameters) - {"backbone", "kwargs"} <= mask_rcnn
    assert {"anchor_sizes", "negpos_ratio", "mask_weight"} <= accepted_kwargs("yolact_tiny")  # YOLACT's, LossConfig's


def test_a_misspelt_key_names_the_key_the_builder_and_the_accepted_keys():
    with pytest.raises(ConfigError) as info:
        check_model_kwargs("solov2_tiny", {"num_classes": 1, "min_sise": 96})
    message = str(info.value)
    assert "model.kwargs.min_sise" in message and "'solov2_tiny'" in message
    assert "did you mean 'min_size'" in message and "fpn_channels" in message and "scale_ranges" in message


def test_training_config_with_an_unknown_key_fails_before_building(tmp_path):
    from pomona.engine.train import build_model_from_config

    config = load_config(CONFIGS / "tiny_smoke.yaml", ["model.kwargs.head_conv=3"])
    with pytest.raises(ConfigError, match=r"model\.kwargs\.head_conv \(did you mean 'head_convs'\?\)"):
        build_model_from_config(config)


def test_checkpoint_with_a_no_longer_accepted_key_is_a_checkpoint_error(tmp_path):
    from pomona.engine.checkpoint import load_model, save_checkpoint

    torch.manual_seed(0)
    model = build_model("solov2_tiny")
    path = save_checkpoint(tmp_path / "old.pt", model, model_name="solov2_tiny",
                           model_kwargs={"num_classes": 1, "retired_option": 2})
    with pytest.raises(CheckpointError) as info:
        load_model(path)
    message = str(info.value)
    assert "old.pt" in message and "model_kwargs.retired_option" in message and "'solov2_tiny'" in message
    assert "TypeError" not in message
