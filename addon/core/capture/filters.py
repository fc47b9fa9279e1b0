"""Jitter filters and resampling of marker tracks: pure numpy, scipy imported lazily.

Both keep gaps as gaps: a filter runs over each marker's runs of valid samples,
and a resampled sample is NaN unless the source samples around it are valid.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import FaceLBSError
from .gaps import runs
from .track import Track
from .trackops import check_rate, choice, derive

FILTER_METHODS = ("butterworth", "one_euro")
RESAMPLE_METHODS = ("linear", "cubic")

# Runs shorter than this are left unfiltered: there is nothing to smooth in 1-2 samples.
_MIN_FILTER_RUN = 3
# Slack for "this target time hits a source sample exactly" (in source samples).
_EPS = 1e-9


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
    choice(method, FILTER_METHODS, "jitter filter")
    rate = check_rate(track)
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
    out = derive(track)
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
    choice(method, RESAMPLE_METHODS, "resampling method")
    src = check_rate(track)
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
    out = derive(track, positions=new, rate=rate)
    out.warnings.append(
        f"resampled from {src:g} Hz to {rate:g} Hz ({method}): {n_src} -> {n_new} samples"
        + (f"; {notes[0]}" if notes else "")
        + f"; frame numbers now count {rate:g} Hz frames from {track.first_frame}"
    )
    return out
