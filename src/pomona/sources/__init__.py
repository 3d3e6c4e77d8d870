"""Frame sources: RealSense cameras and recordings, ROS 1 / ROS 2 bags and frame folders as one
iterable of :class:`~pomona.data.frame.RGBDFrame` (see :func:`open_source`)."""

from pomona.sources.base import FrameSource, SourceStats, open_source

__all__ = ["FrameSource", "SourceStats", "open_source"]
