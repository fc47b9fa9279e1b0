"""Marker tracks: ``Track`` (the array every reader produces) and ``load_track`` (any file, format picked
by content). They live in the capture stage; this is their public address."""

from .capture import Track, load_track
from .errors import FaceLBSError, TrackFormatError

__all__ = ["Track", "load_track", "FaceLBSError", "TrackFormatError"]
