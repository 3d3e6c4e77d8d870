"""Input discovery: images, frame folders, annotated datasets and plain image folders -> frames.

:func:`iter_input_frames` is what ``pomona predict INPUT...`` reads; streams (cameras,
recordings, bags) come from :func:`pomona.sources.open_source` and are wrapped by
:func:`stream_items`. Both give :class:`~pomona.pipeline.InputFrame` objects.
"""

from __future__ import annotations

import os
from typing import Any, Iterator, Optional, Sequence, Union

from pomona.data.frame import RGBDFrame
from pomona.errors import ConfigError, ImageReadError
from pomona.pipeline.record import InputFrame

__all__ = ["iter_input_frames", "stream_items", "as_item"]

PathLike = Union[str, "os.PathLike[str]"]


def as_item(frame: Union[RGBDFrame, InputFrame], source: Any = "") -> InputFrame:
    """An :class:`InputFrame` for ``frame`` (an :class:`InputFrame` is returned as it is)."""
    if isinstance(frame, InputFrame):
        return frame
    if not isinstance(frame, RGBDFrame):
        raise ConfigError(f"the pipeline takes RGBDFrame or InputFrame objects, got {type(frame).__name__}")
    return InputFrame(frame, os.fspath(source or ""), file_name=frame.frame_id)


def stream_items(source: Any) -> Iterator[InputFrame]:
    """The frames of a :class:`~pomona.sources.FrameSource` (or any iterable of frames) as items
    that name the stream and the frame in errors."""
    spec = os.fspath(getattr(source, "spec", "") or "")
    for frame in source:
        yield InputFrame(frame, f"{spec} (frame {frame.frame_id})" if spec else "", file_name=frame.frame_id)


def iter_input_frames(
    inputs: Sequence[PathLike],
    depth: Optional[Sequence[PathLike]] = None,
    intrinsics: Optional[PathLike] = None,
    depth_unit: Optional[str] = None,
    prefer_datasets: bool = False,
):
    """Frames from a mix of inputs, lazily, as :class:`InputFrame`.

    Each input is one of: a colour image (its depth from ``depth``, one per image input, in
    order, and ``intrinsics``); a frame folder (:func:`pomona.data.io.read_frame_folder`:
    ``color/`` + ``depth/`` or ``*_color.png`` + ``*_depth.png``, with its ``intrinsics.json``); an
    annotated dataset (file or folder in any format :func:`pomona.data.formats.load_dataset`
    reads; its ground truth rides along for ``--masks gt``); or a folder of plain images.
    A folder is read as frames first, as a dataset first with ``prefer_datasets`` (``--masks gt``).
    """
    from pomona.data.io import COLOR_EXTENSIONS, load_frame

    images = [p for p in inputs if os.path.isfile(p) and os.path.splitext(str(p))[1].lower() in COLOR_EXTENSIONS]
    depth = list(depth or [])
    if depth and len(depth) != len(images):
        raise ConfigError(f"{len(depth)} --depth files for {len(images)} image inputs (give one per image)")
    depth_of = dict(zip(map(str, images), depth))
    for path in inputs:
        if not os.path.exists(path):
            raise ImageReadError("input not found", path)
        if path in images:
            frame = load_frame(path, depth_of.get(str(path)), intrinsics, depth_unit=depth_unit)
            yield InputFrame(frame, os.fspath(path), file_name=os.path.basename(path))
        elif os.path.isdir(path):
            yield from _iter_folder(path, intrinsics, depth_unit, prefer_datasets)
        else:
            yield from _iter_dataset(path, intrinsics)


def _iter_folder(path: PathLike, intrinsics: Optional[PathLike], depth_unit: Optional[str], prefer_datasets: bool):
    from pomona.data.io import COLOR_EXTENSIONS, load_frame, read_frame_folder
    from pomona.errors import DataError, EmptyDatasetError

    def as_dataset():
        try:
            return _iter_dataset(path, intrinsics)
        except DataError:
            return None

    def as_frames():
        try:
            folder = read_frame_folder(path, intrinsics=intrinsics, depth_unit=depth_unit, require_depth=False)
        except EmptyDatasetError:
            return None
        return (InputFrame(frame, os.fspath(color), file_name=os.path.basename(color))
                for (_, color, _), frame in zip(folder.pairs, folder))

    for reader in (as_dataset, as_frames) if prefer_datasets else (as_frames, as_dataset):
        frames = reader()
        if frames is not None:
            yield from frames
            return
    plain = sorted(p for p in os.listdir(path) if os.path.splitext(p)[1].lower() in COLOR_EXTENSIONS)
    if not plain:
        raise EmptyDatasetError("no frames, dataset or images found in the folder", path)
    for name in plain:
        full = os.path.join(path, name)
        yield InputFrame(load_frame(full, None, intrinsics), full, file_name=name)


def _iter_dataset(path: PathLike, intrinsics: Optional[PathLike]):
    """Reads the annotations now (so a path that is no dataset fails here) and returns a lazy
    iterator over its frames."""
    from pomona.camera import Intrinsics
    from pomona.data.formats import load_dataset

    dataset = load_dataset(path)
    override = Intrinsics.load(intrinsics) if intrinsics is not None else None
    return _dataset_frames(dataset, path, override)


def _dataset_frames(dataset, path: PathLike, override):
    for sample in dataset:
        frame = RGBDFrame(
            sample.image,
            sample.depth,
            override or sample.intrinsics,
            frame_id=os.path.splitext(os.path.basename(sample.file_name))[0] or str(sample.image_id),
        )
        yield InputFrame(frame, os.fspath(path), truth=sample.instances, file_name=sample.file_name,
                         image_id=int(sample.image_id) if sample.image_id else None)  # as `pomona val` numbers them
