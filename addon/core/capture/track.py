"""Marker tracks: the in-memory form every reader produces."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Track:
    """A marker capture.

    positions: float64 array (frames, markers, 2|3); NaN marks a gap.
    rate: samples per second. rate_from_file says whether the file gave it
    (False: the caller's default, e.g. the scene fps, was used).
    first_frame: the file's number of its first sample (kept for reports and
    frame offsets; index 0 of ``positions`` is that frame).
    units: 'm', 'cm', 'mm', 'px' or 'unknown'. up_axis: 'Y', 'Z' or None.
    source: the file it was read from. format: the reader that read it ('csv', ...).
    warnings: things the user should know (assumed rate, gaps filled in, ignored columns).
    confidence: None, or float (frames, markers) 0..1 per sample: how sure a reader is that the
    sample is its marker's (video: 0 in gaps, under 0.5 doubtful); dropped by a change of shape.
    """

    names: list
    positions: np.ndarray
    rate: float
    first_frame: int = 0
    units: str = "unknown"
    up_axis: str | None = None
    source: str = ""
    rate_from_file: bool = True
    warnings: list = field(default_factory=list)
    format: str = ""
    confidence: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_markers(self) -> int:
        return int(self.positions.shape[1])

    @property
    def dims(self) -> int:
        return int(self.positions.shape[2])

    @property
    def gap_fraction(self) -> float:
        if self.positions.size == 0:
            return 0.0
        return float(np.isnan(self.positions[..., 0]).mean())

    def summary(self) -> str:
        return (
            f"{self.n_markers} markers, {self.n_frames} frames at {self.rate:g} Hz, "
            f"{self.dims}D, units {self.units}, {100 * self.gap_fraction:.1f}% gaps"
        )
