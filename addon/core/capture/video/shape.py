"""The shape of a blob from its weights: an ellipse fit by second moments (a dot seen at a grazing
angle is an ellipse, a dot smeared by motion a streak) and the higher moments along its long axis that
tell a dot or a straight smear (even, symmetric) from skin texture, an eye's corner or two dots that
touch (peaked, lopsided or with a dip in the middle). numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class BlobShape:
    """Per blob (K,): mass, centre (x, y in patch pixels), the ellipse's semi-axes (major, minor: for
    an evenly filled ellipse exactly its half-lengths), fill (mass over contrast times the ellipse's
    area: 1 for an even dot, about 0.5 for a Gaussian bump), skew and kurtosis of the weights along the
    major axis (0 and 2 for a disc, 1.8 for a long even streak), and the dip: 1 - the weight across the
    centre over the most across any 1-px slice along the major axis (0 for a dot, an ellipse or a
    straight streak; about 0.4 and more for two dots side by side, 0.13 for two overlapping by half)."""

    m0: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    major: np.ndarray
    minor: np.ndarray
    fill: np.ndarray
    skew: np.ndarray
    kurtosis: np.ndarray
    dip: np.ndarray

    @property
    def roundness(self):
        return np.where(self.major > 0, self.minor / np.where(self.major > 0, self.major, 1.0), 0.0)


def dot_weights(f, own, bgm, nb):
    """Each patch pixel's weight: its colour difference from the patch's background, projected on the
    blob's own (signed). f: (K, S*S, 3) float32 pixels; own, bgm: the blob's and the background's
    masks; nb: (K, 1) background pixel counts. Returns (weights (K, S*S), the blob's contrast (its
    strongest weight), its colour there (BGR), the unit colour difference from the background (K, 3):
    the same for a dot and for its blur with the skin, and under any shading)."""
    K, n = f.shape[:2]
    bg = (bgm.reshape(K, 1, n).astype(np.float32) @ f)[:, 0] / np.maximum(nb, 1)
    no = np.maximum(own.reshape(K, -1).sum(-1), 1)
    core = (own.reshape(K, 1, n).astype(np.float32) @ f)[:, 0] / no[:, None] - bg
    norm = np.sqrt((core * core).sum(-1))
    u = core / np.maximum(norm, 1e-6)[:, None]
    wfull = (f @ u[:, :, None])[:, :, 0] - (bg * u).sum(-1)[:, None]  # (K, S*S)
    in_own = np.where(own.reshape(K, -1), wfull, -np.inf)
    peak = in_own.argmax(-1)
    contrast = np.maximum(in_own[np.arange(K), peak], 0.0)
    colour = f[np.arange(K), peak].astype(np.float64)  # the blob's strongest pixel (BGR)
    return wfull, contrast, colour, u.astype(np.float64)


def blob_shape(w, contrast, profile_below=1.0) -> BlobShape:
    """The moments of each patch of a (K, S, S) weight stack; skew, kurtosis and dip (weights below 0
    count as 0: noise) only for blobs less round than profile_below (else 0, 2, 0)."""
    K, S = w.shape[:2]
    m0 = w.sum(axis=(1, 2), dtype=np.float64)
    safe = np.where(m0 > 0, m0, 1.0)
    wx = w.sum(axis=1, dtype=np.float64)  # per column
    wy = w.sum(axis=2, dtype=np.float64)  # per row
    ar = np.arange(S, dtype=np.float64)
    mx = wx @ ar / safe
    my = wy @ ar / safe
    dx = ar[None, :] - mx[:, None]
    dy = ar[None, :] - my[:, None]
    mxx = (wx * dx * dx).sum(1) / safe
    myy = (wy * dy * dy).sum(1) / safe
    mxy = np.einsum("kij,ki,kj->k", w, dy.astype(np.float32), dx.astype(np.float32)) / safe
    half_tr = 0.5 * (mxx + myy)
    disc = np.sqrt(np.maximum((0.5 * (mxx - myy)) ** 2 + mxy * mxy, 0.0))
    l1, l2 = half_tr + disc, np.maximum(half_tr - disc, 0.0)
    major, minor = 2.0 * np.sqrt(np.maximum(l1, 0.0)), 2.0 * np.sqrt(l2)
    fill = m0 / np.maximum(contrast * math.pi * major * minor, 1e-9)
    skew, kurt, dip = np.zeros(K), np.full(K, 2.0), np.zeros(K)
    # Along the major axis only where it matters (a round blob is a dot, or not, by its size).
    sel = np.flatnonzero((minor < profile_below * major) & (m0 > 0))
    if sel.size:
        skew[sel], kurt[sel], dip[sel] = _along_major(w[sel], mxx[sel], myy[sel], mxy[sel], dx[sel], dy[sel])
    return BlobShape(m0, mx, my, major, minor, fill, skew, kurt, dip)


def _along_major(w, mxx, myy, mxy, dx, dy):
    """(skew, kurtosis, dip) of the weights along each patch's major axis (see BlobShape)."""
    K, S = w.shape[:2]
    # Coordinates along the major axis (its direction from the covariance) for the higher moments.
    theta = 0.5 * np.arctan2(2.0 * mxy, mxx - myy)
    c, s = np.cos(theta), np.sin(theta)
    t = c[:, None, None] * dx[:, None, :] + s[:, None, None] * dy[:, :, None]  # (K, S, S)
    t2 = t * t
    wt = np.maximum(w, 0.0).astype(np.float64)
    mp = np.maximum(wt.sum(axis=(1, 2)), 1e-12)
    var = np.maximum((wt * t2).sum(axis=(1, 2)) / mp, 1e-12)
    skew = (wt * t2 * t).sum(axis=(1, 2)) / mp / var**1.5
    kurt = (wt * t2 * t2).sum(axis=(1, 2)) / mp / var**2
    # The profile along the major axis, each pixel's weight shared linearly by its two nearest
    # 1-px bins (rounding to one bin would alias with the pixel grid at most angles).
    nb = 2 * S + 3
    tf = np.clip(t + nb // 2, 0, nb - 2)
    lo = np.floor(tf)
    frac = tf - lo
    base = lo.astype(np.int64) + (np.arange(K) * nb)[:, None, None]
    prof = np.bincount(base.ravel(), weights=(wt * (1 - frac)).ravel(), minlength=K * nb)
    prof += np.bincount((base + 1).ravel(), weights=(wt * frac).ravel(), minlength=K * nb)
    prof = prof.reshape(K, nb)
    prof[:, 1:-1] = 0.5 * prof[:, 1:-1] + 0.25 * (prof[:, :-2] + prof[:, 2:])  # less of the pixel grid's ripple
    dip = 1.0 - prof[:, nb // 2] / np.maximum(prof.max(1), 1e-12)
    return skew, kurt, dip


def plane_fit(w, mask, S):
    """(K, S*S): the plane a + b x + c y fit by least squares to each row of w (K, S*S) over its mask
    pixels (a patch of S x S), evaluated at every pixel."""
    yy, xx = np.divmod(np.arange(S * S, dtype=np.float32), S)
    X = np.stack([np.ones_like(xx), xx - S / 2, yy - S / 2], axis=1)  # (n, 3)
    m = mask.astype(np.float32)
    # Matrix products (BLAS), not einsum: this runs for every blob of every frame.
    A = (m @ (X[:, :, None] * X[:, None, :]).reshape(-1, 9)).reshape(-1, 3, 3).astype(np.float64)
    rhs = ((m * w) @ X).astype(np.float64)
    coef = np.linalg.solve(A + 1e-6 * np.eye(3), rhs[..., None])[..., 0]
    return (coef.astype(np.float32) @ X.T).astype(np.float64)
