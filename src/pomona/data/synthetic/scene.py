"""Sampling the description of one synthetic orchard scene from a random generator.

A scene is a fruiting-wall row seen from 0.4-1.2 m (trunks, branches, trellis wires, apples and
leaves, and optionally round look-alikes that are not apples), the next row 2-3.5 m away (leaves,
apples, trunks and a foliage wall with gaps), a far tree line, ground and sky, and a lighting
condition. Everything is sampled in a world frame (X right along the row, Y up, Z away from the
camera, origin at the camera centre) and stored in the camera frame (x right, y down, z along the
optical axis), so the renderer never transforms.

The scene is a pure function of the generator and the camera's field of view: the same generator
state gives the same scene at any image size of the same camera.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Tuple

import numpy as np

from pomona.camera import Intrinsics
from pomona.errors import ConfigError

__all__ = [
    "SceneConfig",
    "SCENE_PRESETS",
    "scene_config",
    "Scene",
    "Apples",
    "Leaves",
    "Capsules",
    "Distractors",
    "Hedge",
    "Lighting",
    "VARIETIES",
    "DISTRACTOR_KINDS",
    "LIGHTINGS",
    "BRANCH",
    "WIRE",
    "NEAR_ROW_MAX_Z",
    "sample_scene",
]

#: Apple colour types; the index is what :attr:`Apples.variety` stores.
VARIETIES = ("red", "green", "bicolour", "blushed")
#: Round look-alikes that are not apples (hard negatives); the index is what :attr:`Distractors.kind`
#: stores: reflective bird-scare balls and tags, peach-like fuzzy fruit, plum-like dark fruit with a
#: bloom, and round clumps of dark red foliage.
DISTRACTOR_KINDS = ("ball", "peach", "plum", "leaf-clump")
#: Lighting conditions.
LIGHTINGS = ("sun", "overcast", "night-flash")
#: Near-row fruit centres lie closer than this (camera z, metres); the next row's lie beyond 2 m.
NEAR_ROW_MAX_Z = 1.18
#: :attr:`Capsules.kind` values (trunks count as branches: a trunk hides fruit like a branch does).
BRANCH, WIRE = 0, 1


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Difficulty and content knobs of the generator.

    Attributes:
        apple_density: apples per square metre of the near fruiting wall.
        leaf_density: leaves per square metre of the near wall.
        overlap_rate: probability that an apple starts a cluster of touching, overlapping apples
            (0 = all single, 1 = all clustered).
        max_cluster: the largest cluster size.
        ellipsoid: largest relative deviation of an apple's semi-axes from a sphere (0 = spheres).
        diameter_mm: range of apple diameters.
        row_distance: range of the distance from the camera to the near wall's fruit plane (m).
        next_row_distance: range of the distance to the next row's foliage (m); ``None`` = no next row.
        lighting_weights: probabilities of ``sun``, ``overcast``, ``night-flash``.
        variety_weights: probabilities of ``red``, ``green``, ``bicolour``, ``blushed``
            (one variety dominates a scene, as in a real block).
        distractor_density: round non-apple look-alikes per square metre of the near wall (hard
            negatives: rendered into colour and depth, never annotated; 0 = none, and then the
            scene is exactly the one without this knob). They are sampled after everything else,
            so the rest of a scene does not change with this knob.
        distractor_weights: probabilities of the :data:`DISTRACTOR_KINDS`.
    """

    apple_density: float = 45.0
    leaf_density: float = 500.0
    overlap_rate: float = 0.45
    max_cluster: int = 4
    ellipsoid: float = 0.08
    diameter_mm: Tuple[float, float] = (60.0, 95.0)
    row_distance: Tuple[float, float] = (0.7, 1.05)
    next_row_distance: Tuple[float, float] | None = (2.3, 3.4)
    lighting_weights: Tuple[float, float, float] = (0.5, 0.35, 0.15)
    variety_weights: Tuple[float, float, float, float] = (0.3, 0.2, 0.3, 0.2)
    distractor_density: float = 0.0
    distractor_weights: Tuple[float, float, float, float] = (0.35, 0.25, 0.2, 0.2)

    def __post_init__(self) -> None:
        def positive(name: str, allow_zero: bool = True) -> None:
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
                raise ConfigError(f"synthetic scene knob {name} must be >= 0, got {value!r}")

        for name in ("apple_density", "leaf_density", "ellipsoid", "distractor_density"):
            positive(name)
        if not 0.0 <= self.overlap_rate <= 1.0:
            raise ConfigError(f"synthetic scene knob overlap_rate must be in [0, 1], got {self.overlap_rate!r}")
        if self.max_cluster < 1:
            raise ConfigError(f"synthetic scene knob max_cluster must be >= 1, got {self.max_cluster!r}")
        lo, hi = self.diameter_mm
        if not 10.0 <= lo <= hi <= 200.0:
            raise ConfigError(f"synthetic scene knob diameter_mm must be 10 <= lo <= hi <= 200, got {self.diameter_mm}")
        lo, hi = self.row_distance
        if not 0.3 <= lo <= hi <= 1.1:
            raise ConfigError(f"synthetic scene knob row_distance must lie in [0.3, 1.1] m, got {self.row_distance}")
        if self.next_row_distance is not None:
            lo, hi = self.next_row_distance
            # The renderer culls next-row objects hidden behind the near row assuming they lie beyond 1.5 m.
            if not 2.0 <= lo <= hi <= 10.0:
                raise ConfigError(f"synthetic scene knob next_row_distance must lie in [2, 10] m, got "
                                  f"{self.next_row_distance}")
        for name, n in (("lighting_weights", 3), ("variety_weights", 4), ("distractor_weights", 4)):
            weights = np.asarray(getattr(self, name), float)
            if weights.shape != (n,) or (weights < 0).any() or weights.sum() <= 0:
                raise ConfigError(f"synthetic scene knob {name} needs {n} non-negative weights, got {weights}")

    def to_dict(self) -> Dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


#: Named presets; ``hard-occlusion`` is the benchmark split for occluded and clustered fruit.
SCENE_PRESETS: Dict[str, Dict[str, Any]] = {
    "default": {},
    "hard-occlusion": {"apple_density": 60.0, "leaf_density": 800.0, "overlap_rate": 0.85, "max_cluster": 6},
}


def scene_config(preset: str = "default", **overrides: Any) -> SceneConfig:
    """A :class:`SceneConfig` from a preset name plus knob overrides (``None`` values are ignored)."""
    if preset not in SCENE_PRESETS:
        raise ConfigError(f"unknown synthetic preset {preset!r}; expected one of {sorted(SCENE_PRESETS)}")
    fields = {f.name for f in dataclasses.fields(SceneConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ConfigError(f"unknown synthetic scene knob(s) {unknown}; expected some of {sorted(fields)}")
    values = dict(SCENE_PRESETS[preset])
    values.update({k: (tuple(v) if isinstance(v, list) else v) for k, v in overrides.items() if v is not None})
    return SceneConfig(**values)


# ---------------------------------------------------------------------------------------- scene types
@dataclasses.dataclass
class Apples:
    """Ellipsoidal fruit in the camera frame.

    Attributes:
        centres: ``float32[N, 3]`` metres.
        semi_axes: ``float32[N, 3]`` metres along the local axes.
        rotations: ``float32[N, 3, 3]``; column k is local axis k in the camera frame
            (local axis 2 is the stalk-calyx axis, roughly world up).
        variety: ``int64[N]`` index into :data:`VARIETIES`.
        blush: ``float32[N, 3]`` unit vector in the local frame towards the reddest side.
        colour_jitter: ``float32[N, 3]`` small per-fruit colour variation.
        texture_offset: ``float32[N, 2]`` offset into the noise textures.
        background_row: ``bool[N]`` true for the next row's fruit.
    """

    centres: np.ndarray
    semi_axes: np.ndarray
    rotations: np.ndarray
    variety: np.ndarray
    blush: np.ndarray
    colour_jitter: np.ndarray
    texture_offset: np.ndarray
    background_row: np.ndarray

    def __len__(self) -> int:
        return len(self.centres)

    @property
    def world_to_local(self) -> np.ndarray:
        """``float32[N, 3, 3]`` M with ``M (p - c)`` on the unit sphere for surface points p."""
        return (np.transpose(self.rotations, (0, 2, 1)) / self.semi_axes[:, :, None]).astype(np.float32)


@dataclasses.dataclass
class Leaves:
    """Planar leaves: a lens-shaped outline with a rounded base and a pointed tip.

    Attributes:
        centres: ``float32[N, 3]``.
        axis_length, axis_width: ``float32[N, 3]`` orthonormal in-plane unit axes (base -> tip, across).
        half_length, half_width: ``float32[N]`` metres.
        shade: ``float32[N, 3]`` leaf colour (linear RGB).
        texture_offset: ``float32[N, 2]``.
        background_row: ``bool[N]``.
    """

    centres: np.ndarray
    axis_length: np.ndarray
    axis_width: np.ndarray
    half_length: np.ndarray
    half_width: np.ndarray
    shade: np.ndarray
    texture_offset: np.ndarray
    background_row: np.ndarray

    def __len__(self) -> int:
        return len(self.centres)

    @property
    def normals(self) -> np.ndarray:
        n = np.cross(self.axis_length, self.axis_width)
        return (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32)


@dataclasses.dataclass
class Capsules:
    """Branches, trunks and trellis wires as capsules (a cylinder with hemispherical ends).

    Attributes:
        start, end: ``float32[N, 3]`` segment end points.
        radius: ``float32[N]``.
        kind: ``int64[N]``, :data:`BRANCH` or :data:`WIRE`.
        shade: ``float32[N, 3]`` linear RGB.
        texture_offset: ``float32[N, 2]``.
        background_row: ``bool[N]``.
    """

    start: np.ndarray
    end: np.ndarray
    radius: np.ndarray
    kind: np.ndarray
    shade: np.ndarray
    texture_offset: np.ndarray
    background_row: np.ndarray

    def __len__(self) -> int:
        return len(self.start)


@dataclasses.dataclass
class Distractors:
    """Round objects that are not apples (hard negatives): ellipsoids like :class:`Apples`, all in
    the near row, rendered into colour and depth but never annotated.

    Attributes:
        centres: ``float32[N, 3]`` metres.
        semi_axes: ``float32[N, 3]`` metres along the local axes.
        rotations: ``float32[N, 3, 3]``; column k is local axis k in the camera frame.
        kind: ``int64[N]`` index into :data:`DISTRACTOR_KINDS`.
        colour: ``float32[N, 3]`` base albedo (linear RGB).
        texture_offset: ``float32[N, 2]``.
    """

    centres: np.ndarray
    semi_axes: np.ndarray
    rotations: np.ndarray
    kind: np.ndarray
    colour: np.ndarray
    texture_offset: np.ndarray

    def __len__(self) -> int:
        return len(self.centres)

    @classmethod
    def empty(cls) -> "Distractors":
        return cls(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros((0, 3, 3), np.float32),
                   np.zeros(0, np.int64), np.zeros((0, 3), np.float32), np.zeros((0, 2), np.float32))

    @property
    def world_to_local(self) -> np.ndarray:
        """``float32[N, 3, 3]`` M with ``M (p - c)`` on the unit sphere for surface points p."""
        return (np.transpose(self.rotations, (0, 2, 1)) / self.semi_axes[:, :, None]).astype(np.float32)


@dataclasses.dataclass
class Hedge:
    """A vertical foliage wall ``world Z = distance`` up to a ragged top, with gaps.

    Attributes:
        distance: metres from the camera centre along world Z.
        top_height: mean height of the top above the ground (m).
        gap_threshold: texture values above it are gaps (1 = no gaps).
        shade: linear RGB.
        texture_offset: ``(2,)``.
    """

    distance: float
    top_height: float
    gap_threshold: float
    shade: Tuple[float, float, float]
    texture_offset: Tuple[float, float]


@dataclasses.dataclass
class Lighting:
    """``kind`` in :data:`LIGHTINGS`; ``sun_direction`` a unit vector towards the sun (camera frame)."""

    kind: str
    sun_direction: np.ndarray
    intensity: float
    exposure: float


@dataclasses.dataclass
class Scene:
    """Everything the renderer needs, in the camera frame.

    Attributes:
        apples, leaves, capsules: the objects.
        distractors: round look-alikes that are not apples (none unless ``distractor_density > 0``).
        hedges: foliage walls, nearest first (the next row, then the far tree line).
        world_to_camera: ``float32[3, 3]``; columns are world X (along the row), Y (up), Z (away).
        camera_height: metres above the ground.
        lighting: the light.
        row_distance: distance of the near wall's fruit plane (m).
        params: JSON-able summary of the sampled scene parameters.
    """

    apples: Apples
    leaves: Leaves
    capsules: Capsules
    hedges: List[Hedge]
    world_to_camera: np.ndarray
    camera_height: float
    lighting: Lighting
    row_distance: float
    params: Dict[str, Any]
    distractors: Distractors = dataclasses.field(default_factory=Distractors.empty)

    @property
    def up(self) -> np.ndarray:
        return self.world_to_camera[:, 1]

    @property
    def forward(self) -> np.ndarray:
        return self.world_to_camera[:, 2]

    @property
    def along_row(self) -> np.ndarray:
        return self.world_to_camera[:, 0]


# ---------------------------------------------------------------------------------------- helpers
def _rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """World-to-camera rotation: flip Y (world up -> image down), then small yaw/pitch/roll."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    yaw_m = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    pitch_m = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    roll_m = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    flip = np.diag([1.0, -1.0, 1.0])
    return roll_m @ flip @ pitch_m @ yaw_m


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_rotations(rng: np.random.Generator, n: int, tilt: float) -> np.ndarray:
    """``n`` rotations (world frame) whose local z axis is world up tilted by up to ``tilt`` radians."""
    axis_z = _unit(np.stack([rng.normal(0, tilt, n), np.ones(n), rng.normal(0, tilt, n)], axis=1))
    spin = rng.uniform(0, 2 * np.pi, n)
    helper = np.stack([np.cos(spin), np.zeros(n), np.sin(spin)], axis=1)
    axis_x = _unit(helper - (helper * axis_z).sum(1, keepdims=True) * axis_z)
    axis_y = np.cross(axis_z, axis_x)
    # local (x, y, z) = (horizontal, horizontal, up): world column order.
    return np.stack([axis_x, axis_y, axis_z], axis=2)


def _view_window(intrinsics: Intrinsics, distance: float, margin: float = 1.3) -> Tuple[float, float]:
    """Half width and half height (m) of the view at ``distance``, enlarged by ``margin``."""
    half_w = max(intrinsics.cx + 0.5, intrinsics.width - 0.5 - intrinsics.cx) / intrinsics.fx
    half_h = max(intrinsics.cy + 0.5, intrinsics.height - 0.5 - intrinsics.cy) / intrinsics.fy
    return half_w * distance * margin, half_h * distance * margin


# ---------------------------------------------------------------------------------------- sampling
@dataclasses.dataclass
class _Row:
    """World-frame parts of one row while it is being sampled (lists of per-part arrays)."""

    caps_start: list = dataclasses.field(default_factory=list)
    caps_end: list = dataclasses.field(default_factory=list)
    caps_radius: list = dataclasses.field(default_factory=list)
    caps_kind: list = dataclasses.field(default_factory=list)
    caps_shade: list = dataclasses.field(default_factory=list)


def _add_capsule(row: _Row, start, end, radius: float, kind: int, shade) -> None:
    row.caps_start.append(np.asarray(start, float))
    row.caps_end.append(np.asarray(end, float))
    row.caps_radius.append(float(radius))
    row.caps_kind.append(kind)
    row.caps_shade.append(np.asarray(shade, float))


def _sample_trees(
    rng: np.random.Generator, row: _Row, x_range: Tuple[float, float], y_range: Tuple[float, float],
    plane_z: float, cam_h: float, scale: float = 1.0, wires: bool = True,
) -> np.ndarray:
    """Trunks, branches and wires of a fruiting wall; returns ``float64[K, 3]`` fruiting spur points."""
    spacing = rng.uniform(0.55, 0.9)
    bark = np.array([0.085, 0.062, 0.045]) * rng.uniform(0.8, 1.2)
    spurs = []
    # Trellis wires run along the row behind the fruit plane; cut into short segments for tight culling.
    wire_heights = np.arange(0.6, 3.2, rng.uniform(0.45, 0.6)) + rng.uniform(-0.1, 0.1)
    for height in wire_heights if wires else []:
        y = height - cam_h
        if not y_range[0] - 0.2 < y < y_range[1] + 0.2:
            continue
        z = plane_z + rng.uniform(-0.06, 0.08)  # wires run through the fruit zone: some fruit hide behind
        sag = rng.uniform(0.0, 0.02)
        xs = np.arange(x_range[0] - 0.3, x_range[1] + 0.3, 0.4)
        for x0 in xs:
            x1 = x0 + 0.4
            _add_capsule(row, (x0, y - sag * np.cos(x0), z), (x1, y - sag * np.cos(x1), z), 0.0015,
                         WIRE, (0.2, 0.2, 0.19))
    x = x_range[0] - rng.uniform(0, spacing)
    while x < x_range[1] + spacing:
        trunk_r = rng.uniform(0.02, 0.035) * scale ** 0.5
        lean = rng.normal(0, 0.05, 2)
        trunk_z = plane_z + rng.uniform(0.05, 0.12)
        bottom = np.array([x, -cam_h, trunk_z])
        top_h = rng.uniform(2.6, 3.3)
        # Trunk in 8 segments so culling rectangles stay tight.
        pts = [bottom + np.array([lean[0] * f * top_h, f * top_h, lean[1] * f * top_h]) for f in np.linspace(0, 1, 9)]
        for a, b in zip(pts[:-1], pts[1:]):
            _add_capsule(row, a, b, trunk_r, BRANCH, bark)
        # Lateral branches trained along the wall.
        for h in np.arange(rng.uniform(0.5, 0.7), top_h - 0.2, rng.uniform(0.22, 0.38) * scale):
            base = bottom + np.array([lean[0] * h, h, lean[1] * h])
            if not y_range[0] - 0.5 < base[1] < y_range[1] + 0.5:
                continue
            side = rng.choice([-1.0, 1.0])
            length = rng.uniform(0.25, 0.6)
            tip = base + np.array([side * length, rng.uniform(-0.12, 0.05), rng.uniform(-0.12, 0.0)])
            mid = 0.5 * (base + tip) + np.array([0, rng.uniform(-0.03, 0.04), 0])
            radius = rng.uniform(0.008, 0.016) * scale ** 0.5
            _add_capsule(row, base, mid, radius, BRANCH, bark * rng.uniform(0.9, 1.15))
            _add_capsule(row, mid, tip, radius * 0.7, BRANCH, bark * rng.uniform(0.9, 1.15))
            for f in rng.uniform(0.15, 1.0, rng.integers(1, 4)):
                spurs.append(base + f * (tip - base) + np.array([0, -radius, 0]))
        x += spacing * rng.uniform(0.8, 1.2)
    return np.asarray(spurs, float).reshape(-1, 3)


def _sample_apples(
    rng: np.random.Generator, spurs: np.ndarray, count: int, config: SceneConfig,
    x_range: Tuple[float, float], y_range: Tuple[float, float], plane_z: float,
) -> Tuple[np.ndarray, np.ndarray]:
    """Apple centres and radii (world frame): clusters hanging from spurs, some free in the wall."""
    lo, hi = np.asarray(config.diameter_mm) / 2000.0
    centres = np.zeros((count, 3))
    radii = np.zeros(count)
    n = 0
    for _attempt in range(4 * count + 10):  # rejections may leave a dense scene a little short
        if n >= count:
            break
        r = rng.uniform(lo, hi)
        if len(spurs) and rng.random() < 0.8:
            anchor = spurs[rng.integers(len(spurs))] + np.array([rng.normal(0, 0.03), -r - rng.uniform(0.005, 0.03),
                                                                  rng.uniform(-0.1, 0.0)])
        else:
            anchor = np.array([rng.uniform(*x_range), rng.uniform(*y_range), plane_z + rng.uniform(-0.08, 0.15)])
        size = 1
        if config.max_cluster > 1 and rng.random() < config.overlap_rate:
            size = int(rng.integers(2, config.max_cluster + 1))
        cluster = [(anchor, r)]
        for _ in range(size - 1):
            base, base_r = cluster[int(rng.integers(len(cluster)))]
            r2 = rng.uniform(lo, hi)
            # Neighbours sit beside, below or behind: in the image they overlap, in 3D they touch.
            direction = _unit(np.array([rng.normal(0, 1.0), rng.normal(-0.3, 0.6), rng.normal(0.5, 0.7)]))
            cluster.append((base + direction * (base_r + r2) * rng.uniform(0.98, 1.03), r2))
        for c, rad in cluster:
            if n >= count:
                break
            if n:
                offset = centres[:n] - c
                gap = np.sqrt((offset * offset).sum(1)) - radii[:n] - rad
                if gap.min() < -0.004:  # no fruit inside another
                    continue
            centres[n], radii[n] = c, rad
            n += 1
    return centres[:n], radii[:n]


def _sample_leaves(
    rng: np.random.Generator, count: int, spurs: np.ndarray, x_range, y_range, z_range, toward_camera: float,
    size: float = 1.0,
) -> Dict[str, np.ndarray]:
    """Leaf centres and orientations (world frame): half around spurs, half spread through the wall."""
    near_spur = rng.random(count) < (0.6 if len(spurs) else 0.0)
    centres = np.stack([rng.uniform(*x_range, count), rng.uniform(*y_range, count), rng.uniform(*z_range, count)], 1)
    if len(spurs):
        picked = spurs[rng.integers(len(spurs), size=count)] + rng.normal(0, [0.09, 0.07, 0.06], (count, 3))
        centres[near_spur] = picked[near_spur]
    # Normals face the camera or the sky more than away; the tip droops.
    normal = _unit(rng.normal(0, 1, (count, 3)) + np.array([0, 0.6, -toward_camera]))
    tip_dir = _unit(rng.normal(0, 1, (count, 3)) + np.array([0, -0.4, 0]))
    axis_length = _unit(tip_dir - (tip_dir * normal).sum(1, keepdims=True) * normal)
    axis_width = np.cross(normal, axis_length)
    half_length = rng.uniform(0.028, 0.05, count) * size
    half_width = half_length * rng.uniform(0.42, 0.55, count)
    return dict(centres=centres, axis_length=axis_length, axis_width=axis_width,
                half_length=half_length, half_width=half_width)


def _leaf_shades(rng: np.random.Generator, n: int, base: np.ndarray) -> np.ndarray:
    jitter = rng.normal(0, 1, (n, 1)) * np.array([0.012, 0.02, 0.006]) + rng.normal(0, 0.006, (n, 3))
    yellowing = (rng.random((n, 1)) < 0.08) * np.array([0.06, 0.03, 0.0])
    return np.clip(base + jitter + yellowing, 0.005, 1.0)


def _leaf_apple_contacts(leaves: Dict[str, np.ndarray], centres: np.ndarray, radii: np.ndarray, slack: float):
    """``bool[L, A]`` leaf planes passing within ``slack`` of a fruit's surface near the leaf, and the
    signed distances ``float[L, A]`` of the fruit centres from the leaf planes."""
    normal = np.cross(leaves["axis_length"], leaves["axis_width"])
    lc = leaves["centres"]
    # |c_a - c_l|^2 and n_l.(c_a - c_l) by matrix products: no [L, A, 3] temporaries.
    dist2 = (lc * lc).sum(1)[:, None] + (centres * centres).sum(1)[None] - 2.0 * lc @ centres.T
    plane = normal @ centres.T - (normal * lc).sum(1)[:, None]
    in_plane = np.sqrt(np.maximum(dist2 - plane ** 2, 0))
    cuts = (np.abs(plane) < radii[None] + slack) & (in_plane < radii[None] + leaves["half_length"][:, None])
    return cuts, plane, normal


def _push_leaves_off_apples(leaves: Dict[str, np.ndarray], centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Move leaves that cut through a fruit onto its surface (leaves rest on apples); returns kept rows."""
    if len(centres) == 0 or len(leaves["centres"]) == 0:
        return np.ones(len(leaves["centres"]), bool)
    for _ in range(2):
        cuts, plane, normal = _leaf_apple_contacts(leaves, centres, radii, 0.002)
        if not cuts.any():
            break
        li, ai = np.nonzero(cuts)
        first = np.unique(li, return_index=True)[1]
        li, ai = li[first], ai[first]
        # Slide the leaf along its normal until it touches the fruit from the side it is on.
        side = np.where(plane[li, ai] > 0, -1.0, 1.0)
        target = side * (radii[ai] + 0.003)
        current = -plane[li, ai]
        leaves["centres"][li] += normal[li] * (target - current)[:, None]
    cuts, _, _ = _leaf_apple_contacts(leaves, centres, radii, -0.001)
    return ~cuts.any(axis=1)


def sample_scene(rng: np.random.Generator, intrinsics: Intrinsics, config: SceneConfig | None = None) -> Scene:
    """Sample one scene for a camera (only its field of view matters).

    Args:
        rng: the scene's generator (consumed).
        intrinsics: the colour camera.
        config: knobs; the default preset when ``None``.

    Returns:
        :class:`Scene` in the camera frame.
    """
    config = config or SceneConfig()
    yaw, pitch, roll = rng.normal(0, 0.07), rng.uniform(-0.12, 0.18), rng.normal(0, 0.02)
    rot = _rotation(yaw, pitch, roll)  # world -> camera
    cam_h = rng.uniform(1.1, 2.0)
    row_z = rng.uniform(*config.row_distance)
    lighting = _sample_lighting(rng, config, rot)

    half_w, half_h = _view_window(intrinsics, row_z + 0.2)
    x_range = (-half_w, half_w)
    # Vertical window in world heights, kept inside the canopy (0.4 m to 3.2 m above ground).
    y_lo, y_hi = max(-half_h + np.tan(pitch) * row_z, 0.4 - cam_h), min(half_h + np.tan(pitch) * row_z, 3.2 - cam_h)
    if y_hi <= y_lo:
        y_lo, y_hi = 0.4 - cam_h, 3.2 - cam_h
    y_range = (y_lo, y_hi)
    wall_area = (x_range[1] - x_range[0]) * (y_range[1] - y_range[0])

    near = _Row()
    spurs = _sample_trees(rng, near, x_range, y_range, row_z, cam_h)
    n_apples = int(rng.poisson(config.apple_density * wall_area))
    a_centres, a_radii = _sample_apples(rng, spurs, n_apples, config, x_range, y_range, row_z)
    # The near row is what a robot can reach: keep its fruit within NEAR_ROW_MAX_Z of the camera.
    cam_z = a_centres @ rot[2]
    reachable = (cam_z > 0.3) & (cam_z < NEAR_ROW_MAX_Z)
    a_centres, a_radii = a_centres[reachable], a_radii[reachable]
    n_leaves = int(rng.poisson(config.leaf_density * wall_area))
    leaves = _sample_leaves(rng, n_leaves, spurs, x_range, y_range, (row_z - 0.16, row_z + 0.32), toward_camera=0.5)
    leaf_base = np.array([0.035, 0.085, 0.02]) * rng.uniform(0.8, 1.2, 3)
    leaf_shade = _leaf_shades(rng, n_leaves, leaf_base)
    n_near_apples = len(a_centres)

    hedges: List[Hedge] = []
    far = _Row()
    far_leaves = dict(centres=np.zeros((0, 3)), axis_length=np.zeros((0, 3)), axis_width=np.zeros((0, 3)),
                      half_length=np.zeros(0), half_width=np.zeros(0))
    f_centres, f_radii = np.zeros((0, 3)), np.zeros(0)
    next_z = None
    if config.next_row_distance is not None:
        next_z = float(rng.uniform(*config.next_row_distance))
        fw, fh = _view_window(intrinsics, next_z + 0.3, margin=1.4)
        fx_range = (-fw, fw)
        fy_range = (max(-fh + np.tan(pitch) * next_z, 0.3 - cam_h), min(fh + np.tan(pitch) * next_z, 3.0 - cam_h))
        if fy_range[1] > fy_range[0]:
            far_area = (fx_range[1] - fx_range[0]) * (fy_range[1] - fy_range[0])
            far_spurs = _sample_trees(rng, far, fx_range, fy_range, next_z, cam_h, scale=1.5, wires=False)
            far_config = dataclasses.replace(config, overlap_rate=config.overlap_rate * 0.6)
            f_centres, f_radii = _sample_apples(rng, far_spurs, int(rng.poisson(config.apple_density * 0.12 * far_area)),
                                                far_config, fx_range, fy_range, next_z - 0.1)
            n_far = int(rng.poisson(min(config.leaf_density, 500.0) * 0.05 * far_area))
            far_leaves = _sample_leaves(rng, n_far, far_spurs, fx_range, fy_range, (next_z - 0.25, next_z + 0.1),
                                        toward_camera=0.3, size=2.0)
        hedges.append(Hedge(next_z + 0.12, rng.uniform(2.6, 3.2), rng.uniform(0.6, 0.72),
                            tuple(leaf_base * rng.uniform(0.45, 0.65)), tuple(rng.uniform(0, 512, 2))))
        hedges.append(Hedge(next_z + rng.uniform(2.5, 3.5), rng.uniform(2.4, 3.0), 1.0,
                            tuple(leaf_base * rng.uniform(0.35, 0.5)), tuple(rng.uniform(0, 512, 2))))

    keep = _push_leaves_off_apples(leaves, a_centres, a_radii)
    far_keep = _push_leaves_off_apples(far_leaves, f_centres, f_radii)
    n_far_leaves = int(far_keep.sum())

    apples = _make_apples(rng, np.concatenate([a_centres, f_centres]), np.concatenate([a_radii, f_radii]),
                          len(a_centres), config, rot)
    all_leaves = {k: np.concatenate([leaves[k][keep], far_leaves[k][far_keep]]) for k in leaves}
    shades = np.concatenate([leaf_shade[keep], _leaf_shades(rng, len(far_keep), leaf_base * 0.8)[far_keep]])
    leaf_objs = Leaves(
        centres=(all_leaves["centres"] @ rot.T).astype(np.float32),
        axis_length=(all_leaves["axis_length"] @ rot.T).astype(np.float32),
        axis_width=(all_leaves["axis_width"] @ rot.T).astype(np.float32),
        half_length=all_leaves["half_length"].astype(np.float32),
        half_width=all_leaves["half_width"].astype(np.float32),
        shade=shades.astype(np.float32),
        texture_offset=rng.uniform(0, 512, (len(shades), 2)).astype(np.float32),
        background_row=np.arange(len(shades)) >= int(keep.sum()),
    )
    _add_stalks(rng, near, apples, len(a_centres), rot)
    capsules = _make_capsules(rng, near, far, rot)
    # Last, so that the rest of the scene is the same with and without look-alikes.
    distractors = Distractors.empty()
    if config.distractor_density > 0:
        distractors = _sample_distractors(rng, config, spurs, x_range, y_range, row_z, wall_area, a_centres,
                                          a_radii * (1.0 + config.ellipsoid), rot)
    params = {
        "camera_height_m": round(float(cam_h), 4),
        "row_distance_m": round(float(row_z), 4),
        "next_row_distance_m": None if next_z is None else round(next_z, 4),
        "yaw_pitch_roll_rad": [round(float(v), 4) for v in (yaw, pitch, roll)],
        "lighting": lighting.kind,
        "num_apples_near": n_near_apples,
        "num_apples_next_row": int(len(f_centres)),
        "num_leaves": int(keep.sum()) + n_far_leaves,
        "num_capsules": int(len(capsules)),
    }
    if config.distractor_density > 0:
        params["num_distractors"] = len(distractors)
    return Scene(apples, leaf_objs, capsules, hedges, rot.astype(np.float32), float(cam_h), lighting, float(row_z),
                 params, distractors)


def _sample_lighting(rng: np.random.Generator, config: SceneConfig, rot: np.ndarray) -> Lighting:
    weights = np.asarray(config.lighting_weights, float)
    kind = LIGHTINGS[int(rng.choice(3, p=weights / weights.sum()))]
    # Sun above, often from behind the camera or from the side (world frame), then into the camera frame.
    azimuth = rng.uniform(-2.6, 2.6)
    elevation = rng.uniform(0.35, 1.2)
    sun_world = np.array([np.sin(azimuth) * np.cos(elevation), np.sin(elevation), -np.cos(azimuth) * np.cos(elevation)])
    intensity = {"sun": rng.uniform(0.9, 1.2), "overcast": rng.uniform(0.85, 1.1), "night-flash": rng.uniform(0.7, 1.0)}
    return Lighting(kind, (rot @ sun_world).astype(np.float32), float(intensity[kind]), float(rng.uniform(0.9, 1.1)))


def _make_apples(
    rng: np.random.Generator, centres: np.ndarray, radii: np.ndarray, n_near: int, config: SceneConfig,
    rot: np.ndarray,
) -> Apples:
    n = len(centres)
    weights = np.asarray(config.variety_weights, float)
    weights = weights / weights.sum()
    # One variety dominates a block; a few fruit of other colours keep every class present.
    main = rng.choice(4, p=weights)
    variety = np.where(rng.random(n) < 0.75, main, rng.choice(4, size=n, p=weights))
    stretch = 1.0 + rng.uniform(-config.ellipsoid, config.ellipsoid, (n, 3)) * np.array([0.5, 0.5, 1.0])
    semi_axes = radii[:, None] * stretch
    rotations = rot[None] @ _random_rotations(rng, n, tilt=0.35)
    blush = _unit(rng.normal(0, 1, (n, 3)) + np.array([0, 0, 0.3]))
    return Apples(
        centres=(centres @ rot.T).astype(np.float32),
        semi_axes=semi_axes.astype(np.float32),
        rotations=rotations.astype(np.float32),
        variety=variety.astype(np.int64),
        blush=blush.astype(np.float32),
        colour_jitter=rng.normal(0, 1, (n, 3)).astype(np.float32),
        texture_offset=rng.uniform(0, 512, (n, 2)).astype(np.float32),
        background_row=np.arange(n) >= n_near,
    )


def _add_stalks(rng: np.random.Generator, row: _Row, apples: Apples, count: int, rot: np.ndarray) -> None:
    """A short stalk from the cavity of each of the first ``count`` apples (woody: counts as branch)."""
    for i in range(count):
        axis = apples.rotations[i][:, 2].astype(float)  # stalk-calyx axis, camera frame
        centre = apples.centres[i].astype(float)
        semi = float(apples.semi_axes[i, 2])
        up = rot[:, 1]
        bend = _unit(axis + 0.6 * up + rng.normal(0, 0.25, 3))
        start = centre + axis * semi * 0.8  # starts inside the fruit: no gap at the cavity
        end = centre + axis * semi + bend * rng.uniform(0.012, 0.028)
        # Stored in the world frame like every other capsule of the row.
        _add_capsule(row, start @ rot, end @ rot, rng.uniform(0.0012, 0.0018), BRANCH,
                     (0.09, 0.075, 0.03) * rng.uniform(0.8, 1.2, 3))


def _make_capsules(rng: np.random.Generator, near: _Row, far: _Row, rot: np.ndarray) -> Capsules:
    def stack(row: _Row, name: str, shape) -> np.ndarray:
        values = getattr(row, name)
        return np.asarray(values, float).reshape(shape) if values else np.zeros(shape if shape[0] != -1 else (0,) +
                                                                               tuple(shape[1:]))

    start = np.concatenate([stack(near, "caps_start", (-1, 3)), stack(far, "caps_start", (-1, 3))])
    end = np.concatenate([stack(near, "caps_end", (-1, 3)), stack(far, "caps_end", (-1, 3))])
    shade = np.concatenate([stack(near, "caps_shade", (-1, 3)), stack(far, "caps_shade", (-1, 3))])
    radius = np.concatenate([np.asarray(near.caps_radius, float), np.asarray(far.caps_radius, float)])
    kind = np.concatenate([np.asarray(near.caps_kind, np.int64), np.asarray(far.caps_kind, np.int64)])
    n = len(start)
    return Capsules(
        start=(start @ rot.T).astype(np.float32),
        end=(end @ rot.T).astype(np.float32),
        radius=radius.astype(np.float32),
        kind=kind.astype(np.int64),
        shade=shade.astype(np.float32),
        texture_offset=rng.uniform(0, 512, (n, 2)).astype(np.float32),
        background_row=np.arange(n) >= len(near.caps_start),
    )


# Per look-alike kind: diameter range (mm), semi-axis stretch (local x, y, z = up), base colours (linear RGB).
_DISTRACTOR_SHAPES = {
    "ball": ((60.0, 110.0), (1.0, 1.0, 1.0)),
    "peach": ((55.0, 85.0), (1.0, 0.97, 0.92)),
    "plum": ((35.0, 60.0), (0.9, 0.9, 1.12)),
    "leaf-clump": ((70.0, 150.0), (1.0, 0.75, 0.6)),
}
_DISTRACTOR_COLOURS = {
    "ball": ((0.50, 0.02, 0.02), (0.62, 0.16, 0.01), (0.55, 0.03, 0.10)),  # red, orange, pink-red
    "peach": ((0.62, 0.30, 0.05), (0.58, 0.36, 0.08), (0.66, 0.26, 0.04)),  # the blush comes from the material
    "plum": ((0.10, 0.015, 0.05), (0.16, 0.02, 0.03), (0.07, 0.02, 0.06)),
    "leaf-clump": ((0.10, 0.015, 0.02), (0.16, 0.03, 0.02), (0.12, 0.02, 0.035)),
}


def _sample_distractors(
    rng: np.random.Generator, config: SceneConfig, spurs: np.ndarray, x_range: Tuple[float, float],
    y_range: Tuple[float, float], plane_z: float, wall_area: float, apple_centres: np.ndarray,
    apple_radii: np.ndarray, rot: np.ndarray,
) -> Distractors:
    """Look-alikes in the near wall (world frame in, camera frame out): half hanging below spurs, half
    free; none inside an apple (``apple_radii`` bound the fruit) or another look-alike."""
    n = int(rng.poisson(config.distractor_density * wall_area))
    weights = np.asarray(config.distractor_weights, float)
    kind = rng.choice(len(DISTRACTOR_KINDS), size=n, p=weights / weights.sum())
    sizes = np.array([_DISTRACTOR_SHAPES[k][0] for k in DISTRACTOR_KINDS])[kind]
    stretch = np.array([_DISTRACTOR_SHAPES[k][1] for k in DISTRACTOR_KINDS])[kind]
    radius = rng.uniform(sizes[:, 0], sizes[:, 1]) / 2000.0
    semi_axes = radius[:, None] * stretch * (1.0 + rng.uniform(-0.04, 0.04, (n, 3)))
    free = np.stack([rng.uniform(*x_range, n), rng.uniform(*y_range, n), plane_z + rng.uniform(-0.08, 0.12, n)], 1)
    hanging = np.zeros((n, 3))
    if len(spurs):
        hanging = spurs[rng.integers(len(spurs), size=n)] + np.stack(
            [rng.normal(0, 0.04, n), -radius - rng.uniform(0.005, 0.04, n), rng.uniform(-0.1, 0.02, n)], 1)
    near_spur = rng.random(n) < (0.5 if len(spurs) else 0.0)
    centres = np.where(near_spur[:, None], hanging, free)
    rotations = rot[None] @ _random_rotations(rng, n, tilt=0.5)
    palette = np.array([_DISTRACTOR_COLOURS[k] for k in DISTRACTOR_KINDS])  # [kinds, 3 choices, 3]
    colour = palette[kind, rng.integers(0, palette.shape[1], n)] * np.exp(0.1 * rng.normal(0, 1, (n, 3)))
    texture_offset = rng.uniform(0, 512, (n, 2))
    # Keep those within reach of the robot (like the near row's fruit), clear of apples and of each other.
    bound = semi_axes.max(1)
    cam_z = centres @ rot[2]
    keep = (cam_z > 0.3) & (cam_z < NEAR_ROW_MAX_Z)
    if len(apple_centres):
        gap = np.linalg.norm(centres[:, None] - apple_centres[None], axis=2) - bound[:, None] - apple_radii[None]
        keep &= gap.min(1) > 0.002
    for i in np.flatnonzero(keep):
        earlier = np.flatnonzero(keep[:i])
        if len(earlier) and (np.linalg.norm(centres[earlier] - centres[i], axis=1) < bound[earlier] + bound[i]).any():
            keep[i] = False
    return Distractors(
        centres=(centres[keep] @ rot.T).astype(np.float32),
        semi_axes=semi_axes[keep].astype(np.float32),
        rotations=rotations[keep].astype(np.float32),
        kind=kind[keep].astype(np.int64),
        colour=np.clip(colour[keep], 0.005, 1.0).astype(np.float32),
        texture_offset=texture_offset[keep].astype(np.float32),
    )
