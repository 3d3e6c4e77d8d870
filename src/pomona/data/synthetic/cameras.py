"""Camera presets for the generator: colour intrinsics (depth registered to colour) and depth behaviour.

The intrinsics are typical factory values of each device at its usual colour resolution; a real
unit differs by a few pixels. Depth figures follow the makers' data sheets:

==============  ============  ==============================================  ============
preset          default size  depth                                           range (m)
==============  ============  ==============================================  ============
realsense-d435  640x480       active stereo, RMS error grows with z^2         0.2 - 6.0
realsense-l515  1280x720      lidar, nearly constant error                    0.25 - 9.0
kinect-v2       1920x1080     time of flight; registered depth lacks the      0.5 - 4.5
                              image's left/right edges (narrower depth FoV)
azure-kinect    1280x720      time of flight (NFOV unbinned)                  0.5 - 3.86
==============  ============  ==============================================  ============
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Dict, Optional, Tuple

from pomona.camera import Intrinsics
from pomona.errors import CameraError, ConfigError

__all__ = ["CameraPreset", "CAMERA_PRESETS", "resolve_camera", "parse_size"]


@dataclasses.dataclass(frozen=True)
class CameraPreset:
    """A device: intrinsics and the parameters of its depth model.

    Attributes:
        name: preset name (or the intrinsics file for custom cameras).
        intrinsics: of the colour camera at the chosen size.
        min_range, max_range: metres; depth outside reads 0.
        noise_a, noise_b: depth noise sigma = a + b z^2 (metres).
        side_border: fraction of the width without depth on each side (Kinect V2 registration).
        kind: ``stereo``, ``lidar`` or ``tof`` (for reports).
    """

    name: str
    intrinsics: Intrinsics
    min_range: float
    max_range: float
    noise_a: float
    noise_b: float
    side_border: float = 0.0
    kind: str = "stereo"


_PRESETS: Dict[str, CameraPreset] = {
    "realsense-d435": CameraPreset(
        "realsense-d435", Intrinsics(640, 480, 615.4, 615.6, 322.5, 238.8), 0.2, 6.0, 0.0008, 0.0035, 0.0, "stereo"),
    "realsense-l515": CameraPreset(
        "realsense-l515", Intrinsics(1280, 720, 906.5, 906.7, 648.2, 362.0), 0.25, 9.0, 0.0015, 0.0004, 0.0,
        "lidar"),
    "kinect-v2": CameraPreset(
        "kinect-v2", Intrinsics(1920, 1080, 1081.37, 1081.37, 959.5, 539.5), 0.5, 4.5, 0.0015, 0.0012, 0.1,
        "tof"),
    "azure-kinect": CameraPreset(
        "azure-kinect", Intrinsics(1280, 720, 611.4, 611.3, 638.1, 366.9), 0.5, 3.86, 0.0012, 0.0008, 0.0, "tof"),
}
#: Preset names -> :class:`CameraPreset` at the default size.
CAMERA_PRESETS = dict(_PRESETS)


def parse_size(text: str) -> Tuple[int, int]:
    """``"640x480"`` -> ``(640, 480)``."""
    try:
        w, h = (int(p) for p in str(text).lower().split("x"))
    except ValueError:
        raise ConfigError(f"image size must look like 640x480, got {text!r}", "--size") from None
    if w < 16 or h < 16 or w > 8192 or h > 8192:
        raise ConfigError(f"image size must be between 16 and 8192 pixels per side, got {text!r}", "--size")
    return w, h


def resolve_camera(camera: "str | os.PathLike[str] | Intrinsics | CameraPreset" = "realsense-d435",
                   size: Optional[Tuple[int, int] | str] = None) -> CameraPreset:
    """A preset by name, an intrinsics JSON path, or intrinsics, optionally rescaled to ``size``.

    Custom intrinsics get the D435's depth behaviour (stereo noise, 0.2-6 m).
    """
    if isinstance(camera, CameraPreset):
        preset = camera
    elif isinstance(camera, Intrinsics):
        preset = dataclasses.replace(_PRESETS["realsense-d435"], name="custom", intrinsics=camera)
    elif str(camera) in _PRESETS:
        preset = _PRESETS[str(camera)]
    elif str(camera).endswith(".json") or Path(camera).exists():
        intrinsics = Intrinsics.load(camera)
        preset = dataclasses.replace(_PRESETS["realsense-d435"], name=os.fspath(camera), intrinsics=intrinsics)
    else:
        raise CameraError(f"unknown camera; expected one of {sorted(_PRESETS)} or an intrinsics .json file", camera)
    if size is not None:
        w, h = parse_size(size) if isinstance(size, str) else (int(size[0]), int(size[1]))
        if (w, h) != preset.intrinsics.size:
            preset = dataclasses.replace(preset, intrinsics=preset.intrinsics.scaled(w, h))
    return preset
