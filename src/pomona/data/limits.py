"""Resource limits for every dataset and image reader: a small file never costs unbounded memory or time.

A dataset file is data, never trusted to be reasonable: a 22 KB Labelme json may declare a
60000x60000 image, a label PNG may hold 130,000 instance ids, a COCO ``depth_file`` may name
``/dev/zero``. Every reader in :mod:`pomona.data` checks the limits below *before* it allocates
(image headers and declared sizes are checked before decoding; instance counts before masks are
made) and raises a :class:`~pomona.errors.DataError` subclass that names the file, the limit and how
to raise it.

Limits (field of :class:`Limits`, default, environment variable):

================================  =========================  ===================================
``max_image_pixels``              ``2**27`` (134,217,728;    ``POMONA_MAX_IMAGE_PIXELS``
                                  e.g. 16384 x 8192)
``max_instances``                 ``10_000`` per image       ``POMONA_MAX_INSTANCES``
``max_mask_pixels``               ``2**30`` (1 GiB of        ``POMONA_MAX_MASK_PIXELS``
                                  ``bool`` masks per image:
                                  instances x height x width)
``max_classes``                   ``10_000``                 ``POMONA_MAX_CLASSES``
``max_image_bytes``               ``2**30`` (1 GiB)          ``POMONA_MAX_IMAGE_BYTES``
``max_depth_bytes``               ``2**30`` (1 GiB)          ``POMONA_MAX_DEPTH_BYTES``
``max_annotation_bytes``          ``2**30`` (1 GiB)          ``POMONA_MAX_ANNOTATION_BYTES``
``allow_outside_root``            ``False``                  ``POMONA_ALLOW_OUTSIDE_ROOT``
================================  =========================  ===================================

- ``max_image_pixels``: width x height of one colour image, depth map or label image, whether read
  from the file's header (checked before decoding), declared by an annotation (COCO ``width`` /
  ``height``, Labelme ``imageWidth`` / ``imageHeight``, VOC ``<size>``) or decoded. Error:
  :class:`~pomona.errors.ImageReadError` (image files), :class:`~pomona.errors.DepthError` (depth),
  :class:`~pomona.errors.AnnotationError` (declared sizes).
- ``max_instances``: annotated objects in one image (also the distinct ids of a label PNG / TIFF),
  checked when the dataset is opened, before any mask is made. :class:`~pomona.errors.AnnotationError`.
- ``max_mask_pixels``: instances x pixels of one image, i.e. the bytes of its ``bool[N, H, W]`` masks
  (what ``write_coco`` or a sample load allocates), checked when the dataset is opened and again
  before masks are allocated. :class:`~pomona.errors.AnnotationError`.
- ``max_classes``: the number of categories of a dataset; YOLO class ids must lie in
  ``0 .. max_classes - 1`` (or index the yaml's / ``classes.txt``'s names). :class:`~pomona.errors.AnnotationError`.
- ``max_image_bytes`` / ``max_depth_bytes`` / ``max_annotation_bytes``: the size of one image (colour
  or label image), depth or annotation file (json, xml, txt, yaml), checked before it is read;
  reading stops at the limit even when the size on disk is not known in advance.
- Only regular files are read (symbolic links are followed): a device such as ``/dev/zero``, a pipe
  or a socket is refused with the reader's error, whatever the limits. A path named in an annotation
  that cannot even be looked up (a 5000-character name, a link loop, no permission) is the reader's
  error naming the annotation file (:func:`is_regular_file`), never an ``OSError``.
- ``allow_outside_root``: COCO ``file_name`` / ``depth_file``, Labelme ``imagePath`` and VOC
  ``<filename>`` are paths written inside an annotation file. By default they must stay inside the
  *dataset root*: the image root (``image_root`` when given, else the folder the reader looks in)
  or the folder one level above the annotation file's folder (so ``annotations/x.json`` may name
  ``../images/a.png``, and a json written by ``pomona data convert`` into a subfolder beside its images
  loads in place). Absolute paths and ``..`` paths leading elsewhere raise
  :class:`~pomona.errors.AnnotationError`; ``allow_outside_root=True`` (or
  ``POMONA_ALLOW_OUTSIDE_ROOT=1``) accepts them for a file you trust. The check is on the path as
  written (symbolic links inside the root are followed). YOLO data yamls and image lists name image
  folders anywhere by design (Ultralytics' ``path:`` and list files are often absolute) and are not
  restricted; the file-kind and size limits still apply to what they name.

Checks that need no limit (each a :class:`~pomona.errors.DataError` subclass naming the file):

- image headers are parsed by pomona (PNG, JPEG, BMP, GIF, WebP, TIFF / BigTIFF, PNM / PAM / PFM,
  OpenEXR including every part of a multi-part file) before OpenCV or OpenEXR decode anything; an
  image of any other format is refused, since its declared size cannot be checked; an empty (0-pixel)
  image is refused. OpenCV errors never escape (they become :class:`~pomona.errors.ImageReadError` /
  :class:`~pomona.errors.DepthError`);
- a ``.npy`` depth header's shape is checked before numpy allocates it; compressed elements of a
  MATLAB ``.mat`` file may expand to ``max_depth_bytes`` in all (no zlib bomb);
- integers read from annotations (ids, sizes, class ids, VOC ``<difficult>`` ...) must fit int64;
  JSON integers too long to convert are a malformed file; ``write_coco`` refuses an attribute integer
  outside int64 (naming it) instead of writing what other COCO tools cannot read;
- a depth ``scale`` must be a positive float32-representable number (``1.2e-38 .. 3.4e38`` metres per
  unit), and values it makes overflow are an error: depth never holds NaN or inf.

Raising a limit, from the narrowest to the widest scope:

- per call: ``load_dataset(path, limits={"max_instances": 50_000})`` (a dict of changes or a
  :class:`Limits`), also ``read_color(..., limits=...)``, ``read_depth``, ``load_frame``,
  ``read_frame_folder`` and every ``read_<format>``; ``load_dataset(..., allow_outside_root=True)``.
  A dataset keeps the limits it was opened with for its samples (also in ``DataLoader`` workers);
- in a block: ``with pomona.data.limits.use_limits(max_image_pixels=2**28): ...``;
- for the process: ``pomona.data.limits.set_limits(max_image_pixels=2**28)`` (``set_limits()``
  with no arguments goes back to the defaults and environment);
- for every process started from a shell: ``export POMONA_MAX_IMAGE_PIXELS=268435456``
  (integers; ``_`` separators and exponents such as ``3e8`` are accepted; booleans ``1/0``,
  ``true/false``, ``yes/no``). An invalid value raises :class:`~pomona.errors.ConfigError` naming the
  variable.

Values must be positive integers; there is no "unlimited" (pass a large number instead).
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import os
import stat
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Sequence, Union

from pomona.errors import AnnotationError, ConfigError, DataError

__all__ = [
    "Limits",
    "DEFAULT_LIMITS",
    "ENV_VARS",
    "get_limits",
    "set_limits",
    "use_limits",
    "resolve_limits",
    "check_pixels",
    "check_instances",
    "check_classes",
    "read_file",
    "check_regular_file",
    "is_regular_file",
    "inside_root",
]

PathLike = Union[str, "os.PathLike[str]"]


@dataclasses.dataclass(frozen=True)
class Limits:
    """The limits every reader enforces (defaults, meaning and overrides in the module docstring)."""

    max_image_pixels: int = 2**27
    max_instances: int = 10_000
    max_mask_pixels: int = 2**30
    max_classes: int = 10_000
    max_image_bytes: int = 2**30
    max_depth_bytes: int = 2**30
    max_annotation_bytes: int = 2**30
    allow_outside_root: bool = False

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name == "allow_outside_root":
                if not isinstance(value, bool):
                    raise ConfigError(f"limit allow_outside_root must be True or False, got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"limit {field.name} must be a positive integer, got {value!r}")

    def replace(self, **changes: Any) -> "Limits":
        """A copy with ``changes`` (field names as keyword arguments)."""
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise ConfigError(f"unknown limit {unknown[0]!r}; expected one of {sorted(ENV_VARS)}")
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_env(cls, environ: Optional[Mapping[str, str]] = None) -> "Limits":
        """The defaults with every ``POMONA_MAX_*`` / ``POMONA_ALLOW_OUTSIDE_ROOT`` variable applied."""
        environ = os.environ if environ is None else environ
        changes: dict = {}
        for name, var in ENV_VARS.items():
            text = environ.get(var)
            if text is None or not text.strip():
                continue
            changes[name] = _parse_bool(text, var) if name == "allow_outside_root" else _parse_int(text, var)
        return cls(**changes) if changes else DEFAULT_LIMITS

    def describe(self, name: str) -> str:
        """How to raise limit ``name``, for messages."""
        return f"limit {name} = {getattr(self, name):,}; raise it with {ENV_VARS[name]} or limits={{'{name}': ...}}"


#: the built-in defaults (no environment applied).
DEFAULT_LIMITS = Limits()
#: limit name -> environment variable.
ENV_VARS = {f.name: "POMONA_" + f.name.upper() for f in dataclasses.fields(Limits)}


def _parse_int(text: str, var: str) -> int:
    cleaned = text.strip().replace("_", "")
    try:
        value = int(cleaned)
    except ValueError:
        try:
            number = float(cleaned)
        except ValueError:
            raise ConfigError(f"must be a positive integer, got {text!r}", var) from None
        if not number.is_integer():
            raise ConfigError(f"must be a positive integer, got {text!r}", var) from None
        value = int(number)
    if value < 1:
        raise ConfigError(f"must be a positive integer, got {text!r}", var)
    return value


def _parse_bool(text: str, var: str) -> bool:
    word = text.strip().lower()
    if word in ("1", "true", "yes", "on"):
        return True
    if word in ("0", "false", "no", "off"):
        return False
    raise ConfigError(f"must be 1/0, true/false or yes/no, got {text!r}", var)


_process_limits: Optional[Limits] = None
_block_limits: contextvars.ContextVar = contextvars.ContextVar("pomona_limits", default=None)


def get_limits() -> Limits:
    """The limits in force: the innermost :func:`use_limits` block, else :func:`set_limits`, else the
    defaults with the environment variables applied (read at each call)."""
    block = _block_limits.get()
    if block is not None:
        return block
    if _process_limits is not None:
        return _process_limits
    return Limits.from_env()


def set_limits(new: Optional[Limits] = None, **changes: Any) -> Limits:
    """Set the process-wide limits: a :class:`Limits`, or changes to the current ones
    (``set_limits(max_instances=50_000)``); ``set_limits()`` goes back to defaults + environment.
    Returns the limits in force before."""
    global _process_limits
    previous = get_limits()
    if new is None and not changes:
        _process_limits = None
    else:
        base = new if new is not None else (_process_limits or Limits.from_env())
        _process_limits = base.replace(**changes) if changes else base
    return previous


@contextlib.contextmanager
def use_limits(new: Optional[Limits] = None, **changes: Any) -> Iterator[Limits]:
    """``with use_limits(max_image_pixels=2**28): ...``: other limits in a block (this thread / task)."""
    base = new if new is not None else get_limits()
    token = _block_limits.set(base.replace(**changes) if changes else base)
    try:
        yield _block_limits.get()
    finally:
        _block_limits.reset(token)


def resolve_limits(given: Union[None, Limits, Mapping[str, Any]] = None, **changes: Any) -> Limits:
    """``limits=`` argument of the readers -> :class:`Limits`: ``None`` = :func:`get_limits`, a
    mapping = changes to it; keyword ``changes`` whose value is not ``None`` apply on top."""
    if given is None:
        result = get_limits()
    elif isinstance(given, Limits):
        result = given
    elif isinstance(given, Mapping):
        result = get_limits().replace(**dict(given))
    else:
        raise ConfigError(f"limits must be a Limits, a mapping of limit names or None, got {type(given).__name__}")
    changes = {k: v for k, v in changes.items() if v is not None}
    return result.replace(**changes) if changes else result


# ----------------------------------------------------------------------------------------- checks
def check_pixels(width: int, height: int, source: Any, error: type = AnnotationError, *,
                 what: str = "image", limits: Optional[Limits] = None) -> None:
    """``width x height`` within ``max_image_pixels``, else ``error`` naming ``source``."""
    lim = limits or get_limits()
    pixels = int(width) * int(height)
    if pixels > lim.max_image_pixels:
        raise error(
            f"{what} is {int(width)}x{int(height)} = {pixels:,} pixels, over the {lim.describe('max_image_pixels')}",
            source,
        )


def check_instances(count: int, height: int, width: int, source: Any, error: type = AnnotationError, *,
                    with_masks: bool = True, limits: Optional[Limits] = None) -> None:
    """``count`` instances in one image within ``max_instances`` and, when they get masks, their
    ``count x height x width`` mask pixels within ``max_mask_pixels``."""
    lim = limits or get_limits()
    if count > lim.max_instances:
        raise error(f"{count:,} instances in one image, over the {lim.describe('max_instances')}", source)
    mask_pixels = int(count) * int(height) * int(width)
    if with_masks and mask_pixels > lim.max_mask_pixels:
        raise error(
            f"{count:,} instance masks of {int(width)}x{int(height)} would take {mask_pixels:,} bytes, over the "
            f"{lim.describe('max_mask_pixels')}",
            source,
        )


def check_classes(count: int, source: Any, error: type = AnnotationError, *, limits: Optional[Limits] = None) -> None:
    lim = limits or get_limits()
    if count > lim.max_classes:
        raise error(f"{count:,} categories, over the {lim.describe('max_classes')}", source)


_BYTE_LIMITS = {"image": "max_image_bytes", "depth": "max_depth_bytes", "annotation": "max_annotation_bytes"}


def check_regular_file(path: PathLike, error: type = DataError, *, kind: str = "image", what: str = "file",
                       limits: Optional[Limits] = None) -> int:
    """Stat ``path`` (following links): a regular file within the size limit of ``kind``
    (``"image"``, ``"depth"`` or ``"annotation"``). Returns its size."""
    lim = limits or get_limits()
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise error(f"{what} not found", path) from None
    except OSError as exc:
        raise error(f"cannot read {what} ({exc.strerror or exc})", path) from None
    except ValueError as exc:  # an embedded NUL byte
        raise error(f"invalid path ({exc})", os.fspath(path).replace("\0", "\\0")) from None
    if stat.S_ISDIR(info.st_mode):
        raise error("expected a file, got a folder", path)
    if not stat.S_ISREG(info.st_mode):
        raise error(f"{what} is not a regular file (a device, pipe or socket); refusing to read it", path)
    name = _BYTE_LIMITS[kind]
    if info.st_size > getattr(lim, name):
        raise error(f"{what} is {info.st_size:,} bytes, over the {lim.describe(name)}", path)
    return int(info.st_size)


def is_regular_file(path: PathLike, error: type = AnnotationError, *, what: str = "file",
                    source: Any = None) -> bool:
    """``Path.is_file()`` for a path named in a data file: ``True`` for a regular file (links
    followed), ``False`` when nothing is there (or it is a folder, device, pipe or socket); any other
    failure to stat it (a name too long, a link loop, permission denied, a NUL byte) raises ``error``
    naming ``what`` and ``source`` (the annotation file) instead of an ``OSError`` / ``ValueError``."""
    try:
        info = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        return False
    except OSError as exc:
        where = _short_path(path) if source is None else source
        raise error(f"cannot read {what} {_short_path(path)} ({exc.strerror or exc})", where) from None
    except ValueError as exc:  # an embedded NUL byte
        where = _short_path(path) if source is None else source
        raise error(f"invalid path for {what} {_short_path(path)} ({exc})", where) from None
    return stat.S_ISREG(info.st_mode)


def _short_path(path: PathLike, limit: int = 120) -> str:
    text = os.fspath(path).replace("\0", "\\0")
    return repr(text) if len(text) <= limit else repr(text[: limit // 2] + "..." + text[-limit // 2:])


def read_file(path: PathLike, error: type = DataError, *, kind: str = "image", what: str = "file",
              limits: Optional[Limits] = None) -> bytes:
    """The bytes of a regular file within the size limit of ``kind``; reading stops at the limit
    (files whose size is not known in advance, such as those of ``/proc``, cannot run past it)."""
    lim = limits or get_limits()
    check_regular_file(path, error, kind=kind, what=what, limits=lim)
    name = _BYTE_LIMITS[kind]
    cap = getattr(lim, name)
    try:
        with open(path, "rb") as fh:
            data = fh.read(cap + 1)
    except IsADirectoryError:
        raise error("expected a file, got a folder", path) from None
    except OSError as exc:
        raise error(f"cannot read {what} ({exc.strerror or exc})", path) from None
    if len(data) > cap:
        raise error(f"{what} is over the {lim.describe(name)}", path)
    return data


def inside_root(path: Path, roots: Sequence[PathLike], what: str, source: Any, *,
                limits: Optional[Limits] = None) -> Path:
    """``path`` unchanged when it lies inside one of ``roots`` (lexically: ``..`` resolved, links not),
    or when ``allow_outside_root``; else :class:`AnnotationError` naming ``source``."""
    lim = limits or get_limits()
    if lim.allow_outside_root:
        return path
    target = os.path.normpath(os.path.abspath(path))
    for root in roots:
        base = os.path.normpath(os.path.abspath(root))
        try:
            if os.path.commonpath([base, target]) == base:
                return path
        except ValueError:  # different drives (Windows)
            continue
    shown = ", ".join(dict.fromkeys(os.path.normpath(os.path.abspath(r)) for r in roots))
    raise AnnotationError(
        f"{what} lies outside the dataset root ({shown}); pass allow_outside_root=True "
        f"(or set {ENV_VARS['allow_outside_root']}=1) to read it from a file you trust",
        source,
    )
