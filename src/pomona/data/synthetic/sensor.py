"""The depth sensor: noise, dropouts, range limits, edge holes, side borders, misregistration.

Input is the exact depth (z along the optical axis) of the ray cast; output is what a device
delivers registered to the colour image: ``float32`` metres with 0 = no reading.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict

import numpy as np

from pomona.data.synthetic.cameras import CameraPreset
from pomona.errors import ConfigError

__all__ = ["SensorModel", "apply_sensor"]


@dataclasses.dataclass(frozen=True)
class SensorModel:
    """Switches and strengths of the depth effects (the camera preset supplies range and noise).

    Attributes:
        noise: add Gaussian noise with sigma = a + b z^2.
        quantize_m: round depth to this step (0.001 = the 16-bit mm PNG's resolution; 0 = off).
        dark_dropout: probability of no depth on very dark pixels (luminance below ``dark_level``).
        dark_level: luminance 0..1 of "very dark".
        specular_dropout: probability of no depth on specular highlights (term above ``specular_level``).
        specular_level: specular term that counts as a highlight.
        edge_dropout: probability of no depth at a depth discontinuity (per pixel on either side).
        edge_jump: relative depth step that counts as a discontinuity.
        random_dropout: probability of an isolated hole anywhere.
        sunlight_dropout: for active time-of-flight and lidar cameras in sunshine, the probability of
            no depth on the brightest pixels (ambient infrared swamps the signal; the Azure Kinect
            orchard frame in ``shared/data`` keeps only ~25 % of its pixels). Stereo gains from sun.
        side_border: ``None`` = the camera preset's value; else the fraction of the width without
            depth on each side.
        misregistration_px: largest shift (pixels, each axis) of depth relative to colour; the
            shift is drawn per scene.
        range_limits: drop depth outside the preset's range.
    """

    noise: bool = True
    quantize_m: float = 0.001
    dark_dropout: float = 0.6
    dark_level: float = 0.02
    specular_dropout: float = 0.7
    specular_level: float = 0.25
    edge_dropout: float = 0.35
    edge_jump: float = 0.04
    random_dropout: float = 0.003
    sunlight_dropout: float = 0.8
    side_border: float | None = None
    misregistration_px: int = 0
    range_limits: bool = True

    def __post_init__(self) -> None:
        for name in ("dark_dropout", "specular_dropout", "edge_dropout", "random_dropout", "sunlight_dropout"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"sensor option {name} must be a probability in [0, 1], got {value!r}")
        if self.side_border is not None and not 0.0 <= self.side_border < 0.5:
            raise ConfigError(f"sensor option side_border must be in [0, 0.5), got {self.side_border!r}")
        if self.misregistration_px < 0 or self.quantize_m < 0:
            raise ConfigError("sensor options misregistration_px and quantize_m must be >= 0")

    @classmethod
    def ideal(cls) -> "SensorModel":
        """Exact depth: no noise, no quantisation, no dropouts, no borders (range limits only)."""
        return cls(noise=False, quantize_m=0.0, dark_dropout=0.0, specular_dropout=0.0, edge_dropout=0.0,
                   random_dropout=0.0, sunlight_dropout=0.0, side_border=0.0, misregistration_px=0,
                   range_limits=False)

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)


def _discontinuities(z: np.ndarray, jump: float) -> np.ndarray:
    """``bool[H, W]`` pixels whose 4-neighbour differs by more than ``jump`` relative depth."""
    finite = np.where(np.isfinite(z), z, 1e3)
    edge = np.zeros(z.shape, bool)
    dv = np.abs(np.diff(finite, axis=0)) > jump * np.minimum(finite[1:], finite[:-1])
    du = np.abs(np.diff(finite, axis=1)) > jump * np.minimum(finite[:, 1:], finite[:, :-1])
    edge[1:] |= dv
    edge[:-1] |= dv
    edge[:, 1:] |= du
    edge[:, :-1] |= du
    return edge


def apply_sensor(
    exact_depth: np.ndarray, luminance: np.ndarray, specular: np.ndarray, camera: CameraPreset,
    model: SensorModel, rng: np.random.Generator, lighting: str = "overcast",
) -> np.ndarray:
    """Exact z -> the depth a device would report.

    Args:
        exact_depth: ``float32[H, W]`` z in metres, ``inf`` where the ray escapes (sky).
        luminance: ``float32[H, W]`` 0..1 image brightness (dark surfaces return no signal).
        specular: ``float32[H, W]`` specular term (highlights saturate the sensor).
        camera: range and noise figures.
        model: which effects to apply.
        rng: the scene's sensor generator.
        lighting: the scene's lighting kind (``sun`` enables the sunlight dropout of ToF / lidar).

    Returns:
        ``float32[H, W]`` metres, 0 = no depth.
    """
    h, w = exact_depth.shape
    z = exact_depth.astype(np.float32, copy=True)
    valid = np.isfinite(z)
    if model.range_limits:
        valid &= (z >= camera.min_range) & (z <= camera.max_range)
    uniform = rng.random((h, w), dtype=np.float32)  # one draw per pixel, shared by the dropouts
    if model.dark_dropout > 0:
        valid &= ~((luminance < model.dark_level) & (uniform < model.dark_dropout))
    if model.specular_dropout > 0:
        valid &= ~((specular > model.specular_level) & (uniform < model.specular_dropout))
    if model.edge_dropout > 0:
        valid &= ~(_discontinuities(z, model.edge_jump) & (uniform < model.edge_dropout))
    if model.sunlight_dropout > 0 and lighting == "sun" and camera.kind in ("tof", "lidar"):
        # An independent draw: bright sunlit surfaces lose depth in blotches, not salt and pepper.
        blotch = _blotches(rng, h, w)
        chance = np.clip((luminance - 0.25) * 2.5, 0, 1) * model.sunlight_dropout
        valid &= ~(blotch < chance)
    if model.random_dropout > 0:
        valid &= uniform < 1.0 - model.random_dropout
    z = np.where(valid, z, 0.0).astype(np.float32)
    if model.noise:
        sigma = camera.noise_a + camera.noise_b * z * z
        z = np.where(valid, z + rng.standard_normal((h, w), dtype=np.float32) * sigma, 0.0).astype(np.float32)
        z = np.maximum(z, 0.0)
    if model.quantize_m > 0:
        z = (np.round(z / model.quantize_m) * model.quantize_m).astype(np.float32)
    border = camera.side_border if model.side_border is None else model.side_border
    if border > 0:
        cols = int(round(border * w))
        z[:, :cols] = 0.0
        z[:, w - cols:] = 0.0
    if model.misregistration_px > 0:
        m = model.misregistration_px
        dx, dy = (int(v) for v in rng.integers(-m, m + 1, 2))
        z = _shift(z, dx, dy)
    return z


def _blotches(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """``float32[H, W]`` spatially correlated uniform-ish noise in 0..1 (blurred white noise, ranked)."""
    import cv2

    small = rng.random((max(h // 8, 2), max(w // 8, 2)), dtype=np.float32)
    field = cv2.resize(cv2.GaussianBlur(small, (0, 0), 1.0), (w, h), interpolation=cv2.INTER_LINEAR)
    lo, hi = float(field.min()), float(field.max())
    return (field - lo) / max(hi - lo, 1e-6)


def _shift(image: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """Shift by whole pixels, filling with 0 (no depth) where nothing moves in."""
    out = np.zeros_like(image)
    h, w = image.shape
    src = image[max(0, -dy):h - max(0, dy), max(0, -dx):w - max(0, dx)]
    out[max(0, dy):max(0, dy) + src.shape[0], max(0, dx):max(0, dx) + src.shape[1]] = src
    return out
