"""The neutral pose of a take: the sample range the face is at rest in, and the markers' positions there."""

from __future__ import annotations

import numbers

import numpy as np

from ..errors import FaceLBSError
from .stabilize import neutral_pose


def neutral_range(neutral_frame, neutral_frame_end, n, src=None) -> tuple:
    """(start, end) sample indices of the neutral pose of an n-sample take (end == start: one sample).

    neutral_frame_end -1: the neutral frame alone. Anything else outside the take says so.
    """
    for v, what in ((neutral_frame, "neutral frame"), (neutral_frame_end, "neutral range end")):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral):
            raise FaceLBSError(f"the {what} must be a whole number, not {v!r}", path=src)
    nf, ne = int(neutral_frame), int(neutral_frame_end)
    if not 0 <= nf < n:
        raise FaceLBSError(
            f"neutral frame {nf} is outside the take: it counts the imported samples from 0 "
            f"(after the frame range and resampling), 0..{n - 1}",
            path=src,
        )
    if ne < 0:
        return nf, nf
    if ne < nf:
        raise FaceLBSError(f"the neutral range {nf}-{ne} ends before it starts", path=src)
    if ne >= n:
        raise FaceLBSError(f"the neutral range end {ne} is outside the take (samples 0..{n - 1})", path=src)
    return nf, ne


def neutral_positions(p, rng, names=None) -> np.ndarray:
    """(M, 3) neutral pose of p (F, M, 3) over the sample range ``rng`` (start, end): averaged where seen.

    A marker missing over the whole range gets the value linearly interpolated from the samples around
    it (as the bake reads its curve); one with no samples at all stays NaN.
    """
    lo, hi = rng
    m = p.shape[1]
    out = np.full((m, 3), np.nan)
    ok = np.isfinite(p).all(axis=2)
    seen = ok[lo : hi + 1].any(axis=0)
    if seen.any():
        sub = [names[j] for j in np.flatnonzero(seen)] if names else None
        out[seen] = neutral_pose(p[:, seen], (lo, hi) if hi > lo else lo, names=sub)
    t = np.arange(len(p), dtype=np.float64)
    rows = np.arange(lo, hi + 1, dtype=np.float64)
    for j in np.flatnonzero(~seen & ok.any(axis=0)):  # markers, not vertices
        out[j] = [np.interp(rows, t[ok[:, j]], p[ok[:, j], j, a]).mean() for a in range(3)]
    return out
