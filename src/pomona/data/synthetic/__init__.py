"""The synthetic RGB-D orchard: pomona's built-in data, with exact 3D ground truth.

Scenes of a fruiting-wall row (apples, leaves, branches, trellis wires) with the next row behind,
ray cast exactly so that colour, depth, visible and amodal masks and 3D truth agree::

    from pomona.data.synthetic import generate_scene, SyntheticDataset, write_synthetic
    sample = generate_scene(0, seed=0, camera="realsense-d435")
    dataset = SyntheticDataset(100, seed=0, camera="azure-kinect", size=(640, 360), preset="hard-occlusion")
    write_synthetic("synth/", num=50, seed=1, camera="kinect-v2", preview=True)

Modules: :mod:`.scene` (sampling), :mod:`.render` (ray casting), :mod:`.shading` (materials and light),
:mod:`.sensor` (depth model), :mod:`.cameras` (presets), :mod:`.truth` (per-apple truth and the
paper's pickability rule), :mod:`.dataset` (Sample / Dataset / files), :mod:`.preview`.
"""

from pomona.data.synthetic.cameras import CAMERA_PRESETS, CameraPreset, parse_size, resolve_camera
from pomona.data.synthetic.dataset import (
    CATEGORIES,
    SyntheticConfig,
    SyntheticDataset,
    SyntheticOrchard,
    generate_scene,
    write_synthetic,
)
from pomona.data.synthetic.scene import SCENE_PRESETS, SceneConfig, scene_config
from pomona.data.synthetic.sensor import SensorModel
from pomona.data.synthetic.truth import OCCLUDER_TYPES, paper_pickable

__all__ = [
    "CAMERA_PRESETS",
    "CameraPreset",
    "parse_size",
    "resolve_camera",
    "CATEGORIES",
    "SyntheticConfig",
    "SyntheticDataset",
    "SyntheticOrchard",
    "generate_scene",
    "write_synthetic",
    "SCENE_PRESETS",
    "SceneConfig",
    "scene_config",
    "SensorModel",
    "OCCLUDER_TYPES",
    "paper_pickable",
]
