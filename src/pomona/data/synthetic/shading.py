"""Materials and lights: turns the ray-cast :class:`Geometry` into a colour image.

Shading is Lambert diffuse + Blinn-Phong specular with procedural texture noise. Colours are
linear RGB in 0..1 until :func:`to_srgb8`. Textures are two fixed, tileable noise images built once
per process from a constant seed, so colour depends only on the scene.
"""

from __future__ import annotations

import functools
from typing import Dict, Tuple

import numpy as np

from pomona.data.synthetic.render import GROUND, HEDGE, SKY, Geometry, RayTable
from pomona.data.synthetic.scene import BRANCH, DISTRACTOR_KINDS, Hedge, Scene

__all__ = ["noise_texture", "sample_texture", "hedge_visible", "shade_scene", "to_srgb8"]

_TEX = 512


@functools.lru_cache(maxsize=None)
def noise_texture(kind: str) -> np.ndarray:
    """``float32[512, 512]`` tileable noise in about 0..1: ``coarse`` (smooth fBm) or ``fine`` (grainy)."""
    beta = {"coarse": 1.7, "fine": 0.7}[kind]
    rng = np.random.default_rng(20261214 + (kind == "fine"))
    spectrum = np.fft.fft2(rng.normal(size=(_TEX, _TEX)))
    f = np.hypot(*np.meshgrid(np.fft.fftfreq(_TEX), np.fft.fftfreq(_TEX)))
    f[0, 0] = np.inf
    field = np.real(np.fft.ifft2(spectrum / f ** beta))
    field = (field - field.mean()) / field.std()
    return np.clip(0.5 + 0.2 * field, 0.0, 1.0).astype(np.float32)


def sample_texture(kind: str, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup of :func:`noise_texture` at texel coordinates (wrapping); ``float32`` like ``u``."""
    import cv2

    u, v = np.broadcast_arrays(np.asarray(u, np.float32), np.asarray(v, np.float32))
    shape = u.shape
    n = u.size
    if n == 0:
        return np.zeros(shape, np.float32)
    # cv2.remap wants 2-D maps with sides below 32767; BORDER_WRAP tiles (texel coordinates must stay
    # within +-32767, which every caller's scale keeps).
    cols = 1024
    rows = -(-n // cols)
    map_u = np.empty(rows * cols, np.float32)
    map_v = np.empty(rows * cols, np.float32)
    map_u[:n], map_u[n:] = u.ravel(), 0.0
    map_v[:n], map_v[n:] = v.ravel(), 0.0
    out = cv2.remap(noise_texture(kind), map_u.reshape(rows, cols), map_v.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)
    return out.ravel()[:n].reshape(shape)


def _rgb(values) -> np.ndarray:
    """A float32 colour constant (float64 constants would silently upcast whole images)."""
    return np.asarray(values, np.float32)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of ``[N, 3]`` arrays (or one of them ``(3,)``)."""
    a, b = np.asarray(a), np.asarray(b)
    a0, a1, a2 = (a[..., 0], a[..., 1], a[..., 2])
    b0, b1, b2 = (b[..., 0], b[..., 1], b[..., 2])
    return a0 * b0 + a1 * b1 + a2 * b2


def _normalize(a: np.ndarray) -> np.ndarray:
    return a / np.sqrt(np.maximum(_dot(a, a), 1e-18))[:, None]


def _smoothstep(lo: float, hi: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _world_coords(scene: Scene, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame points -> world (along row, height above ground, away from camera)."""
    r = scene.world_to_camera
    px, py, pz = points[:, 0], points[:, 1], points[:, 2]
    x = px * r[0, 0] + py * r[1, 0] + pz * r[2, 0]
    height = px * r[0, 1] + py * r[1, 1] + pz * r[2, 1] + scene.camera_height
    z = px * r[0, 2] + py * r[1, 2] + pz * r[2, 2]
    return x, height, z


def hedge_visible(scene: Scene, rays: RayTable):
    """The foliage-wall hit test for :func:`~pomona.data.synthetic.render.cast_scene`: a ragged top and gaps."""

    def visible(hedge: Hedge, idx: np.ndarray, t: np.ndarray) -> np.ndarray:
        points = np.stack([rays.x[idx] * t, rays.y[idx] * t, t], 1)
        x, height, _ = _world_coords(scene, points)
        ou, ov = hedge.texture_offset
        top = hedge.top_height + 0.9 * (sample_texture("coarse", x * 25 + ou, ov) - 0.5) \
            + 0.35 * (sample_texture("coarse", x * 90 + ou, ov + 7) - 0.5)
        gaps = sample_texture("coarse", x * 60 + ou, height * 60 + ov) > hedge.gap_threshold
        return (height < top) & (height > 0) & ~gaps

    return visible


# ---------------------------------------------------------------------------------------- materials
_APPLE_COLOURS = {
    # variety: (base, second colour) in linear RGB
    "red": ((0.30, 0.018, 0.016), (0.20, 0.012, 0.02)),
    "green": ((0.22, 0.40, 0.05), (0.33, 0.45, 0.09)),
    "bicolour": ((0.55, 0.32, 0.05), (0.38, 0.03, 0.02)),
    "blushed": ((0.50, 0.48, 0.09), (0.48, 0.07, 0.05)),
}
_VARIETY_ORDER = ("red", "green", "bicolour", "blushed")


def _apple_material(scene: Scene, obj: np.ndarray, points: np.ndarray):
    """Albedo, normal, specular strength and shininess on visible apple pixels."""
    ap = scene.apples
    local = np.einsum("nij,nj->ni", ap.world_to_local[obj], points - ap.centres[obj])
    normal = _normalize(np.einsum("nij,nj->ni", ap.rotations[obj], local / ap.semi_axes[obj]))
    q = _normalize(local)
    lon = np.arctan2(q[:, 1], q[:, 0])
    lat = q[:, 2]
    off = ap.texture_offset[obj]
    streak = sample_texture("coarse", lon * 70 + off[:, 0], lat * 6 + off[:, 1])
    mottle = sample_texture("coarse", lon * 12 + off[:, 0], lat * 12 + off[:, 1] + 100)
    dots = sample_texture("fine", lon * 260 + off[:, 0], lat * 260 + off[:, 1])
    sun_side = _dot(q, ap.blush[obj])
    variety = ap.variety[obj]
    base = np.zeros_like(points)
    second = np.zeros_like(points)
    amount = np.zeros(len(obj), np.float32)
    for k, name in enumerate(_VARIETY_ORDER):
        sel = variety == k
        base[sel], second[sel] = _APPLE_COLOURS[name]
        if name == "red":
            amount[sel] = np.clip(0.6 + (streak[sel] - 0.5) * 2.0, 0, 1)  # darker streaks
            yellow = _smoothstep(-0.5, -0.95, sun_side[sel]) * 0.6
            base[sel] = base[sel] * (1 - yellow[:, None]) + _rgb([0.35, 0.25, 0.04]) * yellow[:, None]
        elif name == "green":
            amount[sel] = _smoothstep(0.3, 0.9, sun_side[sel]) * 0.6 + (mottle[sel] - 0.5)
        elif name == "bicolour":
            amount[sel] = np.clip((sun_side[sel] + 0.4) * 1.3 + (streak[sel] - 0.5) * 2.5, 0, 1)
        else:
            amount[sel] = _smoothstep(0.0, 0.8, sun_side[sel]) * (0.55 + 0.8 * (mottle[sel] - 0.5))
    amount = np.clip(amount, 0, 1)[:, None]
    albedo = base * (1 - amount) + second * amount
    albedo *= np.exp(0.12 * ap.colour_jitter[obj])
    albedo *= (0.85 + 0.3 * mottle)[:, None]
    lenticel = _smoothstep(0.74, 0.82, dots)[:, None] * 0.3
    albedo = albedo * (1 - lenticel) + _rgb([0.35, 0.32, 0.18]) * lenticel
    # Stalk cavity and calyx are darker and browner.
    cavity = (_smoothstep(0.9, 0.99, lat) + _smoothstep(-0.93, -0.99, lat))[:, None]
    albedo = albedo * (1 - 0.7 * cavity) + _rgb([0.08, 0.07, 0.02]) * 0.7 * cavity
    spec = np.full(len(obj), 0.6, np.float32)  # waxy skin: a clear, small highlight
    return albedo.astype(np.float32), normal.astype(np.float32), spec, 64


def _distractor_material(scene: Scene, obj: np.ndarray, points: np.ndarray):
    """Albedo, normal, specular strength and shininess on visible look-alike pixels (see DISTRACTOR_KINDS)."""
    ds = scene.distractors
    local = np.einsum("nij,nj->ni", ds.world_to_local[obj], points - ds.centres[obj])
    normal = _normalize(np.einsum("nij,nj->ni", ds.rotations[obj], local / ds.semi_axes[obj]))
    q = _normalize(local)
    lon = np.arctan2(q[:, 1], q[:, 0])
    lat = q[:, 2]
    off = ds.texture_offset[obj]
    coarse = sample_texture("coarse", lon * 12 + off[:, 0], lat * 12 + off[:, 1])
    fine = sample_texture("fine", lon * 200 + off[:, 0], lat * 200 + off[:, 1])
    kind = ds.kind[obj]
    albedo = ds.colour[obj].copy()
    spec = np.zeros(len(obj), np.float32)
    for k, name in enumerate(DISTRACTOR_KINDS):
        sel = kind == k
        if not sel.any():
            continue
        if name == "ball":  # smooth plastic or foil: even colour, a sharp bright highlight
            albedo[sel] *= (0.95 + 0.1 * coarse[sel])[:, None]
            spec[sel] = 1.0
        elif name == "peach":  # fuzzy skin: matte, a red blush over a yellow-orange ground
            blush = _smoothstep(0.35, 0.65, coarse[sel] + 0.25 * q[sel, 0])[:, None]
            albedo[sel] = albedo[sel] * (1 - blush) + _rgb([0.42, 0.06, 0.03]) * blush
            albedo[sel] *= (0.9 + 0.2 * fine[sel])[:, None]
            spec[sel] = 0.04
        elif name == "plum":  # dark skin under a grey-blue bloom
            bloom = (0.12 + 0.25 * fine[sel])[:, None]
            albedo[sel] = albedo[sel] * (1 - bloom) + _rgb([0.12, 0.12, 0.16]) * bloom
            spec[sel] = 0.2
        else:  # a clump of small leaves: deep light / dark texture and bumpy normals
            idx = np.flatnonzero(sel)
            leaves = sample_texture("coarse", lon[idx] * 45 + off[idx, 0], lat[idx] * 45 + off[idx, 1])
            albedo[idx] *= (0.3 + 1.4 * leaves)[:, None]
            bumps = np.stack([sample_texture("fine", lon[idx] * 60 + off[idx, 0] + 97 * j, lat[idx] * 60 + off[idx, 1])
                              for j in range(3)], 1) - 0.5
            normal[idx] = _normalize(normal[idx] + 1.5 * bumps)
            spec[sel] = 0.08
    return albedo.astype(np.float32), normal.astype(np.float32), spec, 64


def _leaf_material(scene: Scene, obj: np.ndarray, local_sw: np.ndarray, view: np.ndarray):
    lv = scene.leaves
    normal = lv.normals[obj]
    facing = _dot(normal, view)
    back = facing < 0
    normal[back] *= -1
    s, w = local_sw[:, 0], local_sw[:, 1]
    off = lv.texture_offset[obj]
    veins = sample_texture("fine", s * 40 + off[:, 0], np.abs(w) * 25 - s * 18 + off[:, 1])
    blotch = sample_texture("coarse", s * 15 + off[:, 0], w * 8 + off[:, 1])
    albedo = lv.shade[obj] * (0.75 + 0.5 * blotch + 0.25 * (veins - 0.5))[:, None]
    midrib = _smoothstep(0.09, 0.02, np.abs(w))[:, None]
    albedo = albedo * (1 - 0.5 * midrib) + _rgb([0.12, 0.2, 0.05]) * 0.5 * midrib
    # The underside of apple leaves is paler and greyer (hairy).
    albedo[back] = albedo[back] * 0.6 + _rgb([0.06, 0.09, 0.05]) * 0.8
    spec = np.where(back, 0.03, 0.16).astype(np.float32)
    return albedo.astype(np.float32), normal.astype(np.float32), spec, 16


def _capsule_material(scene: Scene, obj: np.ndarray, points: np.ndarray):
    cp = scene.capsules
    a, b = cp.start[obj], cp.end[obj]
    ba = b - a
    along = np.clip(_dot(points - a, ba) / _dot(ba, ba), 0, 1)
    normal = _normalize(points - (a + along[:, None] * ba))
    length = np.sqrt(_dot(ba, ba))
    off = cp.texture_offset[obj]
    ang = np.arctan2(normal[:, 1], normal[:, 0])
    bark = sample_texture("fine", along * length * 300 + off[:, 0], ang * 6 + off[:, 1])
    albedo = cp.shade[obj] * (0.6 + 0.8 * bark)[:, None]
    is_wire = cp.kind[obj] != BRANCH
    spec = np.where(is_wire, 0.5, 0.04).astype(np.float32)
    return albedo.astype(np.float32), normal.astype(np.float32), spec, 32


def _ground_material(scene: Scene, points: np.ndarray):
    x, _, z = _world_coords(scene, points)
    patches = sample_texture("coarse", x * 8, z * 8)
    grain = sample_texture("fine", x * 90, z * 90)
    grass = _rgb([0.07, 0.11, 0.025])
    soil = _rgb([0.13, 0.095, 0.06])
    # The tractor alley is mown grass; bare soil in the tree line (world Z near the rows).
    soil_amount = np.clip(_smoothstep(0.55, 0.7, patches) + _smoothstep(0.3, 0.0, np.abs(z - scene.row_distance)),
                          0, 1)[:, None]
    albedo = (grass * (1 - soil_amount) + soil * soil_amount) * (0.6 + 0.8 * grain)[:, None]
    normal = np.broadcast_to(scene.up, points.shape).copy()
    return albedo.astype(np.float32), normal, np.zeros(len(points), np.float32), 1


def _hedge_radiance(scene: Scene, points: np.ndarray, hedge: Hedge) -> np.ndarray:
    """A foliage wall metres away: textured albedo under a light without normals (cheaper, looks the same)."""
    x, height, z = _world_coords(scene, points)
    ou, ov = hedge.texture_offset
    leaves = sample_texture("fine", x * 150 + ou, height * 150 + ov)
    clumps = sample_texture("coarse", x * 30 + ou, height * 30 + ov)
    albedo = _rgb(hedge.shade) * (0.35 + 1.3 * clumps * (0.5 + leaves))[:, None]
    light = scene.lighting
    if light.kind == "night-flash":
        irradiance = light.intensity * 0.45 / np.maximum(_dot(points, points), 0.04) + 0.004
    elif light.kind == "sun":
        dapple = sample_texture("coarse", x * 18 + z * 9, height * 18 + 50)
        irradiance = light.intensity * (0.35 + 1.1 * _smoothstep(0.4, 0.52, dapple)) * (0.6 + 0.8 * leaves)
    else:
        irradiance = light.intensity * 0.75 * (0.7 + 0.6 * leaves)
    return (albedo * irradiance[:, None]).astype(np.float32)


def _sky(scene: Scene, dirs: np.ndarray) -> np.ndarray:
    unit = _normalize(dirs)
    elevation = np.clip(_dot(unit, scene.up), -1, 1)
    kind = scene.lighting.kind
    if kind == "night-flash":
        return np.broadcast_to(np.array([0.004, 0.004, 0.007], np.float32), dirs.shape)
    cloud = sample_texture("coarse", unit[:, 0] * 300, elevation * 400)
    if kind == "overcast":
        grey = (0.75 + 0.25 * elevation + 0.15 * (cloud - 0.5))[:, None]
        return (_rgb([0.85, 0.87, 0.9]) * grey).astype(np.float32)
    mix = np.clip(elevation * 1.8, 0, 1)[:, None]
    blue = _rgb([0.62, 0.72, 0.85]) * (1 - mix) + _rgb([0.2, 0.38, 0.78]) * mix
    white = _smoothstep(0.5, 0.75, cloud)[:, None] * 0.7
    return (blue * (1 - white) + _rgb([0.9, 0.9, 0.92]) * white).astype(np.float32)


# ---------------------------------------------------------------------------------------- lights
def _light(scene: Scene, points: np.ndarray, normal: np.ndarray, view: np.ndarray, albedo: np.ndarray,
           spec: np.ndarray, shininess: float, canopy: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Radiance and the specular term (for the sensor's specular dropouts) of shaded points."""
    light = scene.lighting
    up = scene.up
    n_up = _dot(normal, up)
    if light.kind == "night-flash":
        direction = view
        dist2 = _dot(points, points)
        # The flash sits at the camera: inverse-square falloff; 1 at 0.8 m.
        irradiance = light.intensity * 0.64 / np.maximum(dist2, 0.04)
        diffuse = irradiance * np.clip(_dot(normal, direction), 0, 1) + 0.004
        spec_strength = irradiance
    elif light.kind == "sun":
        direction = np.broadcast_to(light.sun_direction, points.shape)
        x, height, z = _world_coords(scene, points)
        dapple = sample_texture("coarse", x * 18 + z * 9, height * 18 + 50)
        shadow = np.where(canopy, 0.2 + 0.8 * _smoothstep(0.4, 0.52, dapple), 1.0)
        depth_in = np.clip(points[:, 2] - scene.row_distance + 0.1, 0, None)
        inner = np.where(canopy & (points[:, 2] < scene.row_distance + 0.6), np.clip(1 - 1.6 * depth_in, 0.25, 1), 1)
        direct = light.intensity * 1.5 * np.clip(_dot(normal, direction), 0, 1) * shadow * inner
        diffuse = direct + (0.3 + 0.12 * n_up) * inner
        spec_strength = light.intensity * shadow * inner
    else:  # overcast: the whole sky is the light; soft, from above
        direction = np.broadcast_to(up, points.shape)
        depth_in = np.clip(points[:, 2] - scene.row_distance + 0.1, 0, None)
        inner = np.where(canopy & (points[:, 2] < scene.row_distance + 0.6), np.clip(1 - 1.3 * depth_in, 0.3, 1), 1)
        diffuse = light.intensity * (0.65 + 0.3 * n_up) * inner
        spec_strength = 0.35 * light.intensity * inner
    radiance = albedo * diffuse[:, None]
    if not np.any(spec):
        return radiance.astype(np.float32), np.zeros(len(points), np.float32)
    half = _normalize(direction + view)
    spec_term = _power_of_two(np.clip(_dot(normal, half), 0, 1), shininess) * spec * spec_strength
    radiance += spec_term[:, None] * _rgb([1.0, 0.98, 0.95])
    return radiance.astype(np.float32), spec_term.astype(np.float32)


def _power_of_two(x: np.ndarray, exponent: int) -> np.ndarray:
    """``x ** exponent`` for a power-of-two exponent by repeated squaring (much cheaper than pow)."""
    if exponent < 1 or exponent & (exponent - 1):
        raise ValueError(f"shininess must be a power of two, got {exponent}")
    while exponent > 1:
        x = x * x
        exponent //= 2
    return x


def shade_scene(scene: Scene, geometry: Geometry, rays: RayTable) -> Dict[str, np.ndarray]:
    """Colour every pixel.

    Returns:
        ``{"radiance": float32[H, W, 3] linear, "specular": float32[H, W]}``.
    """
    h, w = geometry.depth.shape
    ids = geometry.object_id.ravel()
    depth = geometry.depth.ravel()
    radiance = np.zeros((h * w, 3), np.float32)
    specular = np.zeros(h * w, np.float32)
    leaf_base, cap_base = geometry.leaf_base, geometry.capsule_base

    groups = {
        "apple": np.flatnonzero((ids >= 0) & (ids < leaf_base)),
        "leaf": np.flatnonzero((ids >= leaf_base) & (ids < cap_base)),
        "capsule": np.flatnonzero((ids >= cap_base) & (ids < geometry.distractor_base)),
        "distractor": np.flatnonzero(ids >= geometry.distractor_base),
        "ground": np.flatnonzero(ids == GROUND),
    }
    for k, hedge in enumerate(scene.hedges):
        groups[f"hedge{k}"] = np.flatnonzero(ids == HEDGE - k)
    for name, idx in groups.items():
        if len(idx) == 0:
            continue
        t = depth[idx]
        dirs = np.stack([rays.x[idx], rays.y[idx], np.ones(len(idx), np.float32)], 1)
        points = dirs * t[:, None]
        view = -_normalize(dirs)
        canopy = np.ones(len(idx), bool)
        if name == "apple":
            albedo, normal, spec, shininess = _apple_material(scene, ids[idx], points)
        elif name == "leaf":
            albedo, normal, spec, shininess = _leaf_material(scene, ids[idx] - leaf_base,
                                                             geometry.leaf_local.reshape(-1, 2)[idx], view)
        elif name == "capsule":
            albedo, normal, spec, shininess = _capsule_material(scene, ids[idx] - cap_base, points)
        elif name == "distractor":
            albedo, normal, spec, shininess = _distractor_material(scene, ids[idx] - geometry.distractor_base, points)
        elif name == "ground":
            albedo, normal, spec, shininess = _ground_material(scene, points)
            canopy[:] = False
        else:
            radiance[idx] = _hedge_radiance(scene, points, scene.hedges[int(name[5:])])
            continue
        radiance[idx], specular[idx] = _light(scene, points, normal, view, albedo, spec, shininess, canopy)
    sky = np.flatnonzero(ids == SKY)
    if len(sky):
        dirs = np.stack([rays.x[sky], rays.y[sky], np.ones(len(sky), np.float32)], 1)
        radiance[sky] = _sky(scene, dirs)
    return {"radiance": radiance.reshape(h, w, 3), "specular": specular.reshape(h, w)}


@functools.lru_cache(maxsize=1)
def _tone_table() -> np.ndarray:
    """sRGB value (0..1) of exposed linear radiance ``i / 512``, for i in 0..4095 (soft shoulder)."""
    exposed = np.arange(4096, dtype=np.float64) / 512.0
    tone = 1.0 - np.exp(-exposed)  # highlights saturate gracefully
    srgb = np.where(tone <= 0.0031308, 12.92 * tone, 1.055 * np.power(np.maximum(tone, 1e-12), 1 / 2.4) - 0.055)
    return (srgb * 255.0).astype(np.float32)


@functools.lru_cache(maxsize=4)
def _noise_tile(height: int, width: int) -> np.ndarray:
    """A fixed ``float32[H + 64, W + 64, 3]`` grain tile; scenes read it at their own random offset."""
    rng = np.random.default_rng(7)
    grey = rng.standard_normal((height + 64, width + 64, 1), dtype=np.float32) * 2.0
    return grey + rng.standard_normal((height + 64, width + 64, 3), dtype=np.float32) * 1.5


def to_srgb8(radiance: np.ndarray, exposure: float, rng: np.random.Generator) -> np.ndarray:
    """Linear radiance -> ``uint8[H, W, 3]`` RGB with a soft shoulder, vignetting and sensor grain."""
    import cv2

    h, w = radiance.shape[:2]
    yy, xx = np.ogrid[:h, :w]
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    gain = ((1.0 - 0.12 * r2) * (exposure * 1.6 * 512.0)).astype(np.float32)
    # A slight optical blur hides the aliasing of the exact ray cast.
    exposed = cv2.GaussianBlur(radiance, (3, 3), 0.6) * gain[..., None]
    index = np.clip(exposed, 0, 4095).astype(np.int32)
    oy, ox = (int(v) for v in rng.integers(0, 64, 2))
    values = _tone_table()[index] + _noise_tile(h, w)[oy:oy + h, ox:ox + w]
    return np.clip(values + 0.5, 0, 255).astype(np.uint8)
