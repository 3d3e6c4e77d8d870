"""Which keyword arguments a registered model builder accepts, read off the signatures.

A builder's named keyword parameters are accepted. A builder that also takes ``**kwargs`` passes
them on; :func:`_forwards` states to what (the SOLOv2 builders to ``build_solov2`` and on to
``SOLOv2``, the R-CNN builders to torchvision's ``FasterRCNN`` / ``MaskRCNN`` and on to its
transform), and the accepted keys are the union of the named parameters along that chain. So
``model.kwargs`` of a config, or the ``model_kwargs`` stored in a checkpoint, can be checked
before anything is built: a misspelt key is named with the builder and the keys it accepts,
instead of a ``TypeError`` from deep inside a constructor.

Parameters a callable requires positionally (``backbone``, ``network``) are not accepted: the
forwarding callable supplies them.
"""

from __future__ import annotations

import difflib
import functools
import inspect
from typing import Any, Callable, Dict, FrozenSet, Mapping, Optional, Tuple

from pomona.errors import ConfigError

__all__ = ["accepted_kwargs", "unknown_kwargs", "check_model_kwargs"]

Target = Callable[..., Any]


@functools.lru_cache(maxsize=1)
def _forwards() -> Tuple[Dict[Any, Tuple[Target, ...]], Dict[str, Target]]:
    """Where the ``**kwargs`` of a callable go: (callable -> receivers, builder module -> receiver
    of every builder defined in that module)."""
    from torchvision.models.detection import FasterRCNN, MaskRCNN
    from torchvision.models.detection.transform import GeneralizedRCNNTransform

    from pomona.models import efficientnet_lite, mask_scoring_rcnn, rcnn
    from pomona.models.solov2 import builders as solov2_builders
    from pomona.models.solov2.edge import build_solov2_edge
    from pomona.models.solov2.model import SOLOv2, build_solov2
    from pomona.models.yolact import builders as yolact_builders
    from pomona.models.yolact.losses import LossConfig
    from pomona.models.yolact.model import YOLACT, build_yolact

    by_callable: Dict[Any, Tuple[Target, ...]] = {
        solov2_builders._build: (build_solov2,),
        build_solov2: (SOLOv2,),
        **dict.fromkeys((solov2_builders.solov2_edge_p34, solov2_builders.solov2_edge_p34_att,
                         solov2_builders.solov2_edge_p345, solov2_builders.solov2_edge_p34_slim),
                        (solov2_builders._build_edge,)),
        solov2_builders._build_edge: (build_solov2_edge,),
        build_solov2_edge: (SOLOv2,),
        yolact_builders._build: (build_yolact,),
        build_yolact: (YOLACT,),
        YOLACT: (LossConfig,),
        efficientnet_lite._solov2_on_lite: (build_solov2,),
        efficientnet_lite.solov2_lite0_att: (efficientnet_lite._solov2_on_lite,),
        efficientnet_lite.solov2_lite2_att: (efficientnet_lite._solov2_on_lite,),
        efficientnet_lite.faster_rcnn_lite0_fpn: (FasterRCNN,),
        rcnn.faster_rcnn_zf: (rcnn._single_map_faster_rcnn,),
        rcnn.faster_rcnn_vgg16: (rcnn._single_map_faster_rcnn,),
        rcnn._single_map_faster_rcnn: (FasterRCNN,),
        rcnn.faster_rcnn_r50_fpn: (FasterRCNN,),
        rcnn.mask_rcnn_r50_fpn: (MaskRCNN,),
        mask_scoring_rcnn.mask_scoring_rcnn_r50_fpn: (MaskRCNN,),
        mask_scoring_rcnn.mask_scoring_rcnn_tiny: (MaskRCNN,),
        MaskRCNN: (FasterRCNN,),
        FasterRCNN: (GeneralizedRCNNTransform,),
        GeneralizedRCNNTransform: (),  # its **kwargs hold torchvision-internal switches only
    }
    # Every builder of these modules hands its **kwargs to the module's _build (new builders included).
    by_module = {solov2_builders.__name__: solov2_builders._build, yolact_builders.__name__: yolact_builders._build}
    return by_callable, by_module


def _receivers(fn: Target) -> Optional[Tuple[Target, ...]]:
    by_callable, by_module = _forwards()
    if fn in by_callable:
        return by_callable[fn]
    if getattr(fn, "__module__", None) in by_module and fn is not by_module[fn.__module__]:
        return (by_module[fn.__module__],)
    return None


def _named(fn: Target) -> Tuple[FrozenSet[str], bool]:
    """The keyword names ``fn`` accepts itself, and whether it also takes ``**kwargs``."""
    names, var_kw = set(), False
    for parameter in inspect.signature(fn).parameters.values():
        if parameter.kind is parameter.VAR_KEYWORD:
            var_kw = True
        elif parameter.kind is parameter.KEYWORD_ONLY or (
                parameter.kind is parameter.POSITIONAL_OR_KEYWORD and parameter.default is not parameter.empty):
            names.add(parameter.name)
    return frozenset(names), var_kw


def _accepted(fn: Target, seen: Tuple[Any, ...] = ()) -> Optional[FrozenSet[str]]:
    if fn in seen:
        return frozenset()
    names, var_kw = _named(fn)
    if not var_kw:
        return names
    receivers = _receivers(fn)
    if receivers is None:
        return None  # **kwargs to somewhere unstated: cannot check
    out = set(names)
    for receiver in receivers:
        more = _accepted(receiver, (*seen, fn))
        if more is None:
            return None
        out |= more
    return frozenset(out)


def accepted_kwargs(name: str) -> Optional[FrozenSet[str]]:
    """The keyword arguments builder ``name`` accepts; None where it takes ``**kwargs`` whose
    receiver is not stated (then nothing can be checked before building)."""
    from pomona.models.registry import get_builder

    return _accepted(get_builder(name))


def unknown_kwargs(name: str, kwargs: Mapping[str, Any]) -> Tuple[str, ...]:
    """The keys of ``kwargs`` builder ``name`` does not accept (none where it cannot be checked)."""
    accepted = accepted_kwargs(name)
    if accepted is None:
        return ()
    return tuple(k for k in kwargs if k not in accepted)


def check_model_kwargs(name: str, kwargs: Mapping[str, Any], key: str = "model.kwargs", source: Any = None) -> None:
    """Raise a :class:`~pomona.errors.ConfigError` naming the first key of ``kwargs`` that builder
    ``name`` does not accept, the builder and the keys it accepts.

    ``key`` is how the mapping is addressed in the message (``model.kwargs`` of a config,
    ``model_kwargs`` of a checkpoint); ``source`` the file it came from.
    """
    unknown = unknown_kwargs(name, kwargs)
    if not unknown:
        return
    accepted = sorted(accepted_kwargs(name) or ())
    close = difflib.get_close_matches(unknown[0], accepted, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise ConfigError(f"unknown key {key}.{unknown[0]}{hint}: model builder {name!r} accepts "
                f"{', '.join(accepted)}", source)

