"""EvalSettings: the one typed reader of a config's ``eval`` section."""

import inspect

import pytest

from pomona.engine.config import DEFAULTS, EvalSettings, load_config
from pomona.errors import ConfigError

# The eval section's defaults as pomona val, a training run's final evaluation and the experiments
# read them before the section had a typed reader (the schema's old literal values).
_PREVIOUS_DEFAULTS = {"checkpoint": None, "iou_threshold": 0.5, "score_threshold": None, "mask_threshold": 0.5,
                      "batch_size": 1, "max_overlays": 4, "flops": True, "fps_warmup": 1, "limit": None}


def test_defaults_are_the_previous_ones_and_the_schemas():
    settings = EvalSettings.from_config({})
    assert {k: getattr(settings, k) for k in _PREVIOUS_DEFAULTS} == _PREVIOUS_DEFAULTS
    assert DEFAULTS["eval"] == _PREVIOUS_DEFAULTS
    assert EvalSettings.from_config(load_config(None)) == settings


def test_evaluate_kwargs_name_evaluates_keywords_with_its_defaults():
    from pomona.engine.evaluate import evaluate

    parameters = inspect.signature(evaluate).parameters
    kwargs = EvalSettings().evaluate_kwargs()
    assert {k: parameters[k].default for k in kwargs} == kwargs


def test_values_come_from_the_config_and_its_overrides():
    config = load_config(None, ["eval.limit=3", "eval.score_threshold=0.4", "eval.flops=false"])
    settings = EvalSettings.from_config(config)
    assert (settings.limit, settings.score_threshold, settings.flops) == (3, 0.4, False)
    assert settings.evaluate_kwargs()["score_threshold"] == 0.4


@pytest.mark.parametrize("section, key", [
    ({"iou_thresh": 0.5}, "eval.iou_thresh"),
    ({"flops": "yes"}, "eval.flops"),
    ({"batch_size": 2.5}, "eval.batch_size"),
    ({"limit": True}, "eval.limit"),
    ({"mask_threshold": 1.5}, "eval.mask_threshold"),
    ({"max_overlays": -1}, "eval.max_overlays"),
])
def test_bad_keys_and_values_name_the_key(section, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        EvalSettings.from_config({"eval": section}, "run.yaml")


def test_unknown_key_suggests_the_close_one(tmp_path):
    with pytest.raises(ConfigError, match=r"eval\.iou_thresh.*iou_threshold"):
        EvalSettings.from_config({"eval": {"iou_thresh": 0.5}})
    path = tmp_path / "run.yaml"
    path.write_text("eval:\n  flop: false\n")
    with pytest.raises(ConfigError, match=r"eval\.flop") as info:
        load_config(path)
    assert "run.yaml" in str(info.value)
