"""Capture: marker tracks as they come from the world. Files of every common format (readers/), dots
found in video (video), the built-in sample take (sample), clean-up (processing: gaps, jitter,
rate, marker choice) and the names markers go by (mapping, presets/). Out comes a Track."""

from __future__ import annotations

from .readers import read_track
from .track import Track

__all__ = ["Track", "load_track", "read_track"]


def load_track(path, *, default_rate=None, **options) -> Track:
    """Read a marker-track file, whatever its format (picked by content, not by name).

    default_rate: the scene fps, used when the file has no timing; the Track then
    has rate_from_file=False and says so in its warnings (24 fps if None).
    options: units= / up_axis= override what the file says; the rest go to the
    reader (CSV: delimiter=). Any problem with the file raises FaceLBSError
    (TrackFormatError for bad content) saying what and where.
    """
    return read_track(path, default_rate=default_rate, **options)
