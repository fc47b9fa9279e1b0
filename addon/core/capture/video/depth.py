"""The face's depth from its 2D tracks: each marker's offset out of the face's plane, learned from the
frames tracked so far, so that a turned head's markers are predicted with their parallax (a nose tip
moves farther across the image than the cheeks beside it; a flat layout puts it a dot off).

Model (an affine camera): a marker with neutral-frame position (X, Y) and depth z is seen at
[X, Y, z, 1] @ P_t on frame t (P_t 4 x 2). Depths are found by alternating least squares over the
frames most markers were seen on, cameras per frame in one batched solve. numpy only.
"""

from __future__ import annotations

import numpy as np

from .identity import ROBUST_FRACTION

# Frames kept to learn from (the latest), and how often (in frames added) the depths are refit:
# every 8 at first, then less often, every 32 at most (a long take costs little more).
_KEEP = 96
_REFIT = (8, 32)
_ITERS = 8
# Depths are kept where they bring the fit's RMS below this fraction of the flat fit's, by this many px.
_GAIN = 0.7
_MIN_GAIN_PX = 0.5
# Markers found on a frame for its camera to be fitted.
_MIN_FOUND = 6


def _features(ref, z):
    return np.concatenate([ref, z[:, None], np.ones((len(ref), 1))], axis=1)


def fit_cameras(ref, z, cur, w, ridge=1e-3):
    """Per frame the camera P (T, 4, 2) that best maps [X, Y, z, 1] to cur (T, N, 2) over weights w (T, N)."""
    phi = _features(ref, z)
    # Matrix products (BLAS) rather than einsum: this runs on every frame.
    A = (w @ (phi[:, :, None] * phi[:, None, :]).reshape(len(phi), 16)).reshape(-1, 4, 4) + ridge * np.eye(4)
    B = phi.T[None] @ (w[..., None] * np.nan_to_num(cur))
    return np.linalg.solve(A, B)


def learn_depth(ref, cur, w, iters=_ITERS):
    """Depths (N,) (median 0, in the neutral frame's pixels) from frames cur (T, N, 2) with weights w (T, N)."""
    N = len(ref)
    z = np.zeros(N)
    P = fit_cameras(ref, z, cur, w)
    r = np.where(w[..., None] > 0, np.nan_to_num(cur) - np.einsum("ni,tik->tnk", _features(ref, z), P), 0.0)
    flat = _rms(r, w)
    # The residuals of flat fits are depth times each frame's turn: their first singular vector starts it.
    _u, s, vt = np.linalg.svd(r.transpose(0, 2, 1).reshape(-1, N), full_matrices=False)
    z = vt[0] * s[0] / np.sqrt(max(len(r), 1))
    base = np.concatenate([ref, np.ones((N, 1))], axis=1)
    for _ in range(iters):
        P = fit_cameras(ref, z, cur, w)
        a = P[:, 2]
        b = np.nan_to_num(cur) - np.einsum("ni,tik->tnk", base, P[:, [0, 1, 3]])
        num = np.einsum("tn,tk,tnk->n", w, a, b)
        den = np.einsum("tn,tk,tk->n", w, a, a)
        z = np.where(den > 1e-9, num / np.maximum(den, 1e-9), 0.0)
        z -= np.median(z)
    # Depths only where they explain the motion: a flat face (or too few turns) keeps none.
    P = fit_cameras(ref, z, cur, w)
    deep = _rms(np.nan_to_num(cur) - np.einsum("ni,tik->tnk", _features(ref, z), P), w)
    return z if deep < _GAIN * flat and flat - deep > _MIN_GAIN_PX else np.zeros(N)


def camera_places(ref, z, cur, scale, iters=4):
    """Every marker's place (T, N, 2) on each frame by the camera its found markers (cur (T, N, 2), NaN
    not found) fit, robustly (Cauchy, ``scale`` px: a wrong sample hardly counts); NaN rows on frames
    with fewer than 6 found."""
    ok = np.isfinite(cur).all(-1)
    w = ok.astype(np.float64)
    phi = _features(ref, z)
    for _ in range(iters):
        fit = np.einsum("ni,tik->tnk", phi, fit_cameras(ref, z, cur, w))
        r = np.linalg.norm(np.nan_to_num(cur) - fit, axis=-1)
        w = ok / (1.0 + (r / scale) ** 2)
    fit[ok.sum(1) < _MIN_FOUND] = np.nan
    return fit


def _rms(r, w):
    """The weighted RMS length of residuals r (T, N, 2) over weights w (T, N)."""
    return float(np.sqrt((w * (r * r).sum(-1)).sum() / max(w.sum(), 1.0)))


class LayoutDepth:
    """The markers' depths, learned as the frames come (``add``), and where a frame's found markers
    put all of them (``predict``)."""

    def __init__(self, ref, spacing):
        self.ref = np.asarray(ref, dtype=np.float64)
        self.z = np.zeros(len(self.ref))
        finite = spacing[np.isfinite(spacing)]
        self.scale = ROBUST_FRACTION * (float(np.median(finite)) if finite.size else 10.0)
        self._frames = []
        self._added = 0
        self._stale = False

    def add(self, cur, found, fraction=0.6):
        """One tracked frame (N, 2; found (N,) bool); frames with fewer than ``fraction`` found are skipped."""
        if len(found) < _MIN_FOUND or found.mean() < fraction:
            return
        self._frames.append(np.where(found[:, None], cur, np.nan))
        del self._frames[:-_KEEP]
        self._added += 1
        lo, hi = _REFIT
        if self._added % max(lo, min(hi, self._added // 2 // lo * lo)) == 0:
            self._stale = True  # refit when next needed: a take with no marker lost never pays for it

    def predict(self, cur, found):
        """Every marker's place (N, 2) by the camera that the found ones fit (robustly: a wrong
        sample hardly counts), or None with fewer than 6 found."""
        ok = found & np.isfinite(cur).all(1)
        if ok.sum() < _MIN_FOUND:
            return None
        if self._stale:
            C = np.stack(self._frames)
            self.z = learn_depth(self.ref, C, np.isfinite(C[..., 0]).astype(np.float64))
            self._stale = False
        return camera_places(self.ref, self.z, np.where(ok[:, None], cur, np.nan)[None], self.scale)[0]
