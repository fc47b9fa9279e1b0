"""Markers followed through a take: identities come from the neutral frame's dots, then each frame
(forwards, then backwards) every marker's position is predicted (constant velocity) and detections
are assigned by an optimal (Hungarian) assignment within a gate of half its nearest-neighbour
distance, so one detection feeds one marker at most. Every match is then checked against the layout
of the face (where the motion of its neighbours puts the marker, identity.local_predictions): one
far from it is another dot and becomes a gap. A marker without its own detection is a gap, never a
carried position; a lost one is found again only where its neighbours put it, on a dot nobody else
claims and nearer to that prediction than to any other marker's (or, lost for long, where the
neighbours' motion from the neutral frame, the face's motion since the last well-seen frame or its
camera with each dot's depth (depth.LayoutDepth) puts it, with the same tests). When most markers find nothing
(a jump, the first sharp frame after motion blur), the whole face is registered onto the frame's
dots first (identity.register), so no block of markers shifts one dot over. Once the whole take
is tracked, gaps are closed from the samples next to them in time (relink.py).
Each sample gets a confidence 0..1 (identity.confidence).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .depth import LayoutDepth
from .identity import (
    AMBIGUITY_RATIO,
    Layout,
    apply_motion,
    assign,
    confidence,
    face_affine,
    face_motion,
    local_predictions,
    match_score,
    nearest_other,
    register,
)
from .relink import relink

# A frame where fewer markers than this fraction find a dot near their prediction is registered anew.
REGISTER_BELOW = 0.7
# A match within this fraction of its gate of the prediction, on a frame where every marker has one,
# needs no layout check (most frames).
SURE_FRACTION = 0.25
# Samples under this confidence are reported as doubtful (kept, flagged); a marker found again
# after a gap needs at least this much, and any sample under DROP is a gap.
DOUBTFUL = 0.5
DROP = 0.25
# A frame on which this fraction of the markers is seen is a fresh start for registration.
_KEY_FRACTION = 0.6
# A lost marker takes a free dot this many tolerances from its prediction, if no other is near.
_REACH = 1.5


@dataclass
class TrackingResult:
    """positions (F, N, 2), NaN in gaps; confidence (F, N) 0..1, 0 in gaps."""

    positions: np.ndarray
    confidence: np.ndarray

    @property
    def doubtful(self) -> np.ndarray:
        """(F, N) bool: samples found but with a confidence under DOUBTFUL."""
        return np.isfinite(self.positions[..., 0]) & (self.confidence < DOUBTFUL)


def frame_points(frame):
    """(xy (K, 2), score (K,) or None) of one frame's detections: a Detections (its ``score``, the
    detector's confidence 0..1, if it has one) or a plain (K, 2) array."""
    xy = getattr(frame, "xy", frame)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    score = getattr(frame, "score", None)
    if score is not None:
        score = np.asarray(score, dtype=np.float64).reshape(-1)
        if score.shape != (len(xy),):
            score = None
    return xy, score


class _Run:
    """One direction's state: every marker's estimate (seen or predicted) and velocity."""

    def __init__(self, layout, gate, tol):
        self.layout = layout
        self.g, self.tol = gate, tol
        N = len(layout.ref)
        self.est = layout.ref.copy()
        self.vel = np.zeros((N, 2))
        self.seen = np.ones(N, bool)
        self.key = self.est  # the markers seen on the last frame most were seen on (NaN: the others)
        # Each marker's anchor: its position and its neighbours' on the frame it was last seen,
        # and whether each neighbour was seen there too.
        self.anchor = layout.ref.copy()
        self.anchor_nb = layout.ref[layout.nbrs]
        self.anchor_seen = np.ones(layout.nbrs.shape, bool)
        self.depth = LayoutDepth(layout.ref, layout.spacing)

    def step(self, det, score):
        """This frame's positions (N, 2; NaN: a gap) and confidence (N,)."""
        N = len(self.est)
        P = self.est + self.vel
        if len(det) == 0:
            return self._advance(np.full((N, 2), np.nan), None, False), np.zeros(N)
        m = assign(P, det, self.g)
        registered = False
        if N >= 3 and (m >= 0).sum() < REGISTER_BELOW * N:
            best = float(match_score(P, det, self.g)) + 0.5
            # From the predictions, or from the last frame most markers were seen on (after a blur
            # the predictions of the markers lost in it are worth little).
            for start in (P, np.where(np.isfinite(self.key), self.key, P)):
                motion, sc = register(start, det, self.g, self.layout.spacing)
                if motion is not None and sc > best:
                    best, moved = sc, apply_motion(motion, start)
                    registered = True
            if registered:
                P = moved
                m = assign(P, det, self.g)
        cur = _positions(det, m)
        off = np.linalg.norm(cur - P, axis=1)
        if (m >= 0).all() and (off < SURE_FRACTION * self.g).all():
            own = P
        else:
            m, own = self._check(P, det, m, off)
            cur = _positions(det, m)
        # A marker found again was looked for farther (_REACH): its dot is judged on that scale.
        placed = confidence(cur, own, own, np.where(self.seen, 1.0, _REACH) * self.tol)
        conf = placed if score is None else placed * np.where(m >= 0, score[np.maximum(m, 0)], 0.0)
        # A marker found again must be where the layout puts it; a faint or slim dot there is only doubtful.
        drop = (conf < DROP) | (~self.seen & (placed < DOUBTFUL))
        cur[drop] = np.nan
        conf[drop] = 0.0
        return self._advance(cur, own, registered), conf

    def _layout(self, cur, found):
        w = np.where(found[self.layout.nbrs], np.where(self.anchor_seen, 1.0, 0.3), 0.0)
        motion = face_motion(self.est, cur, found, self.layout.spacing)
        return local_predictions(self.anchor, self.anchor_nb, cur, w, self.layout, motion)

    def _check(self, P, det, m, off):
        """Matches checked against the layout, lost markers looked for where it puts them.
        Returns the matches (N,) and every marker's prediction (N, 2)."""
        N = len(P)
        found = m >= 0
        cur = _positions(det, m)
        L = self._layout(cur, found)
        r = np.linalg.norm(cur - L, axis=1)
        checked = np.isfinite(r)
        # A match the layout cannot check (no neighbour found) stands only if it is close to its
        # prediction on a frame where most markers found theirs.
        trusted = (off < SURE_FRACTION * self.g) & (found.sum() >= 0.5 * N)
        bad = found & np.where(checked, r > self.tol, ~trusted)
        if bad.any():
            m = np.where(bad, -1, m)
            found = m >= 0
            cur = _positions(det, m)
            L = self._layout(cur, found)
        own = np.where(np.isfinite(L).all(1, keepdims=True), L, P)
        self._reacquire(det, m, L, cur, own)
        # Markers lost for long have stale anchors: looked for where the face's motion from the
        # neutral frame puts them; many lost (after a blur, a fast turn): where its affine motion since
        # the last frame most were seen on puts them; and where the face's camera, with each marker's
        # depth, puts them (a turned head). The same tests each time.
        own = self._look_again(det, m, own, self._from_neutral)
        if (m >= 0).sum() < _KEY_FRACTION * N:
            own = self._look_again(det, m, own, self._from_key)
        own = self._look_again(det, m, own, self.depth.predict, depth=True)
        self._unclaim(det, m)
        return m, own

    def _from_neutral(self, cur, found):
        """Where the neighbours' motion from the neutral frame puts every marker (N, 2), or None."""
        lay = self.layout
        motion = face_motion(lay.ref, cur, found, lay.spacing)
        if motion is None:
            return None
        return local_predictions(lay.ref, lay.ref[lay.nbrs], cur, found[lay.nbrs].astype(np.float64), lay, motion)

    def _from_key(self, cur, found):
        """Where the face's affine motion since the last frame most markers were seen on puts them, or None."""
        return face_affine(self.key, cur, found, self.layout.spacing, self.key)

    def _look_again(self, det, m, own, where, depth=False):
        """Lost markers looked for, in place, where where(cur, found) (N, 2, or None) puts them; returns
        own with those found there predicted there. depth: where is the depth model (its places are the
        identity check too)."""
        found = m >= 0
        if found.all():
            return own
        cur = _positions(det, m)
        Q = where(cur, found)
        if Q is None:
            return own
        self._reacquire(det, m, Q, cur, np.where(found[:, None], own, Q), Q if depth else None)
        return np.where(((m >= 0) & ~found)[:, None], Q, own)

    def _unclaim(self, det, m):
        """Markers unseen on the last frame let go, in place, of a dot that the neutral layout moved by
        the markers seen on both frames puts nearer another marker: a neighbour's dot, not theirs."""
        back = np.flatnonzero((m >= 0) & ~self.seen)
        if not back.size:
            return
        kept = (m >= 0) & self.seen
        cur = np.where(kept[:, None], det[np.maximum(m, 0)], np.nan)
        R = self._from_neutral(cur, kept)
        if R is None:
            return
        G = self.depth.predict(cur, kept)
        for j in back:
            d = np.linalg.norm(R - det[m[j]], axis=1)
            if int(np.nanargmin(d)) != j or (G is not None and _elsewhere(G, det[m[j]], j)):
                m[j] = -1

    def _reacquire(self, det, m, L, cur, own, G=None):
        """Lost markers (m -1) matched, in place, to a free detection near their prediction L (N, 2),
        nearer it than to any other marker's (their dots or predictions); own[j] becomes L[j].
        G: the depth model's places for cur (found: m >= 0), if already known."""
        found = m >= 0
        lost = np.flatnonzero(~found & np.isfinite(L).all(1))
        free = np.setdiff1d(np.arange(len(det)), m[found])
        if not (lost.size and free.size):
            return
        m2 = assign(L[lost], det[free], _REACH * self.tol[lost])
        if not (m2 >= 0).any():
            return
        others = np.where(found[:, None], cur, own)
        # The whole neutral layout as the markers found put it: a dot is taken only by the marker
        # whose place there it is nearest (a neighbour's prediction may have gone astray).
        G = self.depth.predict(cur, found) if G is None else G
        for i in np.flatnonzero(m2 >= 0):
            j, k = lost[i], free[m2[i]]
            if G is not None and _elsewhere(G, det[k], j):
                continue
            if np.linalg.norm(det[k] - L[j]) < AMBIGUITY_RATIO * nearest_other(others, det[k], j):
                m[j], own[j] = k, L[j]

    def _advance(self, cur, own, registered):
        found = np.isfinite(cur).all(1)
        steady = found & self.seen
        v = cur - self.est
        if registered:
            pass  # the jump is not a velocity
        elif steady.sum() >= 3:
            mean = np.median(v[steady], axis=0)
            self.vel = np.where(steady[:, None], v, mean)
        else:
            self.vel = np.where(steady[:, None], v, 0.5 * self.vel)
        pred = own if own is not None else self.est + self.vel
        self.est = np.where(found[:, None], cur, np.where(np.isfinite(pred).all(1, keepdims=True), pred, self.est))
        self.seen = found
        self.depth.add(cur, found)
        if found.sum() >= _KEY_FRACTION * len(found):
            self.key = np.where(found[:, None], cur, np.nan)
        self.anchor[found] = cur[found]
        self.anchor_nb[found] = self.est[self.layout.nbrs[found]]
        self.anchor_seen[found] = found[self.layout.nbrs[found]]
        return cur


def _gates(layout, gate, gate_fraction, reacquire_fraction):
    """Every marker's gate and reacquisition tolerance (N,), pixels (see track_markers)."""
    N = len(layout.ref)
    if gate is not None:
        return np.full(N, float(gate)), np.full(N, 2.0 * float(gate))
    spread = float(np.ptp(layout.ref, axis=0).max()) if N > 1 else 100.0
    nn = np.where(np.isfinite(layout.spacing), layout.spacing, max(spread, 20.0))
    return np.maximum(gate_fraction * nn, 1.5), np.maximum(reacquire_fraction * nn, 1.5)


class Follower:
    """The markers of one frame (the neutral one) followed through the frames next to it, one at a
    time and in one direction (a reader can track while it reads); options as track_markers.

        fol = Follower(frames[n])
        pos, conf = fol.step(frames[n + 1])   # (N, 2) NaN in a gap, (N,)
        pos, conf = fol.step(frames[n + 2])   # ... (another Follower for frames n - 1, n - 2, ...)
    """

    def __init__(self, neutral, *, gate=None, gate_fraction=0.5, reacquire_fraction=0.3, neighbours=6):
        self.layout = Layout.of(frame_points(neutral)[0], neighbours)
        self.n_markers = len(self.layout.ref)
        self._run = None
        if self.n_markers:
            g, tol = _gates(self.layout, gate, gate_fraction, reacquire_fraction)
            self._run = _Run(self.layout, g, tol)

    def step(self, frame):
        """The next frame's positions (N, 2; NaN: a gap) and confidence (N,) of the markers."""
        if self._run is None:
            return np.zeros((0, 2)), np.zeros(0)
        return self._run.step(*frame_points(frame))

    def finish(self, pos, conf, frames, neutral) -> TrackingResult:
        """The whole take's result from the runs' positions (F, N, 2) and confidence (F, N) over frames
        (as track_markers'): gaps closed from the samples next to them in time (relink), then runs of
        a sample or two between gaps made gaps (without_lone_samples)."""
        if self._run is not None:
            lay = self.layout
            radius = getattr(frames[neutral], "radius", None)
            radius = float(np.median(radius)) if radius is not None and len(radius) else None
            pts = [frame_points(f) for f in frames]
            pos, conf = relink(pos, conf, pts, lay.ref, lay.spacing, self._run.tol, radius)
        return TrackingResult(*without_lone_samples(pos, conf, neutral))


def track_markers(frames, neutral=0, **options) -> TrackingResult:
    """Follow the markers of frame ``neutral`` through a take of per-frame detections.

    frames: per frame a Detections or a (K_t, 2) array of dot centres (any pixel convention).
    Column j of the result is the marker found at frames[neutral][j]. Options (Follower's):
    gate: the farthest a marker may be from its prediction (pixels; default ``gate_fraction``, 0.5,
    of its distance to its nearest neighbour on the neutral frame); reacquire_fraction (0.3, of that
    distance; 2 * gate if a gate is given): the farthest a match may be from where its neighbours'
    motion puts it, and a marker lost may be found again; neighbours: how many (6) make the layout.
    """
    F = len(frames)
    fwd = Follower(frames[neutral], **options)
    N = fwd.n_markers
    pos = np.full((F, N, 2), np.nan)
    conf = np.zeros((F, N))
    if N == 0:
        return TrackingResult(pos, conf)
    pos[neutral] = fwd.layout.ref
    conf[neutral] = 1.0
    for t in range(neutral + 1, F):
        pos[t], conf[t] = fwd.step(frames[t])
    back = Follower(frames[neutral], **options)
    for t in range(neutral - 1, -1, -1):
        pos[t], conf[t] = back.step(frames[t])
    return fwd.finish(pos, conf, frames, neutral)


def _positions(det, m):
    """(N, 2): each marker's matched detection (m: index per marker, -1 none), NaN unmatched."""
    return np.where((m >= 0)[:, None], det[np.maximum(m, 0)], np.nan)


def _elsewhere(G, x, j):
    """True if the places G (N, 2) put another marker clearly nearer x (2,) than marker j."""
    return bool(nearest_other(G, x, j) < AMBIGUITY_RATIO * np.linalg.norm(G[j] - x))


def without_lone_samples(pos, conf, neutral, shortest=3):
    """(positions, confidence) with the runs of fewer than ``shortest`` samples between two gaps
    (not on the neutral frame) made gaps: a marker found again for a frame or two is more likely on
    a neighbour's dot (its own hidden) than back, and so short a run is no motion to animate."""
    found = np.isfinite(pos[..., 0])
    F = len(found)
    if F < 3:
        return pos, conf
    # Run starts and ends per marker, from the edges of found (padded with found: the take's ends are no gaps).
    pad = np.concatenate([np.ones((1,) + found.shape[1:], bool), found, np.ones((1,) + found.shape[1:], bool)])
    edge = np.diff(pad.astype(np.int8), axis=0)  # +1 a run starts after a gap, -1 a gap starts
    short = np.zeros_like(found)
    for j in range(found.shape[1]):
        starts, ends = np.flatnonzero(edge[:, j] == 1), np.flatnonzero(edge[:, j] == -1)
        for a in starts:
            later = ends[ends > a]
            b = int(later[0]) if later.size else F
            if b < F and b - a < shortest and not (a <= neutral < b):
                short[a:b, j] = True
    pos = np.where(short[..., None], np.nan, pos)
    return pos, np.where(short, 0.0, conf)


def track_detections(frames, neutral=0, **options) -> np.ndarray:
    """The positions (F, N, 2) of track_markers (same options), NaN where a marker was not found."""
    return track_markers(frames, neutral, **options).positions
