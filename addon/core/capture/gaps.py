"""Gaps in a marker track: where they are, and filling the short interior ones (scipy imported lazily).

A sample with any axis NaN is a gap (``gap_mask``). ``fill_gaps`` fills
only short interior gaps; leading/trailing gaps and long gaps stay NaN and are
reported. The contract with the bake (long gaps "hold the neutral offset,
flagged"): a sample that is still NaN means "no data here"; the bake is to use
dF = 0 for that marker at that frame and the import flags it (fill_gaps'
warnings list those gaps). Nothing here invents positions for it; ``gap_mask``
says where. The neutral frame must be one where the markers that matter were
seen: check ``gap_mask(track)[neutral_index]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import FaceLBSError
from .track import Track
from .trackops import choice, derive

FILL_METHODS = ("cubic", "pchip", "linear")

# A marker missing more than this share of the take (after filling) is listed as mostly missing.
MOSTLY_MISSING = 0.5
# At most this many gaps are spelled out in a warning; the report has them all.
_SHOWN_GAPS = 5


def runs(mask: np.ndarray) -> tuple:
    """(starts, lengths) of the runs of True in a 1-D bool array."""
    d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1)
    return starts, ends - starts


def _frame(track: Track, index) -> int:
    return int(track.first_frame) + int(index)


def gap_mask(track: Track) -> np.ndarray:
    """(frames, markers) bool: True where a sample is a gap (any axis NaN).

    After processing, a True here means no data: the bake is to use dF = 0
    for that marker at that frame (it holds its neutral offset), flagged.
    """
    return np.isnan(track.positions).any(axis=2)


@dataclass
class Gap:
    """A run of missing samples of one marker. ``start`` is in the file's frame numbering.

    kind: 'leading' (the take starts with it), 'trailing' (it ends the take),
    'long' (interior, longer than max_gap), 'all' (the marker is never seen),
    'filled' (interior and short: interpolated).
    """

    marker: str
    start: int
    length: int
    kind: str

    @property
    def end(self) -> int:
        return self.start + self.length - 1

    def __str__(self) -> str:
        frames = f"frame {self.start}" if self.length == 1 else f"frames {self.start}-{self.end}"
        return f"{self.marker} {frames} ({self.length} {'frame' if self.length == 1 else 'frames'}, {self.kind})"


@dataclass
class GapReport:
    """What ``fill_gaps`` found and did.

    filled: samples (frame, marker) interpolated. filled_gaps: the gaps that were filled.
    gap_percent / remaining_percent: per marker, % of the take missing before / after filling.
    unfilled: gaps left NaN (leading, trailing, long, all). mostly_missing: markers
    still missing more than half of the take after filling.
    """

    max_gap: int
    method: str
    filled: int = 0
    filled_gaps: list = field(default_factory=list)
    gap_percent: dict = field(default_factory=dict)
    remaining_percent: dict = field(default_factory=dict)
    unfilled: list = field(default_factory=list)
    mostly_missing: list = field(default_factory=list)

    @property
    def filled_per_marker(self) -> dict:
        out = {}
        for g in self.filled_gaps:
            out[g.marker] = out.get(g.marker, 0) + g.length
        return out

    def notes(self) -> list:
        """The report as short sentences for the user (what fill_gaps adds to the warnings)."""
        out = []
        if self.filled:
            out.append(
                f"filled {self.filled} missing samples in {len(self.filled_gaps)} gaps of at most "
                f"{self.max_gap} frames ({self.method} interpolation)"
            )
        if self.unfilled:
            shown = "; ".join(str(g) for g in self.unfilled[:_SHOWN_GAPS])
            more = f"; and {len(self.unfilled) - _SHOWN_GAPS} more" if len(self.unfilled) > _SHOWN_GAPS else ""
            out.append(
                f"{len(self.unfilled)} gaps left unfilled (at the ends of the take or longer than "
                f"{self.max_gap} frames), no positions invented there: {shown}{more}"
            )
        if self.mostly_missing:
            pct = ", ".join(f"{m} ({self.remaining_percent[m]:.0f}%)" for m in self.mostly_missing)
            out.append(f"markers missing more than half of the take: {pct}")
        return out


def _fill_segment(x: np.ndarray, valid: np.ndarray, targets: np.ndarray, method: str) -> np.ndarray:
    """Values of one axis at ``targets`` (indices) from its valid samples ``x[valid]``."""
    t = np.flatnonzero(valid)
    y = x[t]
    if method == "linear" or len(t) < 3:
        return np.interp(targets, t, y)
    from scipy.interpolate import CubicSpline, PchipInterpolator

    f = CubicSpline(t, y) if method == "cubic" else PchipInterpolator(t, y)
    return f(targets)


def fill_gaps(track: Track, max_gap: int = 10, method: str = "cubic") -> tuple:
    """Interpolate interior gaps of at most ``max_gap`` frames, per marker and axis.

    method: 'cubic' (a cubic spline through the valid samples of the marker
    between the nearest unfilled gaps; most accurate on smooth motion, but it
    can fly past a sudden move next to a gap), 'pchip' (shape-preserving
    cubic: never beyond its neighbours) or 'linear'. Leading/trailing gaps and gaps
    longer than ``max_gap`` are not invented: they stay NaN (see the module
    doc: the bake is to hold the neutral offset there) and are listed in the report.
    Returns (new Track, GapReport).
    """
    choice(method, FILL_METHODS, "gap-fill method")
    if isinstance(max_gap, bool) or not isinstance(max_gap, (int, np.integer)) or max_gap < 0:
        raise FaceLBSError(f"the longest gap to fill must be a whole number of frames >= 0, not {max_gap!r}")
    max_gap = int(max_gap)
    out = derive(track)
    pos = out.positions
    n_frames = track.n_frames
    report = GapReport(max_gap=max_gap, method=method)
    missing = gap_mask(track)
    for j, name in enumerate(track.names):
        starts, lengths = runs(missing[:, j])
        fill_runs = []
        # Segments of the take between unfilled gaps: each gets its own interpolant, so
        # samples beyond a long gap do not steer the curve in a short one.
        cuts = []
        for s, n in zip(starts.tolist(), lengths.tolist()):
            if n == n_frames:
                kind = "all"
            elif s == 0:
                kind = "leading"
            elif s + n == n_frames:
                kind = "trailing"
            elif n > max_gap:
                kind = "long"
            else:
                kind = "filled"
            gap = Gap(name, _frame(track, s), n, kind)
            if kind == "filled":
                fill_runs.append((s, n))
                report.filled_gaps.append(gap)
            else:
                cuts.append((s, n))
                report.unfilled.append(gap)
        if fill_runs:
            bounds = [0] + [b for s, n in cuts for b in (s, s + n)] + [n_frames]
            for lo, hi in zip(bounds[::2], bounds[1::2]):
                here = [(s, n) for s, n in fill_runs if lo <= s < hi]
                if not here:
                    continue
                idx = np.concatenate([np.arange(s, s + n) for s, n in here])
                for a in range(track.dims):
                    x = pos[lo:hi, j, a]
                    valid = np.isfinite(x)
                    targets = idx[np.isnan(x[idx - lo])] - lo
                    if len(targets):
                        x[targets] = _fill_segment(x, valid, targets.astype(np.float64), method)
            report.filled += sum(n for _, n in fill_runs)
        n_missing = int(missing[:, j].sum())
        n_left = n_missing - sum(n for _, n in fill_runs)
        report.gap_percent[name] = 100.0 * n_missing / n_frames if n_frames else 0.0
        report.remaining_percent[name] = 100.0 * n_left / n_frames if n_frames else 0.0
        if n_frames and report.remaining_percent[name] > 100.0 * MOSTLY_MISSING:
            report.mostly_missing.append(name)
    out.warnings.extend(report.notes())
    return out, report
