"""The generator's faces: one scene as a :class:`~pomona.data.sample.Sample`, a torch Dataset that
renders scene i on the fly, and a writer of image / depth / COCO files.

Scene ``i`` of seed ``s`` is drawn from ``np.random.SeedSequence([s, i])``, so it is the same in
every process, in every order, and whether it is rendered in memory or read back from files.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional

import cv2
import numpy as np

from pomona.camera import Intrinsics
from pomona.data.sample import Instances, Sample
from pomona.data.synthetic.cameras import CameraPreset, resolve_camera
from pomona.data.synthetic.render import RayTable, cast_scene, pixel_rays
from pomona.data.synthetic.scene import Scene, SceneConfig, sample_scene, scene_config
from pomona.data.synthetic.sensor import SensorModel, apply_sensor
from pomona.data.synthetic.shading import hedge_visible, shade_scene, to_srgb8
from pomona.data.synthetic.truth import apple_truths, distractor_truths
from pomona.errors import ConfigError, DataError

__all__ = ["SyntheticConfig", "SyntheticOrchard", "generate_scene", "SyntheticDataset", "write_synthetic",
           "CATEGORIES"]

CATEGORIES = ["apple"]


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """What to generate.

    Attributes:
        camera: preset name, intrinsics JSON path, :class:`Intrinsics` or :class:`CameraPreset`.
        size: ``(width, height)`` or ``"WxH"`` to rescale the camera; ``None`` = its default size.
        preset: scene preset (``default`` or ``hard-occlusion``).
        knobs: overrides of :class:`SceneConfig` fields (``apple_density``, ``leaf_density``, ...).
        sensor: the depth model; ``SensorModel()`` = realistic, ``SensorModel.ideal()`` = exact.
    """

    camera: Any = "realsense-d435"
    size: Any = None
    preset: str = "default"
    knobs: Dict[str, Any] = dataclasses.field(default_factory=dict)
    sensor: SensorModel = dataclasses.field(default_factory=SensorModel)


def _seed_streams(seed: int, index: int) -> List[np.random.Generator]:
    if int(seed) < 0 or int(index) < 0:
        raise ConfigError(f"seed and scene index must be >= 0, got seed={seed} index={index}")
    children = np.random.SeedSequence([int(seed), int(index)]).spawn(3)
    return [np.random.default_rng(c) for c in children]


class SyntheticOrchard:
    """Renders scenes of one camera and configuration.

    Example::

        orchard = SyntheticOrchard(SyntheticConfig(camera="realsense-d435", preset="hard-occlusion"))
        sample = orchard.generate(index=3, seed=0)
    """

    def __init__(self, config: Optional[SyntheticConfig] = None, **kwargs: Any):
        config = config or SyntheticConfig()
        if kwargs:
            config = dataclasses.replace(config, **kwargs)
        self.config = config
        self.camera: CameraPreset = resolve_camera(config.camera, config.size)
        self.scene_config: SceneConfig = scene_config(config.preset, **dict(config.knobs))
        self._rays: Optional[RayTable] = None

    @property
    def intrinsics(self) -> Intrinsics:
        return self.camera.intrinsics

    @property
    def rays(self) -> RayTable:
        if self._rays is None:
            self._rays = pixel_rays(self.intrinsics)
        return self._rays

    def scene(self, index: int, seed: int = 0) -> Scene:
        """The scene description alone (cheap)."""
        return sample_scene(_seed_streams(seed, index)[0], self.intrinsics, self.scene_config)

    def generate(self, index: int, seed: int = 0) -> Sample:
        """Render scene ``index`` of ``seed``.

        Returns:
            :class:`Sample` with ``image uint8[H, W, 3]``, ``depth float32[H, W]`` (metres, 0 = none),
            the intrinsics and :class:`Instances` (visible masks, boxes from them, label 0 = apple,
            per-apple truth in ``attributes``; see :func:`~pomona.data.synthetic.truth.apple_truths`).
            ``meta`` holds ``scene`` (sampled parameters), ``exact_depth`` is not kept. With the
            ``distractor_density`` knob on, look-alikes appear in colour and depth but never as
            instances (they may hide apples); ``meta["distractors"]`` lists them and
            ``meta["distractor_mask"]`` (``bool[H, W]``) marks their pixels
            (:func:`~pomona.data.synthetic.truth.distractor_truths`).
        """
        scene_rng, sensor_rng, image_rng = _seed_streams(seed, index)
        scene = sample_scene(scene_rng, self.intrinsics, self.scene_config)
        geometry = cast_scene(scene, self.intrinsics, self.rays, hedge_visible(scene, self.rays))
        shaded = shade_scene(scene, geometry, self.rays)
        image = to_srgb8(shaded["radiance"], scene.lighting.exposure, image_rng)
        luminance = (image.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)) / 255.0
        depth = apply_sensor(geometry.depth, luminance, shaded["specular"], self.camera, self.config.sensor, sensor_rng,
                             scene.lighting.kind)
        masks, boxes, attributes = apple_truths(scene, geometry, self.intrinsics)
        instances = Instances(boxes, np.zeros(len(masks), np.int64), masks, attributes)
        name = f"{index:06d}"
        meta = {
            "synthetic": True,
            "seed": int(seed),
            "index": int(index),
            "camera": self.camera.name,
            "scene": scene.params,
            "depth_file": f"depth/{name}.png",
            "depth_unit": "mm",
            "intrinsics": self.intrinsics.to_dict(),
            "num_background_row": int(sum(a["background_row"] for a in attributes)),
        }
        if self.scene_config.distractor_density > 0:
            meta["distractor_mask"], meta["distractors"] = distractor_truths(scene, geometry)
        return Sample(image, instances, depth, self.intrinsics, image_id=int(index) + 1,
                      file_name=f"rgb/{name}.png", meta=meta)


def generate_scene(index: int, seed: int = 0, camera: Any = "realsense-d435", size: Any = None,
                   preset: str = "default", sensor: Optional[SensorModel] = None, **knobs: Any) -> Sample:
    """One scene as a :class:`Sample` (see :meth:`SyntheticOrchard.generate`)."""
    config = SyntheticConfig(camera, size, preset, dict(knobs), sensor or SensorModel())
    return SyntheticOrchard(config).generate(index, seed)


try:  # torch is a core dependency, but keep the generator importable without it
    from torch.utils.data import Dataset as _TorchDataset
except ImportError:  # pragma: no cover
    _TorchDataset = object  # type: ignore[misc,assignment]


class SyntheticDataset(_TorchDataset):  # type: ignore[misc]
    """``num`` scenes rendered on the fly; item ``i`` is always scene ``i`` of ``seed``.

    Items are :class:`Sample` objects (convert them to tensors with the engine's adapter).
    Works with ``DataLoader(num_workers>0)``: every worker renders independently and identically.

    ``label_next_row=False`` keeps the next row's apples in the image and depth but not among the
    instances, the way orchard photo data sets label only the row in front of the camera (AppleBBCH81
    does; the detection paper removes the next row by depth): a model mixing both then learns one
    definition of "apple to find".
    """

    def __init__(self, num: int, seed: int = 0, camera: Any = "realsense-d435", size: Any = None,
                 preset: str = "default", sensor: Optional[SensorModel] = None, label_next_row: bool = True,
                 **knobs: Any):
        if int(num) < 0:
            raise ConfigError(f"number of scenes must be >= 0, got {num}")
        self.num = int(num)
        self.seed = int(seed)
        self.label_next_row = bool(label_next_row)
        self.orchard = SyntheticOrchard(SyntheticConfig(camera, size, preset, dict(knobs), sensor or SensorModel()))
        self.categories = list(CATEGORIES)

    def __len__(self) -> int:
        return self.num

    def __getitem__(self, index: int) -> Sample:
        if not -self.num <= int(index) < self.num:
            raise IndexError(f"scene {index} out of range for {self.num} scenes")
        sample = self.orchard.generate(int(index) % self.num, self.seed)
        if not self.label_next_row:
            near = [i for i, a in enumerate(sample.instances.attributes) if not a.get("background_row")]
            sample = dataclasses.replace(sample, instances=sample.instances.select(near))
        return sample

    def __iter__(self) -> Iterator[Sample]:
        for i in range(self.num):
            yield self[i]


# ---------------------------------------------------------------------------------------- files
def _png_bytes(image: np.ndarray, source: str) -> bytes:
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise DataError("PNG encoding failed", source)
    return buf.tobytes()


def depth_to_png16(depth: np.ndarray) -> np.ndarray:
    """``float32`` metres -> ``uint16`` millimetres (0 stays 0, beyond 65.535 m clips)."""
    return np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)


def write_synthetic(out_dir: "os.PathLike[str] | str", num: int, seed: int = 0, camera: Any = "realsense-d435",
                    size: Any = None, preset: str = "default", sensor: Optional[SensorModel] = None,
                    preview: bool = False, progress: bool = False, **knobs: Any) -> Dict[str, Any]:
    """Render ``num`` scenes into ``out_dir``.

    Layout::

        out_dir/rgb/000000.png        colour, 8-bit RGB
        out_dir/depth/000000.png      depth, 16-bit, millimetres, 0 = no depth
        out_dir/intrinsics.json       the colour camera (all scenes share it)
        out_dir/annotations.json      COCO instances: visible masks (RLE), boxes, per-apple truth
        out_dir/synthetic.json        generator settings and counts (to regenerate the set)
        out_dir/preview.png           contact sheet of the first scenes (with ``preview``)

    Apples of the next row are annotated too, with ``background_row: true`` (filter them for
    near-row-only evaluation).

    Returns:
        A summary dict (counts, paths).
    """
    from pomona.utils.io import atomic_write_bytes, atomic_write_text

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise DataError("output path exists and is not a folder", out)
    dataset = SyntheticDataset(num, seed, camera, size, preset, sensor, **knobs)
    orchard = dataset.orchard
    out.mkdir(parents=True, exist_ok=True)
    orchard.intrinsics.save(out / "intrinsics.json")
    stats = {"images": 0, "apples": 0, "background_row_apples": 0, "occluded_apples": 0, "pickable_apples": 0}
    preview_samples: List[Sample] = []

    def rendered() -> Iterator[Sample]:
        for i in _progress(range(num), progress):
            sample = dataset[i]
            atomic_write_bytes(out / sample.file_name, _png_bytes(cv2.cvtColor(sample.image, cv2.COLOR_RGB2BGR),
                                                                  sample.file_name))
            atomic_write_bytes(out / sample.meta["depth_file"], _png_bytes(depth_to_png16(sample.depth),
                                                                           sample.meta["depth_file"]))
            attrs = sample.instances.attributes
            stats["images"] += 1
            stats["apples"] += len(attrs)
            stats["background_row_apples"] += sum(a["background_row"] for a in attrs)
            stats["occluded_apples"] += sum(a["visible_fraction"] < 0.5 for a in attrs)
            stats["pickable_apples"] += sum(a["pickable"] for a in attrs)
            if preview and len(preview_samples) < 4:
                preview_samples.append(sample)
            yield sample

    _write_coco(rendered(), out / "annotations.json", orchard, seed)
    settings = {
        "generator": "pomona.data.synthetic",
        "num": int(num),
        "seed": int(seed),
        "camera": orchard.camera.name,
        "size": list(orchard.intrinsics.size),
        "preset": preset,
        "scene_config": orchard.scene_config.to_dict(),
        "sensor": orchard.config.sensor.to_dict(),
        "counts": stats,
    }
    atomic_write_text(out / "synthetic.json", json.dumps(settings, indent=2) + "\n")
    summary = dict(stats, out_dir=os.fspath(out), annotations=os.fspath(out / "annotations.json"))
    if preview:
        from pomona.data.synthetic.preview import write_preview

        write_preview(out / "preview.png", preview_samples)
        summary["preview"] = os.fspath(out / "preview.png")
    return summary


def _progress(items, enabled: bool):
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, desc="synth", unit="scene")


def _write_coco(samples: Iterator[Sample], path: Path, orchard: SyntheticOrchard, seed: int) -> None:
    """COCO instances json via the shared writer (``pomona.data.formats.write_coco``) when present."""
    try:
        from pomona.data.formats import write_coco  # type: ignore[attr-defined]
    except ImportError:
        write_coco = None
    info = {"description": "pomona synthetic orchard", "seed": int(seed), "camera": orchard.camera.name}
    if write_coco is not None:
        write_coco(samples, path, categories=CATEGORIES)
        return
    _write_coco_fallback(samples, path, info)


def _json_value(value: Any) -> Any:
    from pomona.ops.masks import mask_to_rle

    if isinstance(value, np.ndarray) and value.dtype == bool and value.ndim == 2:
        return mask_to_rle(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _write_coco_fallback(samples: Iterator[Sample], path: Path, info: Dict[str, Any]) -> None:
    """A minimal COCO writer (visible mask RLE, bbox xywh, area, attributes copied)."""
    from pomona.ops.masks import mask_to_rle
    from pomona.utils.io import atomic_write_text

    images, annotations = [], []
    for sample in samples:
        images.append({"id": sample.image_id, "file_name": sample.file_name, "width": sample.width,
                       "height": sample.height, "depth_file": sample.meta.get("depth_file"),
                       "depth_unit": sample.meta.get("depth_unit"), "intrinsics": sample.meta.get("intrinsics")})
        inst = sample.instances
        for k in range(len(inst)):
            x1, y1, x2, y2 = (float(v) for v in inst.boxes[k])
            ann = {"id": len(annotations) + 1, "image_id": sample.image_id, "category_id": int(inst.labels[k]) + 1,
                   "bbox": [x1, y1, x2 - x1, y2 - y1], "area": int(inst.masks[k].sum()), "iscrowd": 0,
                   "segmentation": mask_to_rle(inst.masks[k])}
            for key, value in inst.attributes[k].items():
                ann.setdefault(key, _json_value(value))
            annotations.append(ann)
    coco = {"info": info, "images": images, "annotations": annotations,
            "categories": [{"id": i + 1, "name": n, "supercategory": "fruit"} for i, n in enumerate(CATEGORIES)]}
    atomic_write_text(path, json.dumps(coco, separators=(",", ":")) + "\n")

