"""Marker-track clean-up between reading a file and baking it: pure numpy (+ scipy, imported lazily).

Every function takes a Track and returns a NEW Track (its positions, names and
warnings are copies; the input is never changed) and appends short notes for
the user to the new track's ``warnings``.

Frame numbers in messages and reports are the file's numbering:
``track.first_frame + index``. Times (``time_of``) are seconds from sample 0.

The steps live by job in sibling modules, all re-exported here: gaps (gap_mask,
runs, fill_gaps and the contract with the bake for gaps left unfilled),
filters (filter_jitter, resample) and names (select_markers, strip_prefixes,
rename_markers, match_names, unknown_names). This module keeps the frame
selection, the summary and the pipeline.

The import pipeline (``process``) runs, in this order:
strip prefixes -> select markers -> frame range -> fill gaps -> filter jitter
(after filling, so the filter sees one continuous run instead of two short
ones) -> resample (last, so filtering works at the capture rate and the
anti-alias low-pass sees the cleaned signal).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import FaceLBSError
from .filters import FILTER_METHODS, RESAMPLE_METHODS, filter_jitter, resample
from .gaps import FILL_METHODS, MOSTLY_MISSING, Gap, GapReport, fill_gaps, gap_mask
from .gaps import runs as runs  # not in __all__, but callers use processing.runs
from .names import match_names, rename_markers, select_markers, strip_prefixes, strip_subject_prefixes
from .names import unknown_names as unknown_names  # not in __all__, but callers use processing.unknown_names
from .track import Track
from .trackops import check_rate, derive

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


def time_of(track: Track) -> np.ndarray:
    """Time of every sample in seconds from sample 0 (``index / rate``)."""
    r = check_rate(track)
    return np.arange(track.n_frames, dtype=np.float64) / r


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
    out = derive(track, positions=np.array(track.positions[lo - first : hi - first + 1], copy=True), first_frame=lo)
    if (lo, hi) != (first, last):
        out.warnings.append(f"kept frames {lo}-{hi} of {first}-{last}")
    return out


def with_first_frame(track: Track, first: int) -> Track:
    """The same samples numbered from ``first`` (reports and frame ranges use the new numbers)."""
    if isinstance(first, bool) or not isinstance(first, (int, np.integer)):
        raise FaceLBSError(f"the first frame number must be a whole number, not {first!r}")
    out = derive(track, first_frame=int(first))
    if int(first) != int(track.first_frame):
        out.warnings.append(f"frames renumbered from {int(first)} (the file starts at {track.first_frame})")
    return out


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
) -> tuple:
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
        out = derive(track)
    summary = summarize(out, report)
    summary["steps"] = steps
    summary["gap_report"] = report
    return out, summary
