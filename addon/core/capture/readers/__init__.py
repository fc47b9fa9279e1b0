"""Marker-track readers and the registry that picks one by the file's content.

A reader is a module with a ``READER = Reader(...)``: ``sniff(head, path)`` looks
at the first SNIFF_BYTES bytes and says whether the file is its format;
``load(path, *, default_rate=None, **options)`` returns a Track or raises
TrackFormatError. Readers are tried by descending priority, so a specific format
(TRC, Motive CSV, C3D) must rank above the generic CSV table (priority 0).
Add a new reader to ``_BUILTIN`` below (or call register() at run time).
"""

from __future__ import annotations

import csv
import inspect
import os
import struct

from ...errors import FaceLBSError, TrackFormatError
from ..track import Track
from .common import SNIFF_BYTES, UNITS, OptionError, Reader, check_options, describe_head, head_text, read_bytes

__all__ = [
    "Reader",
    "OptionError",
    "register",
    "readers",
    "find_reader",
    "takes_option",
    "read_track",
    "SNIFF_BYTES",
    "UNITS",
]

_REGISTRY: list = []


def register(reader: Reader) -> None:
    """Add (or replace, by name) a reader."""
    _REGISTRY[:] = [r for r in _REGISTRY if r.name != reader.name] + [reader]
    _REGISTRY.sort(key=lambda r: -r.priority)


def readers() -> tuple:
    """The registered readers, in the order they are tried."""
    return tuple(_REGISTRY)


def find_reader(head: bytes, path="") -> Reader | None:
    for r in _REGISTRY:
        if r.sniff(head, os.fspath(path)):
            return r
    return None


def takes_option(reader: Reader, name: str) -> bool:
    """Whether the reader's load() declares the keyword option ``name`` (e.g. include_unlabeled)."""
    return name in inspect.signature(reader.load).parameters


# Failures a reader's own checks missed on malformed bytes; reported as a bad file
# instead of a traceback. TypeError is not here: that is a caller's mistake.
_UNEXPECTED = (
    ValueError,
    IndexError,
    KeyError,
    OverflowError,
    ZeroDivisionError,
    UnicodeError,
    MemoryError,
    struct.error,
    csv.Error,
)


def read_track(path, *, default_rate=None, units=None, up_axis=None, **options) -> Track:
    """Read any supported marker-track file into a Track.

    default_rate: the scene fps, used when the file has no timing (the Track then
    has rate_from_file=False and a warning). units / up_axis: override what the
    file says (units one of UNITS, up_axis 'Y' or 'Z'). Other options go to the
    reader (CSV: delimiter). Every problem with the file is a FaceLBSError.
    """
    check_options(default_rate, units, up_axis)
    head = read_bytes(path, SNIFF_BYTES)
    text = head_text(head)
    if not head or (text is not None and not text.strip() and len(head) < SNIFF_BYTES):
        raise TrackFormatError("the file is empty", path=path)
    reader = find_reader(head, path)
    if reader is None:
        known = "; ".join(r.description for r in _REGISTRY)
        raise TrackFormatError(
            f"not a marker-track file this version can read: it looks like {describe_head(head)} (readable: {known})",
            path=path,
        )
    try:
        track = reader.load(path, default_rate=default_rate, **options)
    except (FaceLBSError, OptionError):
        raise
    except _UNEXPECTED as e:
        raise TrackFormatError(
            f"could not be read as {reader.description} (unexpected {type(e).__name__}: {e})", path=path
        ) from e
    if units is not None:
        track.units = units
    if up_axis is not None:
        track.up_axis = up_axis
    if not track.source:
        track.source = os.fspath(path)
    if not track.format:
        track.format = reader.name
    return track


from . import c3d, csv_tracks, motive, trc, video  # noqa: E402

_BUILTIN = (csv_tracks.READER, trc.READER, motive.READER, c3d.READER, video.READER)
for _r in _BUILTIN:
    register(_r)
