"""Readers for colour images, depth maps and registered RGB-D frames.

Every reader returns pomona's conventions (colour ``uint8[H, W, 3]`` RGB, depth ``float32[H, W]``
metres with ``0`` = no depth, never NaN) or raises a :class:`~pomona.errors.DataError` subclass
naming the file: a missing, unreadable or truncated file, a depth image of the wrong dtype or of
an absurd range for its declared unit, and colour / depth / intrinsics that disagree in size.
"""

from __future__ import annotations

import os

# OpenCV reads OpenEXR only when this is set before the codec is first used.
os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import json  # noqa: E402
import re  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple, Union  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from pomona.camera import Intrinsics  # noqa: E402
from pomona.data.frame import RGBDFrame  # noqa: E402
from pomona.data._image_header import FORMAT_NAMES, HeaderError, header_size  # noqa: E402
from pomona.data.limits import Limits, check_pixels, get_limits, read_file, resolve_limits  # noqa: E402
from pomona.errors import CameraError, DepthError, EmptyDatasetError, ImageReadError, SizeMismatchError, short_repr  # noqa: E402

__all__ = [
    "read_color",
    "read_depth",
    "load_frame",
    "read_frame_folder",
    "FrameFolder",
    "DEPTH_UNITS",
    "COLOR_EXTENSIONS",
    "DEPTH_EXTENSIONS",
]

PathLike = Union[str, "os.PathLike[str]"]

#: metres per stored unit for each accepted ``unit`` name.
DEPTH_UNITS = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001, "100um": 1e-4, "um": 1e-6}
_UNIT_ALIASES = {
    "metre": "m", "meter": "m", "metres": "m", "meters": "m",
    "centimetre": "cm", "centimeter": "cm", "millimetre": "mm", "millimeter": "mm", "millimetres": "mm",
    "millimeters": "mm", "micrometre": "um", "micrometer": "um", "µm": "um",
}
COLOR_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
DEPTH_EXTENSIONS = (".png", ".tif", ".tiff", ".exr", ".npy", ".mat", ".pgm")

#: A depth map whose farthest valid value is nearer than this (in metres, after applying the declared
#: unit) cannot come from a depth camera: the unit is almost certainly wrong (e.g. metres stored as mm).
MIN_PLAUSIBLE_MAX_DEPTH = 0.05
#: ... and farther than this means the same in the other direction (e.g. millimetres declared as metres).
MAX_PLAUSIBLE_DEPTH = 100.0


# ---------------------------------------------------------------------------------------- files
def _read_bytes(path: PathLike, error: type, kind: str = "image", limits: Optional[Limits] = None) -> bytes:
    """A regular file's bytes within the size limit of ``kind`` (see :mod:`pomona.data.limits`)."""
    return read_file(path, error, kind=kind, what="file", limits=limits)


def _check_complete(data: bytes, path: PathLike, error: type) -> None:
    """Catch truncated PNG / JPEG files, which OpenCV may decode partially without complaint.

    A complete PNG has its IEND chunk after the last IDAT; a complete JPEG has its end-of-image
    marker after the last start-of-scan (scan data cannot contain it). Trailing bytes that some
    tools append after the image are allowed.
    """
    if not data:
        raise error("file is empty", path)
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        if data.rfind(b"IEND") < max(data.rfind(b"IDAT"), 8):
            raise error("truncated PNG (no IEND chunk after the image data)", path)
    elif data.startswith(b"\xff\xd8"):
        if data.rfind(b"\xff\xd9") < max(data.rfind(b"\xff\xda"), 2):
            raise error("truncated JPEG (no end-of-image marker after the image data)", path)


def check_header(data: bytes, path: PathLike, error: type, limits: Optional[Limits] = None, what: str = "image") -> None:
    """The size an encoded image declares in its header, checked against ``max_image_pixels``
    before anything is decoded (OpenCV allocates the declared size first). A format the header
    parser does not know is refused: it could declare any size."""
    try:
        size = header_size(data)
    except HeaderError as exc:
        raise error(f"cannot decode {what} ({exc})", path) from None
    if size is None:
        raise error(f"cannot decode {what} (unknown format, corrupt or truncated file; expected {FORMAT_NAMES})", path)
    lim = limits or get_limits()
    if size.pixels > lim.max_image_pixels:
        raise error(
            f"{what} header declares {size.width}x{size.height}"
            + (f" ({size.pixels:,} pixels in all parts)" if size.pixels != size.width * size.height else "")
            + f", over the {lim.describe('max_image_pixels')}",
            path,
        )
    if size.width == 0 or size.height == 0:
        raise error(f"{what} is empty ({size.width}x{size.height} pixels)", path)


def decode_image(data: bytes, path: PathLike, error: type, flags: int = cv2.IMREAD_UNCHANGED,
                 limits: Optional[Limits] = None, what: str = "image") -> np.ndarray:
    """``cv2.imdecode`` (default ``IMREAD_UNCHANGED``: keeps 16-bit / float data and alpha, no EXIF
    rotation) after the completeness and header-size checks; every failure is ``error`` naming ``path``."""
    _check_complete(data, path, error)
    check_header(data, path, error, limits, what)
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as exc:
        raise error(f"cannot decode {what} ({str(exc).strip().splitlines()[-1]})", path) from None
    if image is None:
        raise error(f"cannot decode {what} (unknown format, corrupt or truncated file)", path)
    if image.size == 0:
        raise error(f"{what} is empty ({'x'.join(map(str, image.shape))} pixels)", path)
    check_pixels(image.shape[1], image.shape[0], path, error, what=what, limits=limits)
    return image


_decode = decode_image


# ---------------------------------------------------------------------------------------- colour
def read_color(path: PathLike, *, limits: Union[None, Limits, Dict[str, Any]] = None) -> np.ndarray:
    """Read a colour image as ``uint8[H, W, 3]`` in RGB order.

    Grey images are repeated over three channels, an alpha channel is dropped, 16-bit colour is
    brought to 8 bits (``/ 257``, so 65535 -> 255) and float colour is taken as 0..1. Pixels are as
    stored (EXIF orientation is not applied, so annotations and depth stay registered).

    Args:
        limits: :class:`~pomona.data.limits.Limits` (or a dict of changes) instead of the ones in
            force: ``max_image_bytes`` for the file, ``max_image_pixels`` for the header and the image.

    Raises:
        ImageReadError: missing, unreadable, truncated, empty or not an image; not a regular file;
            over the file-size or pixel limit.
    """
    lim = resolve_limits(limits)
    image = decode_image(_read_bytes(path, ImageReadError, "image", lim), path, ImageReadError, limits=lim)
    if image.ndim == 2:
        image = image[:, :, None]
    channels = image.shape[2]
    if channels not in (1, 3, 4):
        raise ImageReadError(f"colour image with {channels} channels; expected 1, 3 or 4", path)
    image = _to_uint8(image, path)
    if channels == 1:
        return np.ascontiguousarray(np.repeat(image, 3, axis=2))
    code = cv2.COLOR_BGR2RGB if channels == 3 else cv2.COLOR_BGRA2RGB
    return cv2.cvtColor(image, code)


def _to_uint8(image: np.ndarray, path: PathLike) -> np.ndarray:
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        return ((image.astype(np.uint32) + 128) // 257).astype(np.uint8)
    if image.dtype in (np.float32, np.float64):
        finite = np.nan_to_num(image, nan=0.0, posinf=1.0, neginf=0.0)
        return (np.clip(finite, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    raise ImageReadError(f"unsupported colour dtype {image.dtype}", path)


# ---------------------------------------------------------------------------------------- depth
def _metres_per_unit(
    scale: Optional[float], unit: Optional[str], floating: bool, path: PathLike
) -> Tuple[float, str]:
    """The factor from stored values to metres and a description of it for messages."""
    if scale is not None:
        try:
            scale = float(scale)
        except (TypeError, ValueError):
            raise DepthError(f"depth scale must be a number, got {short_repr(scale)}", path) from None
        except OverflowError:  # an int too large for a float (e.g. 10**400)
            raise DepthError(
                f"depth scale is too large ({short_repr(scale)}); expected metres per unit, e.g. 0.001 for millimetres",
                path,
            ) from None
        if not np.isfinite(scale) or scale <= 0:
            raise DepthError(f"depth scale must be a positive number of metres per unit, got {scale}", path)
        if not _MIN_SCALE <= scale <= _MAX_SCALE:  # depth is float32: a scale outside its range is 0 or inf
            raise DepthError(
                f"depth scale {scale:g} m/unit is outside the range float32 depth can hold "
                f"({_MIN_SCALE:.3g} .. {_MAX_SCALE:.3g}); expected e.g. 0.001 for millimetres",
                path,
            )
        return scale, f"scale {scale:g} m/unit"
    if unit is None:
        unit = "m" if floating else "mm"
    key = _UNIT_ALIASES.get(str(unit).strip().lower(), str(unit).strip().lower())
    if key not in DEPTH_UNITS:
        raise DepthError(f"unknown depth unit {unit!r}; expected one of {sorted(DEPTH_UNITS)}", path)
    return DEPTH_UNITS[key], f"unit {key!r}"


_MIN_SCALE = float(np.finfo(np.float32).tiny)
_MAX_SCALE = float(np.finfo(np.float32).max)


def _load_depth_array(path: Path, lim: Limits) -> np.ndarray:
    suffix = path.suffix.lower()
    if suffix == ".npy":
        array = _load_npy(path, lim)
    elif suffix == ".mat":
        array = _load_mat(path, lim)
    elif suffix == ".exr":
        array = _load_exr(path, lim)
    else:
        data = _read_bytes(path, DepthError, "depth", lim)
        return _single_channel(decode_image(data, path, DepthError, limits=lim, what="depth image"), path)
    if array.ndim >= 2:
        check_pixels(array.shape[1], array.shape[0], path, DepthError, what="depth", limits=lim)
    return array


def _single_channel(image: np.ndarray, path: PathLike) -> np.ndarray:
    if image.ndim == 3:
        if image.shape[2] == 1:
            return image[:, :, 0]
        colour = image[..., :3]  # an alpha channel may differ
        if image.dtype.kind == "f" and all(np.array_equal(colour[..., 0], colour[..., i], equal_nan=True)
                                           for i in range(1, colour.shape[2])):
            return image[..., 0]  # grey float depth (EXR) can come back replicated over channels
        raise DepthError(
            f"depth must be a single-channel image, got {image.shape[2]} channels (a colourised depth view?)", path
        )
    return image


def _load_npy(path: Path, lim: Limits) -> np.ndarray:
    data = _read_bytes(path, DepthError, "depth", lim)
    import io as _io

    _check_npy_header(data, path, lim)
    try:
        array = np.load(_io.BytesIO(data), allow_pickle=False)
    except Exception as exc:  # numpy raises ValueError/EOFError/OSError/... on malformed headers
        raise DepthError(f"not a readable .npy array ({type(exc).__name__}: {exc})", path) from None
    if not isinstance(array, np.ndarray):
        raise DepthError("expected a single .npy array, got an archive of several", path)
    if array.ndim == 3 and array.shape[-1] == 1:
        array = array[..., 0]
    return array


def _check_npy_header(data: bytes, path: PathLike, lim: Limits) -> None:
    """The shape a .npy header declares, checked before numpy allocates it (numpy allocates the
    declared array before it finds the data missing)."""
    import io as _io

    fh = _io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
    except Exception:  # malformed: np.load reports it below
        return
    if len(shape) not in (2, 3) or (len(shape) == 3 and shape[2] != 1):
        raise DepthError(f"depth must be a 2-D array, got shape {tuple(shape)}", path)
    check_pixels(shape[1], shape[0], path, DepthError, what="depth array", limits=lim)
    if len(data) < int(np.prod(shape, dtype=np.float64) * dtype.itemsize):
        raise DepthError(f"truncated .npy file (shape {tuple(shape)} needs more data than the file holds)", path)


def _load_exr(path: Path, lim: Limits) -> np.ndarray:
    """OpenEXR through the ``OpenEXR`` package when installed (OpenCV's pip wheels >= 5 lack EXR),
    else through OpenCV (which needs OPENCV_IO_ENABLE_OPENEXR, set at the top of this module)."""
    data = _read_bytes(path, DepthError, "depth", lim)
    try:
        import OpenEXR
    except ImportError:
        if not cv2.haveImageReader(os.fspath(path)):
            raise DepthError("this OpenCV cannot read OpenEXR; pip install 'pomona[formats]' to read .exr depth", path) from None
        return _single_channel(decode_image(data, path, DepthError, limits=lim, what="depth image"), path)
    if not data.startswith(b"\x76\x2f\x31\x01"):
        raise DepthError("not an OpenEXR file (bad magic number)", path)
    check_header(data, path, DepthError, lim, "depth image")  # every part's size, before OpenEXR allocates
    try:
        with OpenEXR.File(os.fspath(path)) as exr:
            channels = {name: np.asarray(channel.pixels) for name, channel in exr.channels().items()}
    except Exception as exc:  # the bindings raise RuntimeError / ValueError / TypeError on corrupt files
        raise DepthError(f"cannot decode OpenEXR ({type(exc).__name__}: {exc})", path) from None
    for name in ("Z", "depth", "Y", "R", "RGB", "RGBA"):
        if name in channels:
            array = channels[name]
            break
    else:
        if len(channels) != 1:
            raise DepthError(f"OpenEXR file with channels {sorted(channels)}; expected one depth channel", path)
        array = next(iter(channels.values()))
    return _single_channel(array, path)


def _load_mat(path: Path, lim: Limits) -> np.ndarray:
    """MATLAB .mat as written by the Azure Kinect tools: the variable ``transformed_depth``."""
    try:
        import scipy.io
    except ImportError:
        raise DepthError("reading .mat depth needs scipy (pip install 'pomona[formats]')", path) from None
    _check_mat5_structure(_read_bytes(path, DepthError, "depth", lim), path, lim)
    try:
        variables = scipy.io.loadmat(str(path))
    except NotImplementedError:
        raise DepthError("MATLAB v7.3 (HDF5) .mat files are not supported; save with -v7", path) from None
    except Exception as exc:  # scipy raises ValueError/TypeError/MatReadError/... on corrupt files
        raise DepthError(f"not a readable MATLAB .mat file ({type(exc).__name__}: {exc})", path) from None
    names = [name for name in variables if not name.startswith("__")]
    if "transformed_depth" in variables:
        array = variables["transformed_depth"]
    else:
        arrays = [n for n in names if isinstance(variables[n], np.ndarray) and variables[n].ndim == 2]
        if len(arrays) != 1:
            raise DepthError(f"no variable 'transformed_depth' in the .mat file (it holds {names})", path)
        array = variables[arrays[0]]
    if not isinstance(array, np.ndarray):
        raise DepthError("the depth variable in the .mat file is not an array", path)
    return array


_MI_MATRIX, _MI_COMPRESSED = 14, 15
_MI_TYPES = {1, 2, 3, 4, 5, 6, 7, 9, 12, 13, 14, 15, 16, 17, 18}  # MAT v5 data types (8, 10, 11 reserved)
_MI_INT8, _MI_INT32, _MI_UINT32 = 1, 5, 6


def _check_mat5_structure(data: bytes, path: PathLike, lim: Optional[Limits] = None) -> None:
    """Check the MAT v5 element tree before scipy parses the file.

    scipy's compiled MAT reader trusts element types and sizes and crashes the interpreter
    (segfault) on, e.g., an element of unknown data type (seen with scipy 1.17); a corrupt
    file must be an error instead. Files that are not MAT v5 (v4, v7.3) are left to scipy, which
    reads those in Python or refuses them. Compressed elements may expand to ``max_depth_bytes``
    in all (a zlib bomb must not fill the memory).
    """
    if len(data) < 128 or data[126:128] not in (b"IM", b"MI"):
        return
    endian = "<" if data[126:128] == b"IM" else ">"
    lim = lim or get_limits()
    _check_mat5_elements(memoryview(data)[128:], endian, path, level=0, budget=[lim.max_depth_bytes], lim=lim)


def _mat5_elements(buffer: memoryview, endian: str, path: PathLike):
    """Yield ``(type, body)`` of the data elements in ``buffer``, checking that each one fits."""
    import struct

    pos = 0
    while pos < len(buffer):
        if len(buffer) - pos < 8:
            raise DepthError("truncated or corrupt MATLAB .mat file (incomplete data element)", path)
        mtype, nbytes = struct.unpack(endian + "II", buffer[pos : pos + 8])
        if mtype >> 16:  # "small data element": 1-4 bytes packed in the tag itself
            mtype, nbytes = mtype & 0xFFFF, mtype >> 16
            if nbytes > 4 or mtype in (_MI_MATRIX, _MI_COMPRESSED):
                raise DepthError("corrupt MATLAB .mat file (bad small data element)", path)
            start, end, step = pos + 4, pos + 4 + nbytes, 8
        else:
            start, end = pos + 8, pos + 8 + nbytes
            step = 8 + nbytes + (0 if mtype == _MI_COMPRESSED else -(8 + nbytes) % 8)
        if mtype not in _MI_TYPES:
            raise DepthError(f"corrupt MATLAB .mat file (unknown data type {mtype})", path)
        if end > len(buffer):
            raise DepthError("truncated or corrupt MATLAB .mat file (a data element runs past its end)", path)
        yield mtype, buffer[start:end]
        pos += step


def _check_mat5_elements(buffer: memoryview, endian: str, path: PathLike, level: int, budget: List[int],
                         lim: Limits) -> None:
    import zlib

    for mtype, body in _mat5_elements(buffer, endian, path):
        if mtype == _MI_COMPRESSED:
            if level > 0:
                raise DepthError("corrupt MATLAB .mat file (nested compressed element)", path)
            inflater = zlib.decompressobj()
            try:
                inner = inflater.decompress(body, budget[0] + 1)
            except zlib.error:
                raise DepthError("corrupt MATLAB .mat file (compressed data does not decompress)", path) from None
            if len(inner) > budget[0]:
                raise DepthError(f"compressed .mat data expands past the {lim.describe('max_depth_bytes')}", path)
            if not inflater.eof:
                raise DepthError("corrupt MATLAB .mat file (compressed data does not decompress)", path)
            budget[0] -= len(inner)
            _check_mat5_elements(memoryview(inner), endian, path, level + 1, budget, lim)
        elif mtype == _MI_MATRIX:
            _check_mat5_matrix(body, endian, path, level)


_MI_NUMERIC_SIZES = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 9: 8, 12: 8, 13: 8}  # bytes per value
_MX_NUMERIC_CLASSES = range(6, 16)  # double, single, int8 ... uint64


def _check_mat5_matrix(body: memoryview, endian: str, path: PathLike, level: int) -> None:
    import struct

    if not len(body):
        return  # an empty matrix element is legal
    parts = list(_mat5_elements(body, endian, path))
    # every matrix starts with its flags (2 x uint32), dimensions (int32) and name (int8)
    kinds = [kind for kind, _ in parts[:3]]
    if kinds != [_MI_UINT32, _MI_INT32, _MI_INT8] or len(parts[0][1]) != 8 or len(parts[1][1]) % 4:
        raise DepthError("corrupt MATLAB .mat file (malformed matrix header)", path)
    array_class = struct.unpack(endian + "I", parts[0][1][:4])[0] & 0xFF
    if not 1 <= array_class <= 17:
        raise DepthError(f"corrupt MATLAB .mat file (unknown array class {array_class})", path)
    if array_class in _MX_NUMERIC_CLASSES:
        dims = struct.unpack(f"{endian}{len(parts[1][1]) // 4}i", parts[1][1])
        count = int(np.prod(dims, dtype=np.int64)) if all(d >= 0 for d in dims) else -1
        for kind, part in parts[3:]:  # real (and imaginary) values: numeric, one per element
            if kind not in _MI_NUMERIC_SIZES or len(part) != count * _MI_NUMERIC_SIZES[kind]:
                raise DepthError("corrupt MATLAB .mat file (array data does not match its size)", path)
    elif level < 4:  # cells and structs hold matrices; deeper nesting is not depth data
        for kind, part in parts[3:]:
            if kind == _MI_MATRIX:
                _check_mat5_matrix(part, endian, path, level + 1)


def read_depth(path: PathLike, *, scale: Optional[float] = None, unit: Optional[str] = None,
               limits: Union[None, Limits, Dict[str, Any]] = None) -> np.ndarray:
    """Read a depth map as ``float32[H, W]`` metres, ``0`` = no depth.

    Formats: 16-bit (or 32-bit integer) PNG/TIFF/PGM, float TIFF / OpenEXR, ``.npy`` (2-D integer or
    float array) and the MATLAB ``.mat`` of the Azure Kinect tools (variable ``transformed_depth``;
    needs scipy).

    Args:
        path: the file.
        scale: metres per stored unit (a RealSense ``depth_scale``, e.g. ``0.001`` or ``0.00025``);
            overrides ``unit``.
        unit: the unit of the stored values: ``"mm"``, ``"m"``, ``"cm"``, ``"um"``, ``"100um"``.
            ``None`` means the storage's convention: millimetres for integer data (16-bit PNG, Kinect
            .mat), metres for floating-point data (float TIFF / EXR / .npy).
        limits: :class:`~pomona.data.limits.Limits` (or a dict of changes) instead of the ones in
            force: ``max_depth_bytes`` for the file, ``max_image_pixels`` for the header and the array.

    NaN, infinite and negative stored values become 0; the result never holds NaN or inf.

    Raises:
        DepthError: missing / unreadable / truncated file, not a regular file, over the file-size or
            pixel limit, 8-bit or multi-channel image (not depth), a scale that is not a positive
            float32 number or makes values overflow, or values implausible for the declared unit
            (farthest valid depth under 5 cm or over 100 m).
    """
    path = Path(path)
    lim = resolve_limits(limits)
    raw = _load_depth_array(path, lim)
    if raw.ndim != 2 or raw.size == 0:
        raise DepthError(f"depth must be a 2-D array, got shape {raw.shape}", path)
    if raw.dtype == np.bool_ or raw.dtype == np.uint8 or raw.dtype == np.int8:
        raise DepthError(
            f"{raw.dtype} depth cannot hold metric depth; expected 16-bit integer (e.g. millimetres) or float", path
        )
    if raw.dtype.kind not in "uif":
        raise DepthError(f"unsupported depth dtype {raw.dtype}", path)
    metres_per_unit, declared = _metres_per_unit(scale, unit, raw.dtype.kind == "f", path)
    with np.errstate(over="ignore", invalid="ignore"):  # overflowing values become inf, refused below
        depth = _to_metres(raw, metres_per_unit)
    bad = ~np.isfinite(depth)
    if bad.any() and (raw.dtype.kind != "f" or (bad & np.isfinite(raw)).any()):
        raise DepthError(f"stored depth values overflow float32 metres with {declared}", path)
    if raw.dtype.kind in "if":
        # NaN / inf / negative mean "no reading" in every tool we know; 0 is ours.
        depth[bad | (depth < 0)] = 0.0
    _check_depth_range(depth, declared, path)
    return depth


def _to_metres(raw: np.ndarray, metres_per_unit: float) -> np.ndarray:
    """``float32`` metres without a float64 temporary; dividing by 1000 (not multiplying by 0.001)
    keeps millimetre values correctly rounded."""
    if metres_per_unit == 1.0:
        return raw.astype(np.float32)
    units_per_metre = 1.0 / metres_per_unit
    if abs(units_per_metre - round(units_per_metre)) < 1e-9 * units_per_metre:
        return np.divide(raw, np.float32(round(units_per_metre)), dtype=np.float32)
    return np.multiply(raw, np.float32(metres_per_unit), dtype=np.float32)


def _check_depth_range(depth: np.ndarray, declared: str, path: PathLike) -> None:
    farthest = float(depth.max())
    if farthest == 0.0:
        return  # no valid pixel at all: legal (a frame facing the sky)
    if farthest > MAX_PLAUSIBLE_DEPTH:
        raise DepthError(
            f"depth reaches {farthest:.4g} m with {declared}; over {MAX_PLAUSIBLE_DEPTH:g} m is implausible "
            "for a depth camera (are the values in millimetres? pass unit='mm' or the right scale)",
            path,
        )
    if farthest < MIN_PLAUSIBLE_MAX_DEPTH:
        raise DepthError(
            f"all depth is within {farthest * 1000:.3g} mm with {declared}; the values look like metres "
            "(pass unit='m' or the right scale)",
            path,
        )


# ---------------------------------------------------------------------------------------- frames
def _resolve_intrinsics(intrinsics: Union[None, Intrinsics, PathLike]) -> Optional[Intrinsics]:
    if intrinsics is None or isinstance(intrinsics, Intrinsics):
        return intrinsics
    if isinstance(intrinsics, (str, os.PathLike)):
        return Intrinsics.load(intrinsics)
    raise CameraError(f"intrinsics must be an Intrinsics, a JSON path or None, got {type(intrinsics).__name__}")


def load_frame(
    color_path: PathLike,
    depth_path: Optional[PathLike] = None,
    intrinsics: Union[None, Intrinsics, PathLike] = None,
    *,
    depth_scale: Optional[float] = None,
    depth_unit: Optional[str] = None,
    resize_depth: bool = False,
    frame_id: Optional[str] = None,
    timestamp: Optional[float] = None,
    limits: Union[None, Limits, Dict[str, Any]] = None,
) -> RGBDFrame:
    """Read one registered colour + depth pair into an :class:`RGBDFrame`.

    Args:
        color_path: colour image (see :func:`read_color`).
        depth_path: depth registered to the colour image (see :func:`read_depth`), or ``None``.
        intrinsics: of the colour camera: an :class:`Intrinsics`, a JSON path (any form
            :meth:`Intrinsics.load` reads) or ``None``.
        depth_scale, depth_unit: passed to :func:`read_depth` as ``scale`` / ``unit``.
        resize_depth: when colour and depth differ in size, resize depth to the colour size with
            nearest-neighbour (never interpolating between depths) instead of raising.
        frame_id: defaults to the colour file's stem.
        limits: :class:`~pomona.data.limits.Limits` (or a dict of changes) for both files.

    Raises:
        SizeMismatchError: colour and depth (without ``resize_depth``) or colour and intrinsics
            differ in size.
    """
    lim = resolve_limits(limits)
    rgb = read_color(color_path, limits=lim)
    height, width = rgb.shape[:2]
    depth = None
    if depth_path is not None:
        depth = read_depth(depth_path, scale=depth_scale, unit=depth_unit, limits=lim)
        if depth.shape != (height, width):
            if not resize_depth:
                raise SizeMismatchError(
                    f"depth is {depth.shape[1]}x{depth.shape[0]} but the colour image {os.fspath(color_path)} "
                    f"is {width}x{height} (registered depth must match; resize_depth=True resizes it)",
                    depth_path,
                )
            depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST_EXACT)
    camera = _resolve_intrinsics(intrinsics)
    if camera is not None and camera.size != (width, height):
        source = intrinsics if not isinstance(intrinsics, Intrinsics) else color_path
        raise SizeMismatchError(
            f"intrinsics are for {camera.width}x{camera.height} but the colour image {os.fspath(color_path)} is "
            f"{width}x{height} (use Intrinsics.scaled() if the image was resized)",
            source,
        )
    return RGBDFrame(
        rgb=rgb,
        depth=depth,
        intrinsics=camera,
        frame_id=frame_id if frame_id is not None else Path(color_path).stem,
        timestamp=timestamp,
    )


# ---------------------------------------------------------------------------------------- folders
#: colour / depth file-name suffixes of the flat layout, most specific first.
COLOR_SUFFIXES = ("_color", "_colour", "_rgb", "_C")
DEPTH_SUFFIXES = ("_depth_mm", "_D_png16mm", "_depth", "_D")
_SUBFOLDERS = (("color", "depth"), ("colour", "depth"), ("rgb", "depth"))


def _split_suffix(stem: str, suffixes: Sequence[str]) -> Optional[str]:
    for suffix in suffixes:
        if stem.endswith(suffix) and len(stem) > len(suffix):
            return stem[: -len(suffix)]
    return None


def _index(
    files: Sequence[Path], suffixes: Optional[Sequence[str]], extensions: Sequence[str]
) -> Dict[str, Path]:
    """``{stem: path}`` of the files with one of ``extensions`` (and, if given, one of ``suffixes``)."""
    found: Dict[str, Path] = {}
    for file in files:
        if file.suffix.lower() not in extensions or file.name.startswith("."):
            continue
        key = file.stem if suffixes is None else _split_suffix(file.stem, suffixes)
        if key is not None:
            found.setdefault(key, file)
    return found


def _natural_key(text: str) -> List[Any]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)]


class FrameFolder(Sequence[RGBDFrame]):
    """A folder of RGB-D frames, read lazily one frame per ``[i]``; see :func:`read_frame_folder`.

    Attributes:
        folder: the folder.
        pairs: ``(frame_id, color_path, depth_path | None)`` per frame, in natural name order.
        unpaired: files that look like colour or depth but have no partner (skipped).
        intrinsics: shared by all frames, or ``None``.
    """

    def __init__(
        self,
        folder: Path,
        pairs: List[Tuple[str, Path, Optional[Path]]],
        unpaired: List[Path],
        intrinsics: Optional[Intrinsics],
        depth_scale: Optional[float],
        depth_unit: Optional[str],
        resize_depth: bool,
        limits: Optional[Limits] = None,
    ):
        self.folder = folder
        self.pairs = pairs
        self.unpaired = unpaired
        self.intrinsics = intrinsics
        self.depth_scale = depth_scale
        self.depth_unit = depth_unit
        self.resize_depth = resize_depth
        self.limits = limits

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        frame_id, color_path, depth_path = self.pairs[index]
        return load_frame(
            color_path,
            depth_path,
            self.intrinsics,
            depth_scale=self.depth_scale,
            depth_unit=self.depth_unit,
            resize_depth=self.resize_depth,
            frame_id=frame_id,
            limits=getattr(self, "limits", None),
        )

    def __iter__(self) -> Iterator[RGBDFrame]:
        for index in range(len(self)):
            yield self[index]

    def __repr__(self) -> str:
        has_intrinsics = "yes" if self.intrinsics else "no"
        return f"FrameFolder({os.fspath(self.folder)!r}, {len(self)} frames, intrinsics={has_intrinsics})"


def _depth_unit_from_json(path: Path) -> Tuple[Optional[float], Optional[str]]:
    """``depth_scale`` (m/unit) or ``depth_unit`` declared beside the intrinsics, if any."""
    from pomona.camera import _read_text  # regular files only, size-capped: a FIFO cannot block here

    try:
        data = json.loads(_read_text(path))
    except (CameraError, ValueError, RecursionError):
        return None, None  # Intrinsics.load has already reported real problems
    if not isinstance(data, dict):
        return None, None
    scale = data.get("depth_scale")
    if isinstance(scale, (int, float)) and not isinstance(scale, bool):
        try:
            return float(scale), None
        except OverflowError:  # a JSON integer of hundreds of digits
            raise CameraError(
                f"depth_scale in the intrinsics file is too large ({short_repr(scale)}); expected metres per "
                "unit, e.g. 0.001",
                path,
            ) from None
    unit = data.get("depth_unit")
    if isinstance(unit, str):
        word = re.split(r"[\s,;(]", unit.strip().lower(), maxsplit=1)[0]
        word = _UNIT_ALIASES.get(word, word)
        if word in DEPTH_UNITS:
            return None, word
        raise CameraError(f"unknown depth_unit {unit!r} in the intrinsics file", path)
    return None, None


def read_frame_folder(
    folder: PathLike,
    *,
    intrinsics: Union[None, Intrinsics, PathLike] = None,
    depth_scale: Optional[float] = None,
    depth_unit: Optional[str] = None,
    resize_depth: bool = False,
    require_depth: bool = True,
    limits: Union[None, Limits, Dict[str, Any]] = None,
) -> FrameFolder:
    """Pair the colour and depth files of a folder into a lazy sequence of :class:`RGBDFrame`.

    Layouts (files are paired by their stem, the name without the suffix / extension)::

        folder/                              folder/
          intrinsics.json                      intrinsics.json
          color/<stem>.png|jpg                 <stem>_color.png|jpg    (or _colour, _rgb, _C)
          depth/<stem>.png|npy|tif|exr|mat     <stem>_depth.png        (or _depth_mm, _D_png16mm, _D)

    ``rgb/`` or ``colour/`` may stand for ``color/``. The Azure Kinect layouts in ``shared/data``
    (``*_color.png`` + ``*_depth_mm.png``; ``*_C.png`` + ``*_D_png16mm.png``) are the flat one.
    ``intrinsics.json`` (any form :meth:`Intrinsics.load` reads) applies to every frame; it may
    also declare ``"depth_scale"`` (metres per unit) or ``"depth_unit"`` (``"mm"``, ``"millimetre"``,
    ...), used unless ``depth_scale`` / ``depth_unit`` are passed. Without it frames have no intrinsics.

    Args:
        intrinsics: overrides ``intrinsics.json``.
        require_depth: skip colour files without a depth partner (listed in ``.unpaired``); with
            ``False`` they become colour-only frames.
        limits: :class:`~pomona.data.limits.Limits` (or a dict of changes) for every frame; by
            default the limits in force when the folder is opened.

    Raises:
        ImageReadError: the folder does not exist.
        EmptyDatasetError: no frame found.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ImageReadError("frame folder not found" if not folder.exists() else "expected a folder", folder)
    color_files, depth_files = _find_layout(folder)
    pairs: List[Tuple[str, Path, Optional[Path]]] = []
    unpaired: List[Path] = []
    for stem in sorted(set(color_files) | set(depth_files), key=_natural_key):
        color, depth = color_files.get(stem), depth_files.get(stem)
        if color is not None and (depth is not None or not require_depth):
            pairs.append((stem, color, depth))
        else:
            unpaired.append(color or depth)  # type: ignore[arg-type]
    if not pairs:
        raise EmptyDatasetError(
            "no colour/depth frame pairs found (expected color/<stem>.png + depth/<stem>.png or "
            "<stem>_color.png + <stem>_depth.png; see read_frame_folder)",
            folder,
        )
    camera = _resolve_intrinsics(intrinsics)
    json_path = folder / "intrinsics.json"
    if json_path.exists() and not json_path.is_dir():  # a pipe or device named so is refused by Intrinsics.load
        if camera is None:
            camera = Intrinsics.load(json_path)
        if depth_scale is None and depth_unit is None:
            depth_scale, depth_unit = _depth_unit_from_json(json_path)
    return FrameFolder(folder, pairs, unpaired, camera, depth_scale, depth_unit, resize_depth, resolve_limits(limits))


def _find_layout(folder: Path) -> Tuple[Dict[str, Path], Dict[str, Path]]:
    for color_name, depth_name in _SUBFOLDERS:
        if (folder / color_name).is_dir() and (folder / depth_name).is_dir():
            colors = _index(sorted((folder / color_name).iterdir()), None, COLOR_EXTENSIONS)
            depths = _index(sorted((folder / depth_name).iterdir()), None, DEPTH_EXTENSIONS)
            return colors, depths
    files = sorted(p for p in folder.iterdir() if p.is_file())
    return _index(files, COLOR_SUFFIXES, COLOR_EXTENSIONS), _index(files, DEPTH_SUFFIXES, DEPTH_EXTENSIONS)
