"""What a video or image file looks like: its extensions and first bytes (the video reader sniffs with
these, the dot extractor opens image sequences by them)."""

from __future__ import annotations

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
