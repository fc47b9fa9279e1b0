"""Fewer keyframes on the take's curves, with a bounded error.

A curve is keyed on samples and played back linearly between its keys. ``reduce_keys`` chooses the
samples to keep so that the curve through them stays within a tolerance of every sample, which is
then its largest error anywhere (two polylines whose corners are samples differ most at a sample).
The choice is a greedy sweep down the frames, all curves of a take at once (a cone of the slopes
still possible from the last key, as in the sliding-window simplification of polylines). Rests
near 0 can be made exactly 0, so that Blender skips a shape key while it rests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import FaceLBSError

# A rest shorter than this many samples is a curve crossing 0, not a rest: not worth a key at each end.
MIN_REST = 4
# Frames per stretch swept side by side (see _chunked_sweep).
_CHUNK = 256


@dataclass
class Reduced:
    """kept (F, C) bool: the samples to key. values (F, C): what to key there (the samples, exactly 0 in
    rests; NaN where not kept). error (C,): the largest |curve - sample| over each curve's samples.
    n_samples: the samples there were (not NaN)."""

    kept: np.ndarray
    values: np.ndarray
    error: np.ndarray
    n_samples: int

    @property
    def fraction(self) -> float:
        """Kept samples over the samples there were."""
        return float(self.kept.sum() / self.n_samples) if self.n_samples else 1.0


def _largest_error(x, y, work, kept) -> np.ndarray:
    """(C,) the largest |polyline through the kept samples of work - y| over each column's samples, all
    columns at once: each sample between the kept ones before and after it (held past the ends)."""
    F, C = y.shape
    if not F:
        return np.zeros(C)
    rows = np.arange(F)[:, None]
    before = np.maximum.accumulate(np.where(kept, rows, -1), axis=0)
    after = np.minimum.accumulate(np.where(kept, rows, F)[::-1], axis=0)[::-1]
    cols = np.arange(C)[None, :]
    b = np.where(before < 0, after, before)
    a = np.where(after >= F, b, after)
    b = np.where(b >= F, 0, b)
    a = np.where(a >= F, 0, a)
    xb, xa = x[b], x[a]
    span = xa - xb
    t = np.divide(x[:, None] - xb, span, out=np.zeros((F, C)), where=span > 0)
    curve = work[b, cols] + t * (work[a, cols] - work[b, cols])
    err = np.where(np.isfinite(y) & kept.any(axis=0)[None, :], np.abs(curve - np.nan_to_num(y)), 0.0)
    return err.max(axis=0)


def _ends(present) -> np.ndarray:
    """(F, C) bool: each column's first and last present sample."""
    F, C = present.shape
    out = np.zeros_like(present)
    has = present.any(axis=0)
    cols = np.flatnonzero(has)
    out[present.argmax(axis=0)[has], cols] = True
    out[F - 1 - present[::-1].argmax(axis=0)[has], cols] = True
    return out


def _rests(near, min_rest):
    """(in a rest, a rest's end) (F, C) bool: runs of at least min_rest True samples down each column."""
    F, C = near.shape
    pad = np.zeros((1, C), bool)
    d = np.diff(np.concatenate([pad, near, pad]).astype(np.int8), axis=0)
    starts, ends = np.nonzero(d.T == 1), np.nonzero(d.T == -1)  # (column, row), in column order
    length = ends[1] - starts[1]
    long = length >= min_rest
    rest = np.zeros((C, F + 1), np.int32)
    np.add.at(rest, (starts[0][long], starts[1][long]), 1)
    np.add.at(rest, (ends[0][long], ends[1][long]), -1)
    inside = np.cumsum(rest, axis=1)[:, :F].T > 0
    edge = np.zeros((F, C), bool)
    edge[starts[1][long], starts[0][long]] = True
    edge[ends[1][long] - 1, ends[0][long]] = True
    return inside, edge


def _sweep(x, work, allow, present, forced):
    """The keys, in one pass down the rows for all columns at once (x: (F, C), each column's frames): a
    curve's stretch from its last key goes on while some line from that key through the new sample
    passes within the allowance of every sample since (the slopes still possible narrow to a cone);
    the sample before the first one that leaves the cone becomes the next key. Forced samples and each
    column's first are keys whatever the cone."""
    F, C = work.shape
    kept = np.zeros((F, C), bool)
    kx, ky = np.zeros(C), np.zeros(C)
    lo, hi = np.full(C, -np.inf), np.full(C, np.inf)
    px, py = np.zeros(C), np.zeros(C)
    prow = np.full(C, -1)
    started = np.zeros(C, bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for j in range(F):
            p = present[j]
            xj, yj = x[j], work[j]
            slope = (yj - ky) / (xj - kx)
            # The new sample leaves the cone: the previous one becomes the key it starts from.
            move = p & started & ~((slope >= lo) & (slope <= hi))
            if move.any():
                kept[prow[move], move] = True
                kx[move], ky[move] = px[move], py[move]
                lo[move], hi[move] = -np.inf, np.inf
            key = p & (forced[j] | ~started)
            if key.any():
                kept[j, key] = True
                kx[key], ky[key] = xj[key], yj[key]
                lo[key], hi[key] = -np.inf, np.inf
                started |= key
            narrow = p & ~key
            if narrow.any():
                dx = xj - kx
                a = allow[j]
                lo = np.where(narrow, np.maximum(lo, (yj - a - ky) / dx), lo)
                hi = np.where(narrow, np.minimum(hi, (yj + a - ky) / dx), hi)
            px, py = np.where(p, xj, px), np.where(p, yj, py)
            prow = np.where(p, j, prow)
    return kept


def _chunked_sweep(x, work, allow, present, forced, rows=_CHUNK):
    """_sweep on stretches of ``rows`` frames side by side, the frame between two stretches a key of
    both (a handful of keys more per curve), so the sweep's Python loop runs over rows, not F, frames."""
    F, C = work.shape
    if F <= 2 * rows:
        return _sweep(np.repeat(x[:, None], C, axis=1), work, allow, present, forced)
    K = -(-(F - 1) // rows)
    at = np.arange(K)[:, None] * rows + np.arange(rows + 1)[None, :]  # (K, rows + 1), overlapping by one
    inside = at < F
    at = np.minimum(at, F - 1)

    def side_by_side(a):  # (F, C) -> (rows + 1, K * C), stretch k's curve c in column k * C + c
        return a[at].transpose(1, 0, 2).reshape(rows + 1, K * C)

    P = side_by_side(present) & np.repeat(inside.T, C, axis=1)
    X = np.repeat(x[at].T, C, axis=1)
    kept = _sweep(X, side_by_side(work), side_by_side(allow), P, side_by_side(forced) | _ends(P))
    out = np.zeros((F, C), bool)
    k3 = kept.reshape(rows + 1, K, C).transpose(1, 0, 2)  # (K, rows + 1, C)
    out[at[inside]] = k3[inside]  # the shared frames agree: a key of both stretches or of neither
    return out


def reduce_keys(x, y, tol, *, rest=False, min_rest=MIN_REST) -> Reduced:
    """The samples to key of curves y (F, C) sampled at frames x (F,) (NaN: no sample there).

    tol: scalar or (C,), the largest |error| allowed at any sample, also once the keys are rounded to
    float32 (Blender's keyframes). rest: runs of at least min_rest
    samples within tol of 0 become exactly 0 there (their two ends kept, so the key is 0 all along).
    The first and last sample of each curve, and the samples next to a missing one, are always kept.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if y.ndim != 2 or x.shape != (y.shape[0],):
        raise FaceLBSError(f"reduce_keys needs frames (F,) and values (F, C), got {x.shape} and {y.shape}")
    F, C = y.shape
    tol = np.broadcast_to(np.asarray(tol, dtype=np.float64), (C,))
    if np.any(~np.isfinite(tol)) or np.any(tol < 0):
        raise FaceLBSError("the key reduction tolerance must be a number >= 0")
    if F > 1 and not np.all(np.diff(x) > 0):
        raise FaceLBSError("reduce_keys needs strictly increasing frames")
    present = np.isfinite(y)
    work = np.where(present, y, 0.0)
    # Keys are stored in float32: what rounding to it may add comes off the tolerance, so it holds there.
    big = np.abs(work).max(axis=0) if F else np.zeros(C)
    tol = np.maximum(tol - 4 * np.finfo(np.float32).eps * big, 0.0)
    allow = np.broadcast_to(tol, (F, C)).copy()
    kept = np.zeros((F, C), bool)
    if rest:
        inside, edge = _rests(present & (np.abs(work) <= tol), min_rest)
        # Zeroing uses up part of the tolerance there; the polyline may use the rest.
        allow = np.where(inside, tol - np.abs(work), allow)
        work = np.where(inside, 0.0, work)
        kept |= edge
    gap_edge = np.zeros_like(present)
    gap_edge[1:] |= present[1:] & ~present[:-1]
    gap_edge[:-1] |= present[:-1] & ~present[1:]
    kept = (kept | _ends(present) | gap_edge) & present
    kept |= _chunked_sweep(x, work, allow, present, kept)
    values = np.where(kept, work, np.nan)
    return Reduced(kept, values, _largest_error(x, y, work, kept), int(present.sum()))


def key_tolerance(reduce, percent, size) -> float | None:
    """The tolerance in the face's units for a tolerance in per cent of its size; None: no reduction."""
    if not reduce:
        return None
    return float(percent) / 100.0 * float(size)


def reduce_scaled(x, y, tol, scale) -> tuple:
    """([(frames, values)] per column of curves y (F, C) at frames x, the Reduced or None): with tol (the
    face's units, None: every sample kept) and scale (C,) what one unit of each curve moves a vertex by at
    most, so no vertex moves by more than tol off its sampled place; rests exactly 0. The Reduced's error
    is in the face's units."""
    y = np.asarray(y, dtype=np.float64)
    if tol is None or not y.shape[1]:
        return [(x, y[:, i]) for i in range(y.shape[1])], None
    scale = np.asarray(scale, dtype=np.float64)
    red = reduce_keys(x, y, tol / scale, rest=True)
    curves = [(x[red.kept[:, i]], red.values[red.kept[:, i], i]) for i in range(y.shape[1])]
    red.error *= scale
    return curves, red


# The share of the tolerance each axis' keys may use: a vertex's error is the sum of its keys' errors
# times their weights (which sum to at most 1 on an axis), and three axes make a distance of sqrt(3)
# times one; the jaw's channels, reduced REACH times tighter, take the last hundredth.
AXIS_SHARE = 1.0 / (np.sqrt(3.0) * 1.01)


def face_bound(weights, columns, axes, error) -> float:
    """The largest distance any vertex can be off the unreduced result: weights (N, G) (a key's vertex
    weights, |w|), columns (K,) each key's weight column, axes (K,) its axis, error (K,) its largest value
    error times its scale (what one unit of its curve moves a vertex of weight 1 by): max over the
    vertices of sqrt(sum over axes of (sum over the axis' keys of |w_k| error_k)^2)."""
    w = np.abs(np.asarray(weights, dtype=np.float32))
    columns, axes = np.asarray(columns, dtype=np.int64), np.asarray(axes, dtype=np.int64)
    error = np.asarray(error, dtype=np.float64)
    total = np.zeros(len(w))
    for a in range(3):
        on = axes == a
        if on.any():
            # Keys on one group share its column: their errors add on it.
            e = np.bincount(columns[on], weights=error[on], minlength=w.shape[1])
            total += (w @ e.astype(np.float32)).astype(np.float64) ** 2
    return float(np.sqrt(total.max())) if len(total) else 0.0


def reduction_note(what, red, size, bound=None) -> str:
    """'marker keys: 9.6 % of 184,377 samples kept, largest change 0.05 % of the face size' ('' for none);
    bound: the largest change any vertex of the face can see (face_bound), said instead of the curves'."""
    if red is None or red.n_samples == 0:
        return ""
    worst = float(red.error.max()) if red.error.size else 0.0
    kept = f"{100 * red.fraction:.1f} % of {red.n_samples:,} samples kept"
    if bound is not None:
        pct = f"{100 * bound / size:.3g} %" if size > 0 else f"{bound:.3g}"
        return f"{what} keys: {kept}, no vertex of the face off by more than {pct} of the face size"
    pct = f"{100 * worst / size:.3g} %" if size > 0 else f"{worst:.3g}"
    return f"{what} keys: {kept}, largest change {pct} of the face size"
