"""Gaps closed once the whole take is tracked: a marker lost for a few frames is looked for from its
nearest sample in time, moved by the face's own motion between the two frames (the depth model's
camera, depth.learn_depth, fit to the markers seen on each frame). The tracker, going frame by frame,
can only predict a lost dot from its neighbours, and a chin or jaw dot with its parallax and the
jaw's own motion moves unlike them; the motion between two nearby frames is right where the place
predicted for one frame is not. The same identity tests as the tracker's: a dot nobody else took,
nearest to this marker's place and clearly nearer it than to any other marker. Not on the frames of
a whip, where a streak's piece lies off its centre. numpy only.
"""

from __future__ import annotations

import numpy as np

from .depth import camera_places, learn_depth
from .identity import AMBIGUITY_RATIO, ROBUST_FRACTION, assign, nearest_other

# Frames a gap is bridged over from the nearest sample (dots missing on a frame or two in between).
REACH_FRAMES = 10
# A sample is taken only at this confidence (and clearly nearer its place than any other marker's).
_MIN_CONFIDENCE = 0.25
# A whip: the face moving over this many dot diameters a frame.
WHIP_DIAMETERS = 2.0
# Frames with this fraction of markers found teach the depths.
_LEARN_FOUND = 0.6


def relink(pos, conf, frames, ref, spacing, tol, dot_radius=None):
    """(positions (F, N, 2), confidence (F, N)) with gaps closed from the nearest samples in time.

    pos, conf: the tracker's; frames: per frame (xy (K, 2), score (K,) or None) of its detections,
    in pos's pixels; ref, spacing: the neutral frame's layout; tol (N,): how far a sample may be from
    its place (the tracker's reacquisition tolerance); dot_radius: the dots' (px), if known, for the
    frames of a whip (see below). A forward sweep then a backward one, each sample found becoming the
    start of the next frame's look.
    """
    pos, conf = np.array(pos, dtype=np.float64), np.array(conf, dtype=np.float64)
    F, N = pos.shape[:2]
    found = np.isfinite(pos[..., 0])
    if F < 2 or N < 6 or found.all():
        return pos, conf
    learn = pos[found.mean(1) >= _LEARN_FOUND]
    z = learn_depth(ref, learn, np.isfinite(learn[..., 0]).astype(np.float64))
    finite = spacing[np.isfinite(spacing)]
    scale = ROBUST_FRACTION * (float(np.median(finite)) if finite.size else 10.0)
    G = camera_places(ref, z, pos, scale)
    fast = _whip_frames(pos, dot_radius)
    # There a marker not seen on the frame before or after is a gap: found again mid-whip, what it
    # found is as likely a piece of its streak.
    seen = np.isfinite(pos[..., 0])
    alone = np.zeros_like(seen)
    alone[1:-1] = seen[1:-1] & ~(seen[:-2] & seen[2:])
    alone &= fast[:, None]
    pos[alone], conf[alone] = np.nan, 0.0
    for order in (range(F), range(F - 1, -1, -1)):
        last = np.full(N, -(10**9))
        for t in order:
            seen = np.isfinite(pos[t, :, 0])
            last[seen] = t
            lost = np.flatnonzero(~seen & (np.abs(t - last) <= REACH_FRAMES))
            if lost.size and len(frames[t][0]) and not fast[t]:
                _look(pos, conf, t, lost, last, G, frames[t], tol)
                last[np.isfinite(pos[t, :, 0])] = t
    return pos, conf


def _whip_frames(pos, dot_radius):
    """(F,) bool: the frames of a whip, where the face moves over WHIP_DIAMETERS dot diameters both into
    and out of them (or no marker is followed into or out of them): the dots are smeared over more
    than their size even at a short shutter, and a piece of a streak lies off its centre, so no gap
    is closed there (the tracker's look, which knows streaks, stands). None without a dot size."""
    F = len(pos)
    if dot_radius is None or F < 3:
        return np.zeros(F, bool)
    quick = ~(_median_rows(np.linalg.norm(np.diff(pos, axis=0), axis=-1)) <= WHIP_DIAMETERS * 2.0 * dot_radius)
    return np.concatenate([[False], quick[:-1] & quick[1:], [False]])


def _median_rows(a):
    """Per row the median of a (T, N)'s finite entries, NaN for a row with none."""
    out = np.full(len(a), np.nan)
    ok = np.isfinite(a).any(1)
    out[ok] = np.nanmedian(a[ok], axis=1)
    return out


def _look(pos, conf, t, lost, last, G, frame, tol):
    """Lost markers of frame t matched, in place, to its free detections near where their last
    samples, moved by the camera's motion since, put them."""
    s = last[lost]
    Q = pos[s, lost] + G[t, lost] - G[s, lost]
    ok = np.isfinite(Q).all(1)
    lost, Q = lost[ok], Q[ok]
    xy, score = frame
    seen = np.isfinite(pos[t, :, 0])
    if not lost.size:
        return
    taken = (np.linalg.norm(xy[:, None] - pos[t][seen][None], axis=-1) < 1e-6).any(1)
    free = np.flatnonzero(~taken)
    if not free.size:
        return
    gate = tol[lost]
    m = assign(Q, xy[free], gate)
    others = pos[t].copy()
    others[lost] = Q
    for i in np.flatnonzero(m >= 0):
        j, k = lost[i], free[m[i]]
        r = float(np.linalg.norm(xy[k] - Q[i]))
        if not r < AMBIGUITY_RATIO * nearest_other(others, xy[k], j):
            continue
        c = (1.0 - (r / gate[i]) ** 2) * (1.0 if score is None else float(score[k]))
        if c >= _MIN_CONFIDENCE:
            pos[t, j], conf[t, j] = xy[k], c
