"""Pinhole camera intrinsics with lens distortion: load/save, project, deproject.

Conventions: pixel coordinates ``(u, v)`` with ``u`` to the right and ``v`` down,
the centre of the top-left pixel at ``(0, 0)``; camera coordinates ``(x, y, z)``
in metres with ``z`` along the optical axis (the same as OpenCV and librealsense).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Mapping, Sequence, Tuple

import numpy as np

from pomona.errors import CameraError

__all__ = ["Intrinsics", "DISTORTION_MODELS"]

#: ``none``: pinhole; ``brown_conrady``: OpenCV's k1 k2 p1 p2 k3 (applied by project,
#: inverted iteratively by deproject); ``inverse_brown_conrady``: librealsense's
#: RS2_DISTORTION_INVERSE_BROWN_CONRADY (applied by deproject, inverted by project);
#: ``modified_brown_conrady``: RS2_DISTORTION_MODIFIED_BROWN_CONRADY.
DISTORTION_MODELS = ("none", "brown_conrady", "inverse_brown_conrady", "modified_brown_conrady")


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Intrinsics of the camera whose image pixels the depth is registered to.

    Attributes:
        width, height: image size in pixels.
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels.
        model: one of :data:`DISTORTION_MODELS`.
        coeffs: five distortion coefficients ``(k1, k2, p1, p2, k3)``.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "none"
    coeffs: Tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise CameraError(f"image size must be positive, got {self.width}x{self.height}")
        for name in ("fx", "fy"):
            value = float(getattr(self, name))
            if not np.isfinite(value) or value <= 0:
                raise CameraError(f"{name} must be a positive number, got {getattr(self, name)!r}")
        for name in ("cx", "cy"):
            if not np.isfinite(float(getattr(self, name))):
                raise CameraError(f"{name} must be finite, got {getattr(self, name)!r}")
        if self.model not in DISTORTION_MODELS:
            raise CameraError(f"unknown distortion model {self.model!r}; expected one of {DISTORTION_MODELS}")
        coeffs = tuple(float(c) for c in self.coeffs)
        if len(coeffs) < 5:
            coeffs = coeffs + (0.0,) * (5 - len(coeffs))
        if len(coeffs) != 5 or not all(np.isfinite(coeffs)):
            raise CameraError(f"expected 5 finite distortion coefficients, got {self.coeffs!r}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "coeffs", coeffs)

    # ------------------------------------------------------------------ geometry
    @property
    def size(self) -> Tuple[int, int]:
        """``(width, height)``."""
        return (self.width, self.height)

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def deproject(self, u: Any, v: Any, z: Any) -> np.ndarray:
        """Pixel ``(u, v)`` at depth ``z`` (metres along the optical axis) -> ``(..., 3)`` points.

        Vectorised: ``u``, ``v`` and ``z`` broadcast against each other.
        """
        u, v, z = np.broadcast_arrays(np.asarray(u, np.float64), np.asarray(v, np.float64), np.asarray(z, np.float64))
        x = (u - self.cx) / self.fx
        y = (v - self.cy) / self.fy
        if self.model != "none":
            x, y = self._undistort_normalized(x, y)
        return np.stack([x * z, y * z, z], axis=-1)

    def project(self, xyz: Any) -> np.ndarray:
        """Points ``(..., 3)`` in camera coordinates -> pixels ``(..., 2)`` as ``(u, v)``."""
        xyz = np.asarray(xyz, np.float64)
        if xyz.shape[-1:] != (3,):
            raise CameraError(f"project() expects points of shape (..., 3), got {xyz.shape}")
        with np.errstate(divide="ignore", invalid="ignore"):
            x = xyz[..., 0] / xyz[..., 2]
            y = xyz[..., 1] / xyz[..., 2]
        if self.model != "none":
            x, y = self._distort_normalized(x, y)
        return np.stack([x * self.fx + self.cx, y * self.fy + self.cy], axis=-1)

    def _distort_normalized(self, x: np.ndarray, y: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError  # filled in by the distortion work

    def _undistort_normalized(self, x: np.ndarray, y: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera at another resolution (same field of view, pixel-centre convention kept)."""
        sx, sy = width / self.width, height / self.height
        return dataclasses.replace(
            self,
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "model": self.model,
            "coeffs": list(self.coeffs),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: Any = None) -> "Intrinsics":
        try:
            return cls(
                width=data["width"],
                height=data["height"],
                fx=data["fx"],
                fy=data["fy"],
                cx=data["cx"],
                cy=data["cy"],
                model=data.get("model", "none"),
                coeffs=tuple(data.get("coeffs", (0.0,) * 5)),
            )
        except KeyError as exc:
            raise CameraError(f"intrinsics lack the key {exc.args[0]!r}", source) from None
        except (TypeError, ValueError) as exc:
            raise CameraError(f"malformed intrinsics ({exc})", source) from None
        except CameraError as exc:
            raise CameraError(exc.problem, source) from None

    def save(self, path: "os.PathLike[str] | str") -> None:
        """Write JSON atomically."""
        from pomona.utils.io import atomic_write_text

        atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: "os.PathLike[str] | str") -> "Intrinsics":
        try:
            with open(path, "r", encoding="utf-8") as fh:
                data = json.load(fh)
        except FileNotFoundError:
            raise CameraError("intrinsics file not found", path) from None
        except (OSError, UnicodeDecodeError) as exc:
            raise CameraError(f"cannot read intrinsics ({exc})", path) from None
        except json.JSONDecodeError as exc:
            raise CameraError(f"malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}", path) from None
        if not isinstance(data, dict):
            raise CameraError("intrinsics JSON must be an object", path)
        return cls.from_dict(data, source=path)
