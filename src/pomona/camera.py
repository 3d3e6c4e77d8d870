"""Pinhole camera intrinsics with lens distortion: load/save, project, deproject.

Build them from pomona's JSON, a RealSense intrinsics object or dict (:meth:`Intrinsics.from_realsense`),
a ROS ``sensor_msgs/CameraInfo`` (:meth:`Intrinsics.from_camera_info`) or Open3D's
``PinholeCameraIntrinsic`` JSON (:meth:`Intrinsics.from_open3d`); :meth:`Intrinsics.load` reads any of
these JSON forms.

Conventions: pixel coordinates ``(u, v)`` with ``u`` to the right and ``v`` down,
the centre of the top-left pixel at ``(0, 0)``; camera coordinates ``(x, y, z)``
in metres with ``z`` along the optical axis (the same as OpenCV and librealsense).
"""

from __future__ import annotations

import dataclasses
import json
import os
import reprlib
import stat
from typing import Any, Mapping, Sequence, Tuple

import numpy as np

from pomona.errors import CameraError

__all__ = ["Intrinsics", "DISTORTION_MODELS", "REALSENSE_DISTORTIONS", "MAX_IMAGE_SIDE",
           "MAX_INTRINSICS_FILE_BYTES", "MAX_INTRINSICS_NESTING"]

#: Largest image side (pixels) intrinsics may describe; the largest camera sensors are about 15000 px across.
MAX_IMAGE_SIDE = 100_000
#: Intrinsics files larger than this are refused before they are parsed (a real one is under 2 KB).
MAX_INTRINSICS_FILE_BYTES = 1 << 20
#: Lists and objects nested deeper than this in an intrinsics file are refused (the forms read here
#: nest at most 4 levels).
MAX_INTRINSICS_NESTING = 16
#: Focal lengths below this fraction of the image side (a field of view over 177 degrees) are refused.
_MAX_PRINCIPAL_OFFSET_FOCALS = 4.0
_MIN_FOCAL_PER_SIDE = 0.01
#: How many ``intrinsics`` wrappers :meth:`Intrinsics.from_mapping` unwraps.
_MAX_UNWRAP = 4
#: Keys that make a mapping one of the forms :meth:`Intrinsics.from_mapping` reads (so it is not unwrapped).
_FORM_KEYS = ("intrinsic_matrix", "camera_matrix", "K", "k", "ppx", "fx", "cx")

#: ``none``: pinhole.
#: ``brown_conrady``: OpenCV's k1 k2 p1 p2 k3 (``cv2.projectPoints``); ``project`` applies the
#: polynomial, ``deproject`` inverts it iteratively.
#: ``inverse_brown_conrady`` / ``modified_brown_conrady``: librealsense's RS2_DISTORTION_INVERSE_BROWN_CONRADY
#: and RS2_DISTORTION_MODIFIED_BROWN_CONRADY. Since librealsense 2.5x (checked against pyrealsense2 2.59,
#: ``src/rs.cpp``) both *project* with the "modified" polynomial (tangential terms applied to the radially
#: distorted point, r^2 of the ideal point) and inverse Brown-Conrady *deprojects* by inverting it
#: iteratively. Older ``rsutil.h`` applied the polynomial directly in deproject; we follow the current
#: library so that numbers agree with the RealSense SDK users run. librealsense cannot deproject
#: modified Brown-Conrady at all (it returns the pinhole ray); we invert it like the inverse model.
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
        width, height = _whole_pixels("width", self.width), _whole_pixels("height", self.height)
        if width <= 0 or height <= 0:
            raise CameraError(f"image size must be positive, got {width}x{height}")
        if width > MAX_IMAGE_SIDE or height > MAX_IMAGE_SIDE:
            raise CameraError(f"image size {width}x{height} is implausible (at most {MAX_IMAGE_SIDE} px a side)")
        values = {name: _real(name, getattr(self, name)) for name in ("fx", "fy", "cx", "cy")}
        for name, size in (("fx", width), ("fy", height)):
            if not np.isfinite(values[name]) or values[name] <= 0:
                raise CameraError(f"{name} must be a positive number, got {_show(getattr(self, name))}")
            if values[name] < _MIN_FOCAL_PER_SIDE * size:
                raise CameraError(f"{name}={values[name]:g} px is implausible for an image {size} px across (a "
                                  f"field of view over 177 degrees, which a pinhole camera cannot have): wrong units?")
        for name in ("cx", "cy"):
            if not np.isfinite(values[name]):
                raise CameraError(f"{name} must be finite, got {_show(getattr(self, name))}")
        if not isinstance(self.model, str) or self.model not in DISTORTION_MODELS:
            raise CameraError(f"unknown distortion model {_show(self.model)}; expected one of {DISTORTION_MODELS}")
        coeffs = _coefficients(self.coeffs)
        object.__setattr__(self, "width", width)
        object.__setattr__(self, "height", height)
        for name, value in values.items():
            object.__setattr__(self, name, value)
        object.__setattr__(self, "coeffs", coeffs)
        for name, value, size, f in (("cx", self.cx, self.width, self.fx), ("cy", self.cy, self.height, self.fy)):
            # A crop moves the principal point off the image (a 20 px crop at the right edge of a 640 px frame
            # has cx ~ -280), never more than a few focal lengths (4 f: the optical axis 76 degrees off the
            # nearest edge) nor more than the image's own size where that is larger.
            margin = max(size, _MAX_PRINCIPAL_OFFSET_FOCALS * f)
            if not -margin <= value <= size + margin:
                raise CameraError(f"principal point {name}={value:g} is implausible for an image {size} px "
                                  f"across with focal length {f:g} px (expected within [{-margin:g}, "
                                  f"{size + margin:g}]): wrong units or swapped fields?")
        if self.model != "none":
            self._check_distortion_invertible()

    def _check_distortion_invertible(self) -> None:
        """Undistort a 9x9 grid over the whole image: every point finite and the grid still ordered
        (x grows along each row, y down each column); otherwise the coefficients fold the image (e.g.
        ``brown_conrady`` k1 = -2) and deprojection would give NaN or mirrored points."""
        u, v = np.meshgrid(np.linspace(0, self.width - 1, 9), np.linspace(0, self.height - 1, 9))
        with np.errstate(all="ignore"):
            x, y = self._undistort_normalized((u - self.cx) / self.fx, (v - self.cy) / self.fy)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))
                and np.all(np.diff(x, axis=1) > 0) and np.all(np.diff(y, axis=0) > 0)):
            raise CameraError(f"distortion {self.model} {list(self.coeffs)} is not invertible over the "
                              f"{self.width}x{self.height} image (it folds the image, so deprojection would give "
                              f"NaN or mirrored points): check the coefficients and their order")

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
        """Ideal normalised coordinates -> distorted ones (the direction ``project`` needs)."""
        if self.model == "brown_conrady":
            return _brown_conrady(x, y, self.coeffs)
        if self.model in ("inverse_brown_conrady", "modified_brown_conrady"):
            return _modified_brown_conrady(x, y, self.coeffs)
        return x, y

    def _undistort_normalized(self, x: np.ndarray, y: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Distorted normalised coordinates -> ideal ones (the direction ``deproject`` needs)."""
        if self.model == "brown_conrady":
            return _invert(_brown_conrady, x, y, self.coeffs)
        if self.model in ("inverse_brown_conrady", "modified_brown_conrady"):
            return _invert(_modified_brown_conrady, x, y, self.coeffs)
        return x, y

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
                coeffs=data.get("coeffs", (0.0,) * 5),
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
    def from_realsense(cls, intrinsics: Any, source: Any = None) -> "Intrinsics":
        """From a ``pyrealsense2.intrinsics`` object or a dict of its fields.

        Fields: ``width, height, fx, fy, ppx, ppy, model, coeffs``; ``model`` may be an
        ``rs2.distortion`` member, its integer value, or a name such as ``"inverse_brown_conrady"``,
        ``"RS2_DISTORTION_INVERSE_BROWN_CONRADY"`` or ``"Inverse Brown Conrady"``.
        """
        model = _realsense_model_name(_field(intrinsics, "model", source=source, required=False), source)
        coeffs = _field(intrinsics, "coeffs", source=source, required=False)
        try:
            return cls(
                width=_field(intrinsics, "width", source=source),
                height=_field(intrinsics, "height", source=source),
                fx=_field(intrinsics, "fx", source=source),
                fy=_field(intrinsics, "fy", source=source),
                cx=_field(intrinsics, "ppx", "cx", source=source),
                cy=_field(intrinsics, "ppy", "cy", source=source),
                model=model,
                coeffs=(0.0,) * 5 if coeffs is None else coeffs,
            )
        except (TypeError, ValueError) as exc:
            raise CameraError(f"malformed RealSense intrinsics ({exc})", source) from None
        except CameraError as exc:
            raise CameraError(exc.problem, source) from None

    @classmethod
    def from_camera_info(cls, msg: Any, source: Any = None) -> "Intrinsics":
        """From a ROS ``sensor_msgs/CameraInfo`` (ROS 1 ``K``/``D`` or ROS 2 ``k``/``d``) or its dict.

        ``plumb_bob`` becomes ``brown_conrady``; ``rational_polynomial`` is accepted only when its
        k4..k6 are zero (we model five coefficients) and ``equidistant`` (fisheye) is refused.
        Uses ``K``, i.e. the intrinsics of the unrectified image the message describes.
        """
        k = _field(msg, "K", "k", source=source)
        d = _field(msg, "D", "d", source=source, required=False)
        distortion = _field(msg, "distortion_model", source=source, required=False) or ""
        if not isinstance(distortion, str):
            raise CameraError(f"CameraInfo distortion_model must be a name, got {_show(distortion)}", source)
        distortion = distortion.strip().lower()
        k = _numbers(k, "CameraInfo K", source)
        d = _numbers([] if d is None else d, "CameraInfo D", source)
        if k.size != 9:
            raise CameraError(f"CameraInfo K must hold 9 numbers, got {k.size}", source)
        if distortion in ("", "none") and not d.any():
            model, coeffs = "none", (0.0,) * 5
        elif distortion in ("plumb_bob", "rational_polynomial"):
            if d.size > 5 and d[5:].any():
                raise CameraError(
                    f"distortion_model {distortion!r} with non-zero k4..k6 {d[5:].tolist()} is not supported "
                    "(pomona models k1 k2 p1 p2 k3 only); recalibrate with plumb_bob or undistort the images",
                    source,
                )
            model, coeffs = "brown_conrady", tuple(d[:5])
        else:
            raise CameraError(
                f"unsupported CameraInfo distortion_model {distortion!r} (supported: plumb_bob, "
                "rational_polynomial with k4..k6 = 0, or none)",
                source,
            )
        try:
            return cls(
                width=_field(msg, "width", source=source),
                height=_field(msg, "height", source=source),
                fx=k[0], fy=k[4], cx=k[2], cy=k[5], model=model, coeffs=coeffs,
            )
        except (TypeError, ValueError) as exc:
            raise CameraError(f"malformed CameraInfo ({exc})", source) from None
        except CameraError as exc:
            raise CameraError(exc.problem, source) from None

    @classmethod
    def from_open3d(cls, data: Mapping[str, Any], source: Any = None) -> "Intrinsics":
        """From Open3D's ``PinholeCameraIntrinsic`` JSON: ``width``, ``height`` and the 3x3
        ``intrinsic_matrix`` stored column-major (``[fx, 0, 0, 0, fy, 0, cx, cy, 1]``)."""
        matrix = _numbers(_field(data, "intrinsic_matrix", source=source), "intrinsic_matrix", source)
        if matrix.size != 9:
            raise CameraError(f"intrinsic_matrix must hold 9 numbers, got {matrix.size}", source)
        matrix = matrix.reshape(3, 3).T  # column-major -> row-major K
        try:
            return cls(
                width=_field(data, "width", source=source),
                height=_field(data, "height", source=source),
                fx=matrix[0, 0], fy=matrix[1, 1], cx=matrix[0, 2], cy=matrix[1, 2],
            )
        except (TypeError, ValueError) as exc:
            raise CameraError(f"malformed Open3D intrinsics ({exc})", source) from None
        except CameraError as exc:
            raise CameraError(exc.problem, source) from None

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: Any = None) -> "Intrinsics":
        """Recognise which of the supported dict forms ``data`` is and build from it.

        Our own (``fx, fy, cx, cy``), RealSense (``ppx, ppy``), ROS CameraInfo (``K``/``k``), ROS
        camera_calibration YAML (``camera_matrix``) and Open3D (``intrinsic_matrix``). A dict with a
        single nested object under ``intrinsics`` is unwrapped (up to 4 such wrappers).
        """
        for _ in range(_MAX_UNWRAP + 1):
            if not isinstance(data, Mapping):
                raise CameraError("intrinsics must be a JSON object", source)
            nested = data.get("intrinsics")
            if not isinstance(nested, Mapping) or any(key in data for key in _FORM_KEYS):
                return cls._from_form(data, source)
            merged = dict(nested)
            for key in ("width", "height"):
                if key not in merged and key in data:
                    merged[key] = data[key]
            data = merged
        raise CameraError(f"intrinsics nested under more than {_MAX_UNWRAP} 'intrinsics' keys", source)

    @classmethod
    def _from_form(cls, data: Mapping[str, Any], source: Any) -> "Intrinsics":
        if "intrinsic_matrix" in data:
            return cls.from_open3d(data, source)
        if "camera_matrix" in data:  # ROS camera_calibration's YAML (ost.yaml)
            return cls.from_camera_info(_calibration_yaml_to_camera_info(data, source), source)
        if ("K" in data or "k" in data) and "fx" not in data:
            return cls.from_camera_info(data, source)
        if "ppx" in data:
            return cls.from_realsense(data, source)
        if "fx" in data or "cx" in data:
            return cls.from_dict(data, source)
        raise CameraError(
            "unrecognised intrinsics: expected fx/fy/cx/cy (pomona), ppx/ppy (RealSense), K (ROS CameraInfo) "
            "or intrinsic_matrix (Open3D)",
            source,
        )

    @classmethod
    def from_any_json(cls, path: "os.PathLike[str] | str") -> "Intrinsics":
        """Read a JSON (or, by its ``.yaml``/``.yml`` suffix, YAML) file in any form :meth:`from_mapping`
        recognises.

        Files over :data:`MAX_INTRINSICS_FILE_BYTES`, nested more than :data:`MAX_INTRINSICS_NESTING`
        levels deep or (YAML) with aliases are refused with a :class:`CameraError` naming the file.
        """
        text = _read_text(path)
        if str(path).lower().endswith((".yaml", ".yml")):
            data = _parse_yaml(text, path)
        else:
            try:
                data = json.loads(text)
            except json.JSONDecodeError as exc:
                raise CameraError(f"malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}", path) from None
            except RecursionError:
                raise CameraError(f"malformed JSON (nested more than {MAX_INTRINSICS_NESTING} levels deep)",
                                  path) from None
            except ValueError as exc:  # e.g. an integer of more than 4300 digits
                raise CameraError(f"malformed JSON ({exc})", path) from None
        _check_nesting(data, path)
        return cls.from_mapping(data, source=path)

    @classmethod
    def load(cls, path: "os.PathLike[str] | str") -> "Intrinsics":
        """Read intrinsics JSON: pomona's own form, or a RealSense, ROS CameraInfo or Open3D dict
        (or a ROS camera_calibration ``.yaml``)."""
        return cls.from_any_json(path)


# ---------------------------------------------------------------------- value checks
_SHOW = reprlib.Repr()
_SHOW.maxstring = _SHOW.maxother = 40
_SHOW.maxlevel = 3


def _show(value: Any) -> str:
    """A short ``repr`` of a user's value for a message (bounded however large or deep it is)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**30:
        return f"an integer of about {int(value.bit_length() * 0.30103) + 1} digits"
    return _SHOW.repr(value)


def _whole_pixels(name: str, value: Any) -> int:
    """An image side as an ``int``: integers (also numpy's), integral floats and digit strings;
    CameraError for anything else (bool, NaN, inf, 640.5, "abc", None, a list)."""
    if isinstance(value, (bool, np.bool_)):
        raise CameraError(f"{name} must be a whole number of pixels, got {value!r}")
    if isinstance(value, (int, np.integer)):
        return int(value)
    try:
        if isinstance(value, str):
            return int(value.strip())
        number = float(value)
    except (TypeError, ValueError, OverflowError):
        raise CameraError(f"{name} must be a whole number of pixels, got {_show(value)}") from None
    if not np.isfinite(number) or number != int(number):
        raise CameraError(f"{name} must be a whole number of pixels, got {_show(value)}")
    return int(number)


def _real(name: str, value: Any) -> float:
    """A number as a ``float`` (numeric strings too); CameraError for bool, None, lists, text and
    integers too large for a float. NaN and inf pass: the caller says what it needs."""
    if isinstance(value, (bool, np.bool_)):
        raise CameraError(f"{name} must be a number, got {value!r}")
    try:
        return float(value)
    except OverflowError:
        raise CameraError(f"{name} is too large: {_show(value)}") from None
    except (TypeError, ValueError):
        raise CameraError(f"{name} must be a number, got {_show(value)}") from None


def _numbers(value: Any, what: str, source: Any, limit: int = 64) -> np.ndarray:
    """A flat list (or 3x3 rows, or an array) of at most ``limit`` numbers as ``float64[n]``;
    CameraError naming ``what`` and ``source`` for anything else, however large or deep it is."""
    if isinstance(value, np.ndarray):
        if value.size > limit:
            raise CameraError(f"{what} must hold at most {limit} numbers, got {value.size}", source)
        items = value.reshape(-1).tolist()
    elif isinstance(value, (str, bytes, Mapping)) or not hasattr(value, "__len__") or not hasattr(value, "__iter__"):
        raise CameraError(f"{what} must be a list of numbers, got {_show(value)}", source)
    else:
        if len(value) > limit:
            raise CameraError(f"{what} must hold at most {limit} numbers, got {len(value)}", source)
        items = []
        for item in value:  # one level of rows, as in [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
            if isinstance(item, (list, tuple, np.ndarray)):
                row = item.reshape(-1).tolist() if isinstance(item, np.ndarray) else list(item)
                if len(items) + len(row) > limit:
                    raise CameraError(f"{what} must hold at most {limit} numbers", source)
                items.extend(row)
            else:
                items.append(item)
    try:
        return np.array([_real(f"{what} entry", v) for v in items], np.float64)
    except CameraError as exc:
        raise CameraError(exc.problem, source) from None


def _coefficients(coeffs: Any) -> Tuple[float, float, float, float, float]:
    """Up to five finite distortion coefficients (missing ones are 0) as a tuple of floats."""
    if (isinstance(coeffs, (str, bytes, Mapping)) or not hasattr(coeffs, "__len__")
            or (isinstance(coeffs, np.ndarray) and coeffs.ndim != 1)):
        raise CameraError(f"distortion coefficients must be a list of at most 5 numbers, got {_show(coeffs)}")
    if len(coeffs) > 5:
        raise CameraError(f"expected 5 finite distortion coefficients, got {len(coeffs)}: {_show(coeffs)}")
    values = tuple(_real("a distortion coefficient", c) for c in coeffs) + (0.0,) * (5 - len(coeffs))
    if not all(np.isfinite(values)):
        raise CameraError(f"expected 5 finite distortion coefficients, got {_show(coeffs)}")
    return values  # type: ignore[return-value]


# ---------------------------------------------------------------------- distortion polynomials
_UNDISTORT_MAX_ITERATIONS = 20
_UNDISTORT_TOLERANCE = 1e-12  # in normalised image coordinates (~1e-9 px)


def _radial(r2: np.ndarray, coeffs: Sequence[float]) -> np.ndarray:
    k1, k2, _, _, k3 = coeffs
    return 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))


def _brown_conrady(x: np.ndarray, y: np.ndarray, coeffs: Sequence[float]) -> Tuple[np.ndarray, np.ndarray]:
    """OpenCV's 5-coefficient model: ideal ``(x, y)`` -> distorted, tangential terms on the ideal point."""
    _, _, p1, p2, _ = coeffs
    r2 = x * x + y * y
    radial = _radial(r2, coeffs)
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y)
    return xd, yd


def _modified_brown_conrady(x: np.ndarray, y: np.ndarray, coeffs: Sequence[float]) -> Tuple[np.ndarray, np.ndarray]:
    """librealsense's variant: tangential terms on the radially distorted point, with r^2 of the ideal one."""
    _, _, p1, p2, _ = coeffs
    r2 = x * x + y * y
    radial = _radial(r2, coeffs)
    xr, yr = x * radial, y * radial
    xd = xr + 2.0 * p1 * xr * yr + p2 * (r2 + 2.0 * xr * xr)
    yd = yr + 2.0 * p2 * xr * yr + p1 * (r2 + 2.0 * yr * yr)
    return xd, yd


def _jacobian(distort, x: np.ndarray, y: np.ndarray, coeffs: Sequence[float], h: float = 1e-7):
    """Central-difference Jacobian ``d(xd, yd) / d(x, y)`` as its four entries."""
    ax, ay = distort(x + h, y, coeffs)
    bx, by = distort(x - h, y, coeffs)
    cx, cy = distort(x, y + h, coeffs)
    dx, dy = distort(x, y - h, coeffs)
    return (ax - bx) / (2 * h), (cx - dx) / (2 * h), (ay - by) / (2 * h), (cy - dy) / (2 * h)


def _invert(distort, xd: np.ndarray, yd: np.ndarray, coeffs: Sequence[float]) -> Tuple[np.ndarray, np.ndarray]:
    """Solve ``distort(x, y) = (xd, yd)`` for the ideal point by Newton's method, vectorised.

    Starts at the distorted point (distortion is small near the centre) and uses a central-difference
    Jacobian, so one solver serves every forward model. Points without a solution on the lens's
    one-to-one branch (where the polynomial folds back: Jacobian not positive) come back as NaN
    rather than as a wrong, mirrored ray.
    """
    x, y = xd.copy(), yd.copy()
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for _ in range(_UNDISTORT_MAX_ITERATIONS):
            fx, fy = distort(x, y, coeffs)
            rx, ry = fx - xd, fy - yd
            if not (np.abs(rx) > _UNDISTORT_TOLERANCE).any() and not (np.abs(ry) > _UNDISTORT_TOLERANCE).any():
                break
            j11, j12, j21, j22 = _jacobian(distort, x, y, coeffs)
            det = j11 * j22 - j12 * j21
            x = x - (j22 * rx - j12 * ry) / det
            y = y - (j11 * ry - j21 * rx) / det
        fx, fy = distort(x, y, coeffs)
        j11, j12, j21, j22 = _jacobian(distort, x, y, coeffs)
        ok = (np.abs(fx - xd) <= 1e-9) & (np.abs(fy - yd) <= 1e-9) & (j11 * j22 - j12 * j21 > 0) & (j11 > 0) & (j22 > 0)
    if not ok.all():
        x = np.where(ok, x, np.nan)
        y = np.where(ok, y, np.nan)
    return x, y


# ---------------------------------------------------------------------- foreign formats
#: librealsense ``rs2_distortion`` enum values and names -> our model names (None: not supported).
REALSENSE_DISTORTIONS = {
    0: "none",
    1: "modified_brown_conrady",
    2: "inverse_brown_conrady",
    3: None,  # ftheta
    4: "brown_conrady",
    5: None,  # kannala_brandt4
}
_REALSENSE_NAMES = {
    "none": "none",
    "modified_brown_conrady": "modified_brown_conrady",
    "inverse_brown_conrady": "inverse_brown_conrady",
    "brown_conrady": "brown_conrady",
    "ftheta": None,
    "kannala_brandt4": None,
}


def _realsense_model_name(model: Any, source: Any) -> str:
    """Map an ``rs2.distortion`` member, its int value or any spelling of its name to ours."""
    if model is None:
        return "none"
    name = getattr(model, "name", None)  # pyrealsense2 enum member
    if isinstance(name, str):
        model = name
    elif not isinstance(model, (str, int, np.integer)) and hasattr(model, "value"):
        model = model.value
    if isinstance(model, (int, np.integer)) and not isinstance(model, bool):
        if int(model) not in REALSENSE_DISTORTIONS:
            raise CameraError(f"unknown RealSense distortion value {int(model)}", source)
        ours = REALSENSE_DISTORTIONS[int(model)]
        key = str(int(model))
    elif not isinstance(model, str):
        raise CameraError(f"unknown RealSense distortion model {_show(model)}", source)
    else:
        key = model.strip().lower().replace(" ", "_").replace("-", "_")
        for prefix in ("rs2_distortion_", "distortion."):
            if key.startswith(prefix):
                key = key[len(prefix):]
        if key not in _REALSENSE_NAMES:
            raise CameraError(f"unknown RealSense distortion model {model!r}", source)
        ours = _REALSENSE_NAMES[key]
    if ours is None:
        raise CameraError(f"the RealSense distortion model {key!r} (fisheye) is not supported", source)
    return ours


def _read_text(path: Any) -> str:
    """The text of an intrinsics file, read no further than :data:`MAX_INTRINSICS_FILE_BYTES` (+1 byte
    to tell a larger file). Only a regular file is read (links followed), as the data readers do
    (:mod:`pomona.data.limits`): a FIFO would block ``open`` forever, a device such as ``/dev/zero``
    never ends. The file is opened non-blocking and checked again after opening, so a path swapped
    for a pipe in between cannot block either."""
    not_regular = "intrinsics file is not a regular file (a device, pipe or socket); refusing to read it"
    try:
        info = os.stat(path)
        if stat.S_ISDIR(info.st_mode):
            raise CameraError("expected an intrinsics file, got a folder", path)
        if not stat.S_ISREG(info.st_mode):
            raise CameraError(not_regular, path)
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
        with open(fd, "rb") as fh:
            if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
                raise CameraError(not_regular, path)
            raw = fh.read(MAX_INTRINSICS_FILE_BYTES + 1)
    except FileNotFoundError:
        raise CameraError("intrinsics file not found", path) from None
    except IsADirectoryError:
        raise CameraError("expected an intrinsics file, got a folder", path) from None
    except OSError as exc:
        raise CameraError(f"cannot read intrinsics ({exc.strerror or exc})", path) from None
    except (ValueError, TypeError) as exc:  # an embedded NUL byte, a path of the wrong type
        raise CameraError(f"invalid intrinsics path ({exc})", repr(path)[:200]) from None
    if len(raw) > MAX_INTRINSICS_FILE_BYTES:
        raise CameraError(f"intrinsics file is larger than {MAX_INTRINSICS_FILE_BYTES / 2**20:g} MiB "
                          "(pomona.camera.MAX_INTRINSICS_FILE_BYTES): not an intrinsics file", path)
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CameraError(f"cannot read intrinsics ({exc})", path) from None


def _parse_yaml(text: str, path: Any) -> Any:
    import yaml

    class NoAliasLoader(yaml.SafeLoader):
        """Safe YAML without aliases: an intrinsics file has no use for them, and ``*a`` repeated
        inside nested lists is a small file that expands to a huge structure."""

        def compose_node(self, parent, index):
            if self.check_event(yaml.AliasEvent):
                raise yaml.composer.ComposerError(None, None, "aliases (*name) are not allowed in intrinsics files",
                                                  self.peek_event().start_mark)
            return super().compose_node(parent, index)

    try:
        return yaml.load(text, Loader=NoAliasLoader)  # noqa: S506 (a SafeLoader)
    except yaml.YAMLError as exc:
        mark, problem = getattr(exc, "problem_mark", None), getattr(exc, "problem", None)
        where = f" at line {mark.line + 1} column {mark.column + 1}" if mark is not None else ""
        raise CameraError(f"malformed YAML{where} ({problem or str(exc).splitlines()[0]})", path) from None
    except RecursionError:
        raise CameraError(f"malformed YAML (nested more than {MAX_INTRINSICS_NESTING} levels deep)", path) from None
    except (ValueError, TypeError, OverflowError) as exc:  # a value its constructor cannot build (2001-13-45)
        raise CameraError(f"malformed YAML ({exc})", path) from None


def _check_nesting(data: Any, path: Any) -> None:
    """CameraError when lists / objects in ``data`` nest deeper than :data:`MAX_INTRINSICS_NESTING`
    (checked without recursion, so it cannot itself overflow the stack)."""
    stack = [(data, 1)]
    while stack:
        value, depth = stack.pop()
        children = value.values() if isinstance(value, Mapping) else value if isinstance(value, list) else ()
        for child in children:
            if isinstance(child, (Mapping, list)):
                if depth + 1 > MAX_INTRINSICS_NESTING:
                    raise CameraError(f"malformed intrinsics (nested more than {MAX_INTRINSICS_NESTING} levels deep)",
                                      path)
                stack.append((child, depth + 1))


def _calibration_yaml_to_camera_info(data: Mapping[str, Any], source: Any) -> dict:
    """ROS camera_calibration YAML (``image_width``, ``camera_matrix: {data}``, ...) -> CameraInfo dict."""

    def matrix(key: str, required: bool = True) -> Any:
        value = data.get(key)
        if isinstance(value, Mapping):
            value = value.get("data")
        if value is None and required:
            raise CameraError(f"calibration YAML lacks {key}.data", source)
        return value

    return {
        "width": data.get("image_width", data.get("width")),
        "height": data.get("image_height", data.get("height")),
        "K": matrix("camera_matrix"),
        "D": matrix("distortion_coefficients", required=False) or [],
        "distortion_model": data.get("distortion_model", "plumb_bob"),
    }


def _field(obj: Any, *names: str, source: Any = None, required: bool = True) -> Any:
    """``obj[name]`` or ``obj.name`` for the first of ``names`` present."""
    for name in names:
        if isinstance(obj, Mapping):
            if name in obj:
                return obj[name]
        elif hasattr(obj, name):
            return getattr(obj, name)
    if required:
        raise CameraError(f"intrinsics lack the field {names[0]!r}", source)
    return None
