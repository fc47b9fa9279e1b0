"""Marker-track clean-up between reading a file and baking it: pure numpy (+ scipy, imported lazily).

Every function takes a Track and returns a NEW Track (its positions, names and
warnings are copies; the input is never changed) and appends short notes for
the user to the new track's ``warnings``.

Frame numbers in messages and reports are the file's numbering:
``track.first_frame + index``. Times (``time_of``) are seconds from sample 0.

Gaps. A sample with any axis NaN is a gap (``gap_mask``). ``fill_gaps`` fills
only short interior gaps; leading/trailing gaps and long gaps stay NaN and are
reported. The contract with the bake (long gaps "hold the neutral offset,
flagged"): a sample that is still NaN means "no data here"; the bake is to use
dF = 0 for that marker at that frame and the import flags it (fill_gaps'
warnings list those gaps). Nothing here invents positions for it; ``gap_mask``
says where. The neutral frame must be one where the markers that matter were
seen: check ``gap_mask(track)[neutral_index]``.

The import pipeline (``process``) runs, in this order:
strip prefixes -> select markers -> frame range -> fill gaps -> filter jitter
(after filling, so the filter sees one continuous run instead of two short
ones) -> resample (last, so filtering works at the capture rate and the
anti-alias low-pass sees the cleaned signal).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
from dataclasses import dataclass, field

import numpy as np

from ..errors import FaceLBSError
from .track import Track

__all__ = [
    "Gap",
    "GapReport",
    "gap_mask",
    "fill_gaps",
    "filter_jitter",
    "resample",
    "time_of",
    "select_frames",
    "with_first_frame",
    "select_markers",
    "strip_prefixes",
    "strip_subject_prefixes",
    "rename_markers",
    "match_names",
    "summarize",
    "format_summary",
    "process",
    "FILL_METHODS",
    "FILTER_METHODS",
    "RESAMPLE_METHODS",
]

FILL_METHODS = ("cubic", "pchip", "linear")
FILTER_METHODS = ("butterworth", "one_euro")
RESAMPLE_METHODS = ("linear", "cubic")

# A marker missing more than this share of the take (after filling) is listed as mostly missing.
MOSTLY_MISSING = 0.5
# Runs shorter than this are left unfiltered: there is nothing to smooth in 1-2 samples.
_MIN_FILTER_RUN = 3
# At most this many gaps are spelled out in a warning; the report has them all.
_SHOWN_GAPS = 5
# Slack for "this target time hits a source sample exactly" (in source samples).
_EPS = 1e-9


# ---------------------------------------------------------------- helpers


def _derive(track: Track, positions=None, **changes) -> Track:
    """A copy of ``track`` with new positions (copied if not given) and its own names/warnings lists."""
    pos = np.array(track.positions, dtype=np.float64, copy=True) if positions is None else positions
    return dataclasses.replace(
        track, positions=pos, names=list(changes.pop("names", track.names)), warnings=list(track.warnings), **changes
    )


def runs(mask: np.ndarray):
    """(starts, lengths) of the runs of True in a 1-D bool array."""
    d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1)
    return starts, ends - starts


def _frame(track: Track, index) -> int:
    return int(track.first_frame) + int(index)


def _check_rate(track: Track) -> float:
    r = float(track.rate)
    if not (math.isfinite(r) and r > 0):
        raise FaceLBSError(
            f"the track's sample rate {track.rate!r} is not a positive number", path=track.source or None
        )
    return r


def _choice(value, allowed, what):
    if value not in allowed:
        raise FaceLBSError(f"unknown {what} {value!r}; expected one of {', '.join(allowed)}")
    return value


def _span(frames: list) -> str:
    return f"{frames[0]}" if frames[0] == frames[1] else f"{frames[0]}-{frames[1]}"


def gap_mask(track: Track) -> np.ndarray:
    """(frames, markers) bool: True where a sample is a gap (any axis NaN).

    After processing, a True here means no data: the bake is to use dF = 0
    for that marker at that frame (it holds its neutral offset), flagged.
    """
    return np.isnan(track.positions).any(axis=2)


def time_of(track: Track) -> np.ndarray:
    """Time of every sample in seconds from sample 0 (``index / rate``)."""
    r = _check_rate(track)
    return np.arange(track.n_frames, dtype=np.float64) / r


# ---------------------------------------------------------------- gap filling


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


def fill_gaps(track: Track, max_gap: int = 10, method: str = "cubic"):
    """Interpolate interior gaps of at most ``max_gap`` frames, per marker and axis.

    method: 'cubic' (a cubic spline through the valid samples of the marker
    between the nearest unfilled gaps; most accurate on smooth motion, but it
    can fly past a sudden move next to a gap), 'pchip' (shape-preserving
    cubic: never beyond its neighbours) or 'linear'. Leading/trailing gaps and gaps
    longer than ``max_gap`` are not invented: they stay NaN (see the module
    doc: the bake is to hold the neutral offset there) and are listed in the report.
    Returns (new Track, GapReport).
    """
    _choice(method, FILL_METHODS, "gap-fill method")
    if isinstance(max_gap, bool) or not isinstance(max_gap, (int, np.integer)) or max_gap < 0:
        raise FaceLBSError(f"the longest gap to fill must be a whole number of frames >= 0, not {max_gap!r}")
    max_gap = int(max_gap)
    out = _derive(track)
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


# ---------------------------------------------------------------- jitter filter


def _butter_sos(rate: float, cutoff_hz: float, order: int):
    from scipy.signal import butter

    return butter(order, cutoff_hz, btype="low", fs=rate, output="sos")


def _lowpass_runs(pos: np.ndarray, sos) -> int:
    """Zero-phase filter every valid run of every marker in place; returns how many runs were too short."""
    from scipy.signal import sosfiltfilt

    # scipy's default pad length for sosfiltfilt.
    ntaps = 2 * len(sos) + 1 - min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    padlen = 3 * ntaps
    missing = np.isnan(pos).any(axis=2)
    n_frames, n_markers, dims = pos.shape
    complete = np.flatnonzero(~missing.any(axis=0))
    if len(complete) and n_frames >= _MIN_FILTER_RUN:
        # Markers without gaps: one call for all of them.
        block = pos[:, complete].reshape(n_frames, -1)
        pos[:, complete] = sosfiltfilt(sos, block, axis=0, padlen=min(padlen, n_frames - 1)).reshape(
            n_frames, len(complete), dims
        )
    skipped = 0
    for j in np.flatnonzero(missing.any(axis=0)):
        starts, lengths = runs(~missing[:, j])
        for s, n in zip(starts.tolist(), lengths.tolist()):
            if n < _MIN_FILTER_RUN:
                skipped += 1
                continue
            pos[s : s + n, j] = sosfiltfilt(sos, pos[s : s + n, j], axis=0, padlen=min(padlen, n - 1))
    return skipped


def _one_euro_pass(pos: np.ndarray, rate: float, min_cutoff: float, beta: float, d_cutoff: float) -> np.ndarray:
    """One causal pass of the 1€ filter over time, all markers and axes at once; restarts after every gap."""
    te = 1.0 / rate

    def alpha(cutoff):
        tau = 1.0 / (2.0 * np.pi * cutoff)
        return 1.0 / (1.0 + tau / te)

    a_d = alpha(d_cutoff)
    out = np.full_like(pos, np.nan)
    x_hat = np.zeros(pos.shape[1:])
    dx_hat = np.zeros(pos.shape[1:])
    live = np.zeros(pos.shape[1], dtype=bool)  # per marker: state holds the previous sample
    for i in range(pos.shape[0]):
        x = pos[i]
        ok = ~np.isnan(x).any(axis=1)
        start = ok & ~live
        cont = ok & live
        if start.any():
            x_hat[start] = x[start]
            dx_hat[start] = 0.0
        if cont.any():
            xc = x[cont]
            dx = (xc - x_hat[cont]) * rate
            dxh = a_d * dx + (1.0 - a_d) * dx_hat[cont]
            a = alpha(min_cutoff + beta * np.abs(dxh))
            x_hat[cont] = a * xc + (1.0 - a) * x_hat[cont]
            dx_hat[cont] = dxh
        out[i][ok] = x_hat[ok]
        live = ok
    return out


def filter_jitter(
    track: Track,
    cutoff_hz: float,
    order: int = 2,
    method: str = "butterworth",
    *,
    beta: float = 0.0,
    d_cutoff: float = 1.0,
) -> Track:
    """Remove high-frequency jitter without lag; gaps stay gaps.

    'butterworth': low-pass of ``order`` at ``cutoff_hz``, run forward and
    backward (scipy sosfiltfilt), so there is no phase shift; the two passes
    square the response (about -6 dB at the cutoff, effective order 2*order).
    Each marker is filtered over its runs of valid samples (a gap splits the
    series; runs shorter than the filter's pad length use a shorter pad, runs
    of fewer than 3 samples are left as they are). Fill gaps first to filter
    across short ones.

    'one_euro': the 1€ filter (Casiez et al. 2012): ``cutoff_hz`` is its
    min_cutoff, ``beta`` raises the cutoff with speed (per axis, in 1 / (track
    units per second)), ``d_cutoff`` smooths the speed estimate. Run forward
    and backward and averaged, so the lag cancels. ``order`` is not used.

    cutoff_hz must be above 0 and below half the sample rate.
    """
    _choice(method, FILTER_METHODS, "jitter filter")
    rate = _check_rate(track)
    try:
        cutoff_hz = float(cutoff_hz)
    except (TypeError, ValueError):
        raise FaceLBSError(f"the jitter filter cutoff must be a number of Hz, not {cutoff_hz!r}") from None
    nyquist = rate / 2.0
    if not (math.isfinite(cutoff_hz) and 0.0 < cutoff_hz < nyquist):
        raise FaceLBSError(
            f"the jitter filter cutoff {cutoff_hz:g} Hz must be above 0 and below half the "
            f"track's sample rate ({nyquist:g} Hz for {rate:g} Hz)",
            path=track.source or None,
        )
    out = _derive(track)
    if track.n_frames == 0 or track.n_markers == 0:
        return out
    if method == "butterworth":
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not 1 <= order <= 8:
            raise FaceLBSError(f"the Butterworth filter order must be a whole number from 1 to 8, not {order!r}")
        skipped = _lowpass_runs(out.positions, _butter_sos(rate, cutoff_hz, int(order)))
        note = f"jitter filtered: zero-phase Butterworth low-pass, order {int(order)}, {cutoff_hz:g} Hz"
    else:
        beta, d_cutoff = float(beta), float(d_cutoff)
        if not (math.isfinite(beta) and beta >= 0):
            raise FaceLBSError(f"the 1€ filter beta must be a number >= 0, not {beta!r}")
        if not (math.isfinite(d_cutoff) and d_cutoff > 0):
            raise FaceLBSError(f"the 1€ filter derivative cutoff must be a positive number of Hz, not {d_cutoff!r}")
        p = track.positions
        fwd = _one_euro_pass(p, rate, cutoff_hz, beta, d_cutoff)
        bwd = _one_euro_pass(p[::-1], rate, cutoff_hz, beta, d_cutoff)[::-1]
        avg = 0.5 * (fwd + bwd)
        # Samples with only some axes missing are gaps to the filter; keep their valid axes as they were.
        partial = np.isnan(avg) & ~np.isnan(p)
        avg[partial] = p[partial]
        out.positions = avg
        skipped = 0
        note = f"jitter filtered: 1€ filter forward and backward, min cutoff {cutoff_hz:g} Hz, beta {beta:g}"
    if skipped:
        note += f" ({skipped} runs of fewer than {_MIN_FILTER_RUN} samples between gaps left unfiltered)"
    out.warnings.append(note)
    return out


# ---------------------------------------------------------------- resampling


def resample(track: Track, rate: float, method: str = "linear") -> Track:
    """The track at a new sample rate, by interpolation at the new sample times.

    Sample k of the result is at time k / rate from the same sample 0 (the time
    origin and ``first_frame`` are kept; frame numbers then count frames of
    the new rate). There are floor(duration * rate) + 1 samples, duration =
    (n_frames - 1) / old rate. method: 'linear', or 'cubic' (a cubic spline
    per run of valid samples). Gaps stay gaps: a new sample is NaN unless both
    source samples around it are valid (a time that hits a source sample
    exactly needs only that one).

    Anti-aliasing: when the new rate is less than half the old one, the valid
    runs are first low-passed at the new Nyquist frequency (rate / 2) with a
    zero-phase 4th-order Butterworth, so motion faster than the new rate can
    carry does not fold back as slow wobble.
    """
    _choice(method, RESAMPLE_METHODS, "resampling method")
    src = _check_rate(track)
    try:
        rate = float(rate)
    except (TypeError, ValueError):
        raise FaceLBSError(f"the new sample rate must be a number, not {rate!r}") from None
    if not (math.isfinite(rate) and rate > 0):
        raise FaceLBSError(f"the new sample rate must be a positive number, not {rate:g}")
    n_src = track.n_frames
    if n_src == 0:
        raise FaceLBSError("the track has no samples to resample", path=track.source or None)
    p = np.array(track.positions, dtype=np.float64, copy=True)
    notes = []
    if src / rate > 2.0 and n_src >= _MIN_FILTER_RUN:
        _lowpass_runs(p, _butter_sos(src, rate / 2.0, 4))
        notes.append(f"low-passed at {rate / 2:g} Hz before downsampling (anti-aliasing)")
    step = src / rate  # source samples per new sample
    n_new = int(math.floor((n_src - 1) / step + _EPS)) + 1
    s = np.arange(n_new, dtype=np.float64) * step
    i0 = np.minimum(np.floor(s + _EPS).astype(np.int64), n_src - 1)
    frac = s - i0
    exact = frac <= _EPS
    frac[exact] = 0.0
    i1 = np.minimum(i0 + 1, n_src - 1)
    f = frac[:, None, None]
    lin = (1.0 - f) * p[i0] + f * p[i1]
    # 0 * NaN is NaN: where a time hits a sample exactly the next one must not matter.
    new = np.where(exact[:, None, None], p[i0], lin)
    if method == "cubic":
        from scipy.interpolate import CubicSpline

        missing = np.isnan(p).any(axis=2)
        for j in range(track.n_markers):
            starts, lengths = runs(~missing[:, j])
            for st, n in zip(starts.tolist(), lengths.tolist()):
                if n < 4:
                    continue  # too short for a cubic: the linear values stand
                k = (s >= st - _EPS) & (s <= st + n - 1 + _EPS)
                if k.any():
                    new[k, j] = CubicSpline(np.arange(st, st + n, dtype=np.float64), p[st : st + n, j])(
                        np.clip(s[k], st, st + n - 1)
                    )
    out = _derive(track, positions=new, rate=rate)
    out.warnings.append(
        f"resampled from {src:g} Hz to {rate:g} Hz ({method}): {n_src} -> {n_new} samples"
        + (f"; {notes[0]}" if notes else "")
        + f"; frame numbers now count {rate:g} Hz frames from {track.first_frame}"
    )
    return out


# ---------------------------------------------------------------- frames


def select_frames(track: Track, start=None, end=None) -> Track:
    """Frames ``start``..``end`` (inclusive, the file's numbering), clamped to the take.

    None means the take's first / last frame. A range that selects nothing
    raises FaceLBSError. The result's first_frame is the first frame kept.
    """
    first = int(track.first_frame)
    last = first + track.n_frames - 1
    if track.n_frames == 0:
        raise FaceLBSError("the track has no frames to select from", path=track.source or None)
    lo = first if start is None else max(int(start), first)
    hi = last if end is None else min(int(end), last)
    if lo > hi:
        asked = f"{'start' if start is None else start}-{'end' if end is None else end}"
        raise FaceLBSError(
            f"frame range {asked} selects no frames: the take has frames {first}-{last}", path=track.source or None
        )
    out = _derive(track, positions=np.array(track.positions[lo - first : hi - first + 1], copy=True), first_frame=lo)
    if (lo, hi) != (first, last):
        out.warnings.append(f"kept frames {lo}-{hi} of {first}-{last}")
    return out


def with_first_frame(track: Track, first: int) -> Track:
    """The same samples numbered from ``first`` (reports and frame ranges use the new numbers)."""
    if isinstance(first, bool) or not isinstance(first, (int, np.integer)):
        raise FaceLBSError(f"the first frame number must be a whole number, not {first!r}")
    out = _derive(track, first_frame=int(first))
    if int(first) != int(track.first_frame):
        out.warnings.append(f"frames renumbered from {int(first)} (the file starts at {track.first_frame})")
    return out


# ---------------------------------------------------------------- marker names


def _suggest(name: str, names) -> str:
    """' (did you mean ...?)' from difflib, comparing case-insensitively and without prefixes."""
    keys = {}
    for n in names:
        keys.setdefault(str(n).lower(), n)
        keys.setdefault(str(n).rsplit(":", 1)[-1].lower(), n)
    close = difflib.get_close_matches(str(name).lower(), list(keys), n=6, cutoff=0.6)
    hits = list(dict.fromkeys(keys[c] for c in close))[:3]
    return f" (did you mean {', '.join(repr(h) for h in hits)}?)" if hits else ""


def unknown_names(names: list, available, what="marker") -> FaceLBSError:
    """The error for names not in ``available``, each with its nearest match suggested."""
    parts = [f"{n!r}{_suggest(n, available)}" for n in names]
    s = "s" if len(names) > 1 else ""
    shown = ", ".join(list(available)[:12]) + (", ..." if len(available) > 12 else "")
    return FaceLBSError(f"unknown {what}{s} {'; '.join(parts)}; the track has: {shown}")


def select_markers(track: Track, names=None, exclude=None) -> Track:
    """Only the markers ``names`` (in that order; None: all), minus ``exclude``.

    Unknown names raise FaceLBSError with close matches; so does a selection
    that leaves no markers.
    """
    names = list(track.names) if names is None else [names] if isinstance(names, str) else list(names)
    exclude = [] if exclude is None else [exclude] if isinstance(exclude, str) else list(exclude)
    have = set(track.names)
    bad = [n for n in dict.fromkeys(names + exclude) if n not in have]
    if bad:
        raise unknown_names(bad, track.names)
    drop = set(exclude)
    keep = [n for n in dict.fromkeys(names) if n not in drop]
    if not keep:
        raise FaceLBSError("the marker selection leaves no markers", path=track.source or None)
    if keep == list(track.names):
        return _derive(track)
    idx = [track.names.index(n) for n in keep]
    out = _derive(track, positions=np.array(track.positions[:, idx], copy=True), names=keep)
    out.warnings.append(f"kept {len(keep)} of {track.n_markers} markers")
    return out


def strip_prefixes(names) -> list:
    """Names without their 'Subject:' prefixes, as long as they stay unique.

    'Subject:LBrow' -> 'LBrow'. Where two names would become the same, those
    keep as many ':' parts as it takes to tell them apart ('Body1:Marker1',
    'Body2:Marker1'); a name without a prefix keeps its spot.
    """
    parts = [str(n).split(":") for n in names]
    level = [1] * len(parts)

    def label(i):
        return ":".join(parts[i][-level[i] :])

    while True:
        seen = {}
        for i in range(len(parts)):
            seen.setdefault(label(i), []).append(i)
        grow = [i for group in seen.values() if len(group) > 1 for i in group if level[i] < len(parts[i])]
        if not grow:
            return [label(i) for i in range(len(parts))]
        for i in grow:
            level[i] += 1


def strip_subject_prefixes(track: Track) -> Track:
    """The track with ``strip_prefixes`` applied to its marker names."""
    new = strip_prefixes(track.names)
    out = _derive(track, names=new)
    changed = [(a, b) for a, b in zip(track.names, new) if a != b]
    if changed:
        kept = sum(1 for a, b in zip(track.names, new) if ":" in b)
        out.warnings.append(
            f"removed name prefixes from {len(changed)} markers (e.g. {changed[0][0]!r} -> "
            f"{changed[0][1]!r})" + (f"; {kept} kept a prefix to stay unique" if kept else "")
        )
    return out


def rename_markers(track: Track, mapping: dict) -> Track:
    """Markers renamed by ``mapping`` (old -> new); names not in it stay.

    Unknown old names, empty new names and renames that would give two
    markers the same name raise FaceLBSError.
    """
    bad = [k for k in mapping if k not in set(track.names)]
    if bad:
        raise unknown_names(bad, track.names)
    new = [str(mapping.get(n, n)) for n in track.names]
    empty = [k for k, v in mapping.items() if not str(v).strip()]
    if empty:
        raise FaceLBSError(f"empty new name for marker {empty[0]!r}")
    dup = sorted({n for n in new if new.count(n) > 1})
    if dup:
        who = [f"{o!r}" for o, n in zip(track.names, new) if n == dup[0]]
        raise FaceLBSError(f"renaming would give {len(who)} markers the name {dup[0]!r}: {', '.join(who)}")
    out = _derive(track, names=new)
    n = sum(1 for a, b in zip(track.names, new) if a != b)
    if n:
        out.warnings.append(f"renamed {n} markers")
    return out


_SEP = re.compile(r"[_\-\s.]+")
_WORD = re.compile(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+")
_SIDES = {"l": "L", "left": "L", "r": "R", "right": "R"}


def _tokens(name: str):
    """(sides, words): the name without its prefix, split at separators and camelCase humps."""
    base = str(name).rsplit(":", 1)[-1]
    words = [w.lower() for chunk in _SEP.split(base) for w in _WORD.findall(chunk)]
    sides = tuple(sorted({_SIDES[w] for w in words if w in _SIDES}))
    return sides, [w for w in words if w not in _SIDES]


def _keys(name: str):
    """Ever looser keys for one name; a match at an earlier key is more certain."""
    sides, words = _tokens(name)
    base = str(name).rsplit(":", 1)[-1]
    return (
        str(name),
        _SEP.sub("", base).lower(),  # case, prefix and separators ignored
        (sides, "".join(words)),  # side written anywhere: LBrow_Out ~ Brow_L_Out
        (sides, tuple(sorted(words))),  # word order ignored: Lip_Upper_L ~ L_Upper_Lip
    )


def match_names(source_names, target_names) -> dict:
    """Confident source -> target name matches, one to one.

    Names are compared at ever looser levels: exactly; ignoring case, the
    'Subject:' prefix and the separators '_', '-', ' ', '.'; with the side
    (L/R/Left/Right, also as a leading capital 'LBrow') taken out wherever it
    is written; finally ignoring word order. A pair matches only when, at the
    first level that links them, no other source or target name (matched or
    not) shares the key; names left unmatched are not in the result. 'Subject:LBrow_Out' matches 'Brow_L_Out';
    'Brow_Out' never matches 'Brow_L_Out' (the side must agree).
    """
    src = list(dict.fromkeys(source_names))
    tgt = list(dict.fromkeys(target_names))
    skeys = {s: _keys(s) for s in src}
    tkeys = {t: _keys(t) for t in tgt}
    result = {}
    used = set()
    for level in range(4):
        # Keys are counted over ALL names, matched or not: if 'Jaw' took 'Jaw', 'jaw' is
        # still as close to 'Jaw' as to 'JAW', so it gets neither.
        by_s, by_t = {}, {}
        for s in src:
            by_s.setdefault(skeys[s][level], []).append(s)
        for t in tgt:
            by_t.setdefault(tkeys[t][level], []).append(t)
        for k, ss in by_s.items():
            tt = by_t.get(k)
            if (
                len(ss) == 1
                and tt is not None
                and len(tt) == 1
                and k not in ("", ((), ""), ((), ()))
                and ss[0] not in result
                and tt[0] not in used
            ):
                result[ss[0]] = tt[0]
                used.add(tt[0])
    return {s: result[s] for s in src if s in result}


# ---------------------------------------------------------------- summary and pipeline


def summarize(track: Track, report: GapReport | None = None) -> dict:
    """Facts for the import summary (UI and CLI); ``report`` from fill_gaps adds what was filled."""
    n = track.n_frames
    rate = float(track.rate)
    mask = gap_mask(track) if track.positions.size else np.zeros((n, track.n_markers), dtype=bool)
    per = {m: 100.0 * float(mask[:, j].mean()) if n else 0.0 for j, m in enumerate(track.names)}
    d = {
        "source": track.source,
        "format": track.format,
        "markers": track.n_markers,
        "names": list(track.names),
        "frames": n,
        "first_frame": int(track.first_frame),
        "last_frame": int(track.first_frame) + n - 1,
        "rate": rate,
        "rate_from_file": bool(track.rate_from_file),
        "units": track.units,
        "dims": track.dims,
        "duration": (n - 1) / rate if n > 1 and rate > 0 else 0.0,
        "gap_percent": 100.0 * float(mask.mean()) if mask.size else 0.0,
        "gap_percent_per_marker": per,
        "mostly_missing": [m for m, p in per.items() if p > 100.0 * MOSTLY_MISSING],
        "filled": 0,
        "unfilled_gaps": None,
        "warnings": list(track.warnings),
    }
    if report is not None:
        d["filled"] = int(report.filled)
        d["unfilled_gaps"] = len(report.unfilled)
    return d


def format_summary(d: dict) -> str:
    """One line: '41 markers, 1499 frames (0-1498) at 60 Hz, 24.97 s, 3D, units cm, 0.4% gaps, 12 samples filled'."""
    rate_note = "" if d.get("rate_from_file", True) else " (assumed)"
    s = (
        f"{d['markers']} markers, {d['frames']} frames ({d['first_frame']}-{d['last_frame']}) at "
        f"{d['rate']:g} Hz{rate_note}, {d['duration']:.2f} s, {d['dims']}D, units {d['units']}, "
        f"{d['gap_percent']:.1f}% gaps"
    )
    if d.get("filled"):
        s += f", {d['filled']} samples filled"
    if d.get("unfilled_gaps"):
        s += f", {d['unfilled_gaps']} gaps unfilled"
    if d.get("mostly_missing"):
        s += f", {len(d['mostly_missing'])} markers mostly missing"
    return s


def process(
    track: Track,
    *,
    fill_max_gap=None,
    fill_method="cubic",
    cutoff_hz=None,
    filter_method="butterworth",
    rate=None,
    frame_range=None,
    markers=None,
    strip_prefixes=False,
    filter_order=2,
    filter_beta=0.0,
    resample_method="linear",
):
    """The import pipeline; returns (new Track, summarize() dict with a 'steps' list).

    Order: strip prefixes (strip_prefixes=True) -> select markers (markers: a
    list of names; with stripping, stripped or original names both work) ->
    frame range (frame_range=(start, end), file numbering, inclusive, either
    may be None) -> fill gaps (fill_max_gap frames, fill_method; None: no
    filling) -> filter jitter (cutoff_hz, filter_method, filter_order,
    filter_beta; None: no filter; the cutoff is checked against the capture
    rate) -> resample (rate; None or the same rate: none, resample_method).
    Any option left at None skips its step.
    """
    steps = []
    out = track
    if strip_prefixes:
        original = list(out.names)
        out = strip_subject_prefixes(out)
        if markers is not None:
            alias = dict(zip(original, out.names))
            markers = [markers] if isinstance(markers, str) else list(markers)
            markers = [alias.get(m, m) for m in markers]
        steps.append("strip_prefixes")
    if markers is not None:
        out = select_markers(out, markers)
        steps.append("select_markers")
    if frame_range is not None:
        start, end = frame_range
        out = select_frames(out, start, end)
        steps.append("select_frames")
    report = None
    if fill_max_gap is not None:
        out, report = fill_gaps(out, fill_max_gap, fill_method)
        steps.append("fill_gaps")
    if cutoff_hz is not None:
        out = filter_jitter(out, cutoff_hz, filter_order, filter_method, beta=filter_beta)
        steps.append("filter_jitter")
    if rate is not None and not math.isclose(float(rate), float(out.rate), rel_tol=1e-12):
        out = resample(out, rate, resample_method)
        steps.append("resample")
    if out is track:
        out = _derive(track)
    summary = summarize(out, report)
    summary["steps"] = steps
    summary["gap_report"] = report
    return out, summary
