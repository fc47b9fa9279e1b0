"""What every clean-up step shares: a changed copy of a track, and the checks of its rate and options."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..errors import FaceLBSError
from .track import Track


def derive(track: Track, positions=None, **changes) -> Track:
    """A copy of ``track`` with new positions (copied if not given) and its own names/warnings lists."""
    pos = np.array(track.positions, dtype=np.float64, copy=True) if positions is None else positions
    conf = changes.pop("confidence", track.confidence)
    # Per-sample confidence only while the samples are the same ones (not resampled, not re-chosen).
    if conf is not None and np.shape(conf) != pos.shape[:2]:
        conf = None
    return dataclasses.replace(
        track,
        positions=pos,
        names=list(changes.pop("names", track.names)),
        warnings=list(track.warnings),
        confidence=conf,
        **changes,
    )


def check_rate(track: Track) -> float:
    """The track's sample rate; FaceLBSError unless it is a positive number."""
    r = float(track.rate)
    if not (math.isfinite(r) and r > 0):
        raise FaceLBSError(
            f"the track's sample rate {track.rate!r} is not a positive number", path=track.source or None
        )
    return r


def choice(value, allowed, what):
    """``value`` if it is one of ``allowed``; FaceLBSError naming them otherwise."""
    if value not in allowed:
        raise FaceLBSError(f"unknown {what} {value!r}; expected one of {', '.join(allowed)}")
    return value
