"""The node's parameters: one table for the command line, ROS private parameters and launch files.

Each parameter can be given as a flag (``--color-topic /cam/color``), as a ROS private
parameter (``_color_topic:=/cam/color`` on the command line, ``<param name="color_topic" ...>``
in a launch file) or left at its default; a flag wins over a parameter, a parameter over the
default. :func:`build_process` turns the resolved values into the per-frame function (loading
the model) and the :class:`~pomona.ros.core.NodeConfig`.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any, Callable, Dict, Optional, Tuple

from pomona.errors import ConfigError
from pomona.ros.core import DEFAULT_SLOP_S, REALSENSE_TOPICS, NodeConfig

__all__ = ["Param", "PARAMS", "add_flags", "resolve", "node_config", "localize_config", "build_process"]


@dataclasses.dataclass(frozen=True)
class Param:
    name: str
    default: Any
    kind: type
    help: str
    choices: Optional[Tuple[str, ...]] = None


PARAMS: Tuple[Param, ...] = (
    Param("color_topic", REALSENSE_TOPICS["color_topic"], str, "colour sensor_msgs/Image topic"),
    Param("depth_topic", REALSENSE_TOPICS["depth_topic"], str, "depth Image topic, aligned to colour (16UC1 or 32FC1)"),
    Param("info_topic", REALSENSE_TOPICS["info_topic"], str, "CameraInfo topic of the colour camera"),
    Param("slop", DEFAULT_SLOP_S, float, "largest colour-depth stamp difference of a synchronised pair, seconds"),
    Param("queue_size", 10, int, "messages per topic the synchroniser keeps while pairing"),
    Param("depth_scale", 0.001, float, "metres per unit of 16-bit depth (RealSense driver: 0.001)"),
    Param("stall_timeout", 2.0, float, "seconds without a frame before the log says the camera stopped"),
    Param("overlay", True, bool, "publish the overlay image (drawn only while subscribed)"),
    Param("overlay_panel", True, bool, "the overlay with its side panel (legend, one row per apple)"),
    Param("output_ns", "~", str, "namespace of the output topics ('~': the node's own)"),
    Param("model", "builtin", str, "checkpoint written by `pomona train`, or 'builtin' (the shipped model)"),
    Param("input_size", "", str, "network input size N or WxH (default: the model's own)"),
    Param("score_threshold", -1.0, float, "drop detections below (default: the checkpoint's stored threshold)"),
    Param("device", "cpu", str, "torch device"),
    Param("threads", 0, int, "CPU threads for the model (0: torch's default, one per core)"),
    Param("precision", "auto", str, "auto (bf16 where the CPU has it), fp32 or bf16", ("auto", "fp32", "bf16")),
    Param("backend", "eager", str, "inference backend", ("eager", "compile", "onnxruntime", "openvino")),
    Param("reference", False, bool, "plain fp32 eager (what the fast paths are checked against)"),
    # localization: the defaults of pomona.localize.LocalizeConfig, as `pomona predict` uses them
    Param("method", "robust", str, "depth read-out", ("paper", "robust")),
    Param("approach", "ray", str, "approach direction", ("ray", "normal")),
    Param("size_estimator", "", str, "fruit-size estimator (silhouette, circle, cone, free, naive; default: the method's)"),
    Param("sphere_fit", False, bool, "fit a sphere for fruit centre and diameter"),
    Param("sphere_model", "cone", str, "sphere fit model", ("cone", "free")),
    Param("iou_threshold", 0.5, float, "mask/circle IoU of a pickable apple"),
    Param("min_depth", 0.0, float, "metres; nearer apples are out_of_range (0: no bound)"),
    Param("max_depth", 0.0, float, "metres; farther apples are out_of_range (0: no bound)"),
    Param("min_area", 100, int, "pixels; smaller masks are too_small"),
    Param("min_pick_score", -1.0, float, "detections below are low_score, not pickable (default: none)"),
)
_BY_NAME = {p.name: p for p in PARAMS}


def add_flags(parser: argparse.ArgumentParser) -> None:
    """One ``--flag`` per parameter (default None, so an unset flag lets a ROS parameter speak)."""
    for p in PARAMS:
        flag = "--" + p.name.replace("_", "-")
        if p.kind is bool:
            parser.add_argument(flag, dest=p.name, action=argparse.BooleanOptionalAction, default=None,
                                help=f"{p.help} (default {'on' if p.default else 'off'})")
        else:
            shown = "the model's / checkpoint's" if p.name in ("input_size", "score_threshold") else p.default
            parser.add_argument(flag, dest=p.name, type=p.kind, default=None, choices=p.choices,
                                metavar=None if p.choices else p.name.split("_")[-1].upper(),
                                help=f"{p.help} (default {shown})")


def resolve(given: Dict[str, Any], get_param: Optional[Callable[[str, Any], Any]] = None) -> Dict[str, Any]:
    """Flag value, else ROS private parameter (``get_param(name, default)``), else default; typed.

    Raises:
        ConfigError: a parameter of the wrong type or not among its choices, naming it.
    """
    out: Dict[str, Any] = {}
    for p in PARAMS:
        value = given.get(p.name)
        if value is None:
            value = p.default if get_param is None else get_param(p.name, p.default)
        out[p.name] = _typed(p, value)
    return out


def _typed(p: Param, value: Any) -> Any:
    where = f"~{p.name}"
    if p.kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"expected true or false, got {value!r}", where)
    if p.kind is int and (isinstance(value, bool) or not isinstance(value, (int, str))):
        raise ConfigError(f"expected a whole number, got {value!r}", where)
    try:
        typed = p.kind(value)
    except (TypeError, ValueError):
        raise ConfigError(f"expected a {p.kind.__name__}, got {value!r}", where) from None
    if p.choices and typed not in p.choices:
        raise ConfigError(f"expected one of {', '.join(p.choices)}, got {typed!r}", where)
    return typed


def node_config(values: Dict[str, Any]) -> NodeConfig:
    """The :class:`NodeConfig` of resolved values."""
    return NodeConfig(color_topic=values["color_topic"], depth_topic=values["depth_topic"],
                      info_topic=values["info_topic"], slop_s=values["slop"], sync_queue_size=values["queue_size"],
                      depth_scale=values["depth_scale"], stall_timeout_s=values["stall_timeout"],
                      overlay=values["overlay"], overlay_panel=values["overlay_panel"],
                      output_ns=values["output_ns"])


def localize_config(values: Dict[str, Any]):
    """The :class:`~pomona.localize.LocalizeConfig` of resolved values (0 / -1 / '' mean "none")."""
    from pomona.localize import LocalizeConfig

    return LocalizeConfig(method=values["method"], approach=values["approach"],
                          size_estimator=values["size_estimator"] or None, sphere_fit=values["sphere_fit"],
                          sphere_model=values["sphere_model"], iou_threshold=values["iou_threshold"],
                          min_depth_m=values["min_depth"] if values["min_depth"] > 0 else None,
                          max_depth_m=values["max_depth"] if values["max_depth"] > 0 else None,
                          min_area_px=values["min_area"],
                          min_score=values["min_pick_score"] if values["min_pick_score"] >= 0 else None)


def build_process(values: Dict[str, Any]) -> Callable[[Any], Any]:
    """Load the model the values name and return the per-frame function: the one frame pipeline
    over it, as ``pomona predict`` runs it (:func:`pomona.ros.core.pipeline_process`)."""
    from pomona.engine.input_size import parse_input_size
    from pomona.inference import REFERENCE, InferenceConfig
    from pomona.pipeline import load_predictor
    from pomona.ros.core import pipeline_process

    if values["reference"] and (values["precision"] != "auto" or values["backend"] != "eager"):
        raise ConfigError("reference runs plain fp32 eager; drop precision/backend", "~reference")
    inference = REFERENCE if values["reference"] else InferenceConfig(precision=values["precision"],
                                                                      backend=values["backend"])
    threshold = values["score_threshold"]
    if threshold > 1:
        raise ConfigError(f"score_threshold must lie in [0, 1], got {threshold}", "~score_threshold")
    if values["threads"] < 0:
        raise ConfigError(f"threads must be >= 0, got {values['threads']}", "~threads")
    if values["threads"]:
        import torch

        torch.set_num_threads(values["threads"])
    size = parse_input_size(values["input_size"]) if values["input_size"] else None
    config = localize_config(values)
    predictor = load_predictor(values["model"], device=values["device"], input_size=size,
                               score_threshold=None if threshold < 0 else threshold, localize_config=config,
                               inference=inference, input_size_source="input_size" if size else None)
    return pipeline_process(predictor, config)
