"""Where frames come from and where results go.

sources (images, folders, globs, videos), live (cameras, stream URLs, stdin), imageheader (sizes
before decoding); sinks (CSV, frames, videos), kitti_results (KITTI result files, read and
written), mot (MOTChallenge tracks), events (the event index). The common names are re-exported
here; the others are imported from their modules, so importing this package stays light."""

from monodist.io.sinks import (
    CSV_COLUMNS,
    CSV_HEADER,
    Column,
    CsvSink,
    FrameResult,
    FrameSink,
    Sink,
    VideoSink,
)
from monodist.io.sources import (
    DEFAULT_FPS,
    IMAGE_SUFFIXES,
    VIDEO_SUFFIXES,
    Frame,
    FrameSource,
    ImageSequenceSource,
    ImageSource,
    VideoSource,
    open_source,
    read_image,
)

__all__ = [
    "CSV_COLUMNS",
    "CSV_HEADER",
    "DEFAULT_FPS",
    "IMAGE_SUFFIXES",
    "VIDEO_SUFFIXES",
    "Column",
    "CsvSink",
    "Frame",
    "FrameResult",
    "FrameSink",
    "FrameSource",
    "ImageSequenceSource",
    "ImageSource",
    "Sink",
    "VideoSink",
    "VideoSource",
    "open_source",
    "read_image",
]
