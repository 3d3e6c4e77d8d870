"""The synthetic RGB-D orchard: pomona's built-in data, with exact 3D ground truth.

Scenes of a fruiting-wall row (apples, leaves, branches, trellis wires) with the next row behind,
ray cast exactly so that colour, depth, visible and amodal masks and 3D truth agree::

    from pomona.data.synthetic import generate_scene, SyntheticDataset, write_synthetic
    sample = generate_scene(0, seed=0, camera="realsense-d435")
    dataset = SyntheticDataset(100, seed=0, camera="azure-kinect", size=(640, 360), preset="hard-occlusion")
    write_synthetic("synth/", num=50, seed=1, camera="kinect-v2", preview=True)

Ground truth per apple (``Sample.instances.attributes[k]``, copied into the COCO annotations):
``centre_m`` (camera frame), ``radius_m`` (mean semi-axis), ``semi_axes_m`` and ``axes`` (ellipsoid;
columns of ``axes`` are the local axes), ``diameter_mm``, ``variety``, ``visible_area``,
``amodal_area``, ``visible_fraction`` (= visible / amodal pixels inside the image), ``truncated``
(cut by the image border), ``occluder_types`` / ``occluder_pixels`` (``leaf``, ``branch`` (trunks
too), ``wire``, ``fruit``, ``distractor``: what is seen in the amodal pixels where the apple is not;
the next row's foliage wall counts as ``leaf``), ``picking_point_m`` (first surface point on the ray through the
centre), ``picking_point_px``, ``picking_point_visible``, ``pickable`` / ``enclosing_circle`` /
``circle_iou`` (the segmentation paper's rule, :func:`paper_pickable`, on the true visible mask),
``background_row`` and ``amodal_mask`` (``bool[H, W]``; RLE in the COCO file).

Hard negatives: the ``distractor_density`` knob (look-alikes per square metre of the near wall;
0 by default) adds round objects that are not apples (:data:`DISTRACTOR_KINDS`: reflective
bird-scare balls and tags, peach-like and plum-like fruit, clumps of dark red leaves). They are ray
cast like everything else, so they appear in colour and depth and hide apples behind them, but they
are never instances; ``meta["distractors"]`` / ``meta["distractor_mask"]`` say where they are.

Decisions: every apple with at least one visible pixel is an instance, the next row's too
(``background_row: true``, centres beyond 1.2 m; near-row centres are closer than 1.18 m), so users
filter instead of losing data; boxes come from the visible masks; all scenes of a set share one
``intrinsics.json`` (also stored per image in the COCO file); depth is z along the optical axis,
``float32`` metres in memory (0 = no reading) and 16-bit millimetres on disk.

Modules: :mod:`.scene` (sampling), :mod:`.render` (ray casting), :mod:`.shading` (materials and light),
:mod:`.sensor` (depth model), :mod:`.cameras` (presets), :mod:`.truth` (per-apple truth and the
paper's pickability rule), :mod:`.dataset` (Sample / Dataset / files), :mod:`.preview`.
"""

from typing import Any

from pomona.data.synthetic.cameras import CAMERA_PRESETS, CameraPreset, parse_size, resolve_camera
from pomona.data.synthetic.scene import DISTRACTOR_KINDS, SCENE_PRESETS, SceneConfig, scene_config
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
    "DISTRACTOR_KINDS",
    "SceneConfig",
    "scene_config",
    "SensorModel",
    "OCCLUDER_TYPES",
    "paper_pickable",
]

#: names of :mod:`.dataset`, imported on first use: it subclasses torch's Dataset, and the
#: camera and scene presets are read by `pomona --help`, which imports no torch
_DATASET_NAMES = ("CATEGORIES", "SyntheticConfig", "SyntheticDataset", "SyntheticOrchard", "generate_scene",
                  "write_synthetic")


def __getattr__(name: str) -> Any:
    if name in _DATASET_NAMES:
        from pomona.data.synthetic import dataset

        return getattr(dataset, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
