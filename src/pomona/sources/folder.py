"""A frame folder (:func:`pomona.data.io.read_frame_folder`) as a :class:`FrameSource`."""

from __future__ import annotations

from typing import Any, Iterator, Optional

from pomona.data.frame import RGBDFrame
from pomona.sources.base import FrameSource

__all__ = ["FolderSource"]


class FolderSource(FrameSource):
    """Frames of a folder in natural name order; colour files without depth are skipped and counted."""

    name = "folder"
    OPTIONS = ("intrinsics", "depth_unit", "depth_scale")

    def __init__(self, folder: Any, intrinsics: Any = None, depth_unit: Optional[str] = None,
                 depth_scale: Optional[float] = None):
        from pomona.data.io import read_frame_folder

        super().__init__(folder)
        self.folder = read_frame_folder(folder, intrinsics=intrinsics, depth_unit=depth_unit, depth_scale=depth_scale)
        for _ in self.folder.unpaired:
            self.stats.skip("unpaired_file")

    @property
    def length(self) -> Optional[int]:
        return len(self.folder)

    def _frames(self) -> Iterator[RGBDFrame]:
        for index in range(len(self.folder)):
            yield self.folder[index]
