"""Videos and image sequences of a face wearing marker dots: the dots become a 2D Track.

The work is addon.core.capture.video.extract_track (detection, tracking, naming); this
module only recognises the files. A video is known by its container's first
bytes (MP4/MOV, Matroska/WebM, AVI, MPEG program and transport streams, Ogg,
FLV, ASF/WMV, MXF, Y4M), or by a video extension on binary data (OpenCV then
says whether its FFmpeg can decode it); an image (PNG, JPEG, TIFF, BMP, WebP)
starts an image sequence. Options are extract_track's (color, min_radius,
max_radius, threshold, roi, scale, min_roundness, neutral_frame, layout, gate,
progress).
"""

from __future__ import annotations

import inspect
import os

from .. import video
from ..media import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS, image_magic, video_magic
from .common import OptionError, Reader, looks_binary


def sniff(head: bytes, path: str = "") -> bool:
    """Binary data that starts like a video container or an image, or has a video extension.

    Binary always: this reader is tried first, and some of these signatures ('G' every 188
    bytes for MPEG-TS, 'FLV', an atom name at byte 4) could start a text table too.
    """
    if not looks_binary(head):
        return False
    if video_magic(head) or image_magic(head):
        return True
    return os.path.splitext(os.fspath(path))[1].lower() in VIDEO_EXTENSIONS


def load(path, *, default_rate=None, **options):
    known = [p for p in inspect.signature(video.extract_track).parameters if p not in ("path", "default_rate")]
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise OptionError(f"the video reader takes no option {', '.join(unknown)} (it takes {', '.join(known)})")
    return video.extract_track(path, default_rate=default_rate, **options)


READER = Reader(
    name="video",
    description="video or image sequence of face marker dots (OpenCV)",
    extensions=VIDEO_EXTENSIONS + IMAGE_EXTENSIONS,
    sniff=sniff,
    load=load,
    priority=20,
)
