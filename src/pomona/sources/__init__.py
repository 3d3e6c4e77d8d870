"""Frame sources: RealSense cameras and recordings, ROS 1 / ROS 2 bags and frame folders as one
iterable of :class:`~pomona.data.frame.RGBDFrame` (see :func:`open_source`)."""

from pomona.sources.base import FrameSource, SourceStats
from pomona.sources.factory import is_realsense_recording, open_source

__all__ = ["FrameSource", "SourceStats", "open_source", "is_realsense_recording"]
