"""Videos and image sequences of a face wearing marker dots: the dots become a 2D Track.

The work is addon.core.video.extract_track (detection, tracking, naming); this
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

from .common import OptionError, Reader, looks_binary

# addon.core.video imports these (and this registry), so it is imported here only when a file is read.
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp", ".jp2")
VIDEO_EXTENSIONS = (
    ".mp4",
    ".m4v",
    ".mov",
    ".avi",
    ".mkv",
    ".webm",
    ".mpg",
    ".mpeg",
    ".mts",
    ".m2ts",
    ".ts",
    ".wmv",
    ".flv",
    ".ogv",
    ".3gp",
    ".mxf",
    ".dv",
    ".y4m",
)
_IMAGE_MAGIC = (b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff", b"II*\x00", b"MM\x00*")


def image_magic(head: bytes) -> bool:
    """The first bytes of a PNG, JPEG, TIFF, BMP or WebP image."""
    if head.startswith(_IMAGE_MAGIC) or (head[:4] == b"RIFF" and head[8:12] == b"WEBP"):
        return True
    # 'BM' alone could start a text file: a BMP has its size, then four zero bytes.
    return head[:2] == b"BM" and head[6:10] == b"\x00\x00\x00\x00"


_ASF = bytes.fromhex("3026B2758E66CF11A6D900AA0062CE6C")


def video_magic(head: bytes) -> bool:
    """The first bytes of a video container (see the module notes)."""
    if head[4:8] == b"ftyp":  # MP4, MOV, M4V, 3GP
        return True
    if head[:4] == b"\x1a\x45\xdf\xa3":  # Matroska, WebM
        return True
    if head[:4] == b"RIFF" and head[8:12] in (b"AVI ", b"AVIX"):
        return True
    if head[:4] in (b"\x00\x00\x01\xba", b"\x00\x00\x01\xb3"):  # MPEG program stream, MPEG video
        return True
    if len(head) > 376 and head[0] == 0x47 and head[188] == 0x47 and head[376] == 0x47:  # MPEG-TS
        return True
    if head[:4] == b"OggS" or head[:3] == b"FLV" or head[:16] == _ASF:
        return True
    if head[:4] == b"\x06\x0e\x2b\x34" or head[:9] == b"YUV4MPEG2":  # MXF, Y4M
        return True
    # Older QuickTime files start with another atom than ftyp (a big-endian size, then the type).
    return head[4:8] in (b"moov", b"mdat", b"wide", b"free", b"skip", b"pnot") and int.from_bytes(head[:4], "big") >= 8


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
    from .. import video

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
