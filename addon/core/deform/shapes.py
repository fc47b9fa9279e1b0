"""Onto the character's own expressions: the marker motion at the feature points as weights of existing
shape keys, and what the shapes leave over (the residual) for the paper's LBS to carry.

Each key k moves feature point p by B_k(p) (its delta there). For every frame the weights w(t) in
[0, 1]^K minimise

    1/2 |sum_k w_k(t) B_k - dF(t)|^2 + smoothing/2 |w(t) - w(t-1)|^2
        + curvature/2 |w(t+1) - 2 w(t) + w(t-1)|^2 + sparsity sum_k w_k(t)

(smoothing, curvature and sparsity in units of the keys' mean squared motion at the feature points, so they do
not depend on the face's size or the number of markers), solved for all frames at once by ADMM. Its
linear step is diagonal in a DCT over time and the eigenvectors of B^T B, so a round costs a few
whole-array products, not a loop over frames or keys.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import fft

from ..errors import FaceLBSError

# A key that moves no feature point by more than this fraction of the face size cannot be seen.
MIN_MOTION = 0.005
# Two keys whose motions at the feature points are this alike (cosine) cannot be told apart.
ALIKE = 0.995
SMOOTHING = 0.1
# A penalty on the weights' second differences, off by default: it takes marker noise out of the weights
# (ICT-FaceKit, 0.1 % noise, slow expressions: skin error 1.4-2.7 % at 30 against 3.3-5.6 % at 0), but it
# also flattens expressions shorter than about ten frames (a 6-14-frame take: 6 % against 1.5-3 %).
CURVATURE = 0.0
SPARSITY = 0.0005
_RHO = 0.1  # the ADMM penalty, in units of the mean eigenvalue of B^T B
_ROUNDS = 1000
_RELAX = 1.6
_TOL = 1e-4  # stop when the weights change by less than this (max over frames and keys) in a round


@dataclass
class ShapeSolve:
    """weights (F, K) in [0, 1] (0 for keys left out); used (K,) bool; left_out: name -> why;
    alike: pairs of key names the markers cannot tell apart; fit (F, M, 3) sum_k w_k B_k at the
    feature points; residual (F, M, 3) dF - fit; error (F,) RMS of the residual over the markers;
    rounds: ADMM rounds run."""

    names: list
    weights: np.ndarray
    used: np.ndarray
    left_out: dict
    alike: list
    fit: np.ndarray
    residual: np.ndarray
    error: np.ndarray
    rounds: int
    notes: list = field(default_factory=list)


def eligible(B, names, size, min_motion=MIN_MOTION, alike=ALIKE):
    """(used (K,) bool, left_out {name: why}, alike [(a, b)]) for keys B (K, M, 3) at the feature points."""
    K = len(B)
    reach = np.linalg.norm(B, axis=2).max(axis=1) if K else np.zeros(0)
    used = reach > min_motion * size
    left = {
        names[k]: f"moves no marker more than {100 * min_motion:g} % of the face size ({100 * reach[k] / size:.2g} %)"
        for k in np.flatnonzero(~used)
    }
    flat = B.reshape(K, -1)[used]
    unit = flat / np.linalg.norm(flat, axis=1, keepdims=True)
    cos = unit @ unit.T
    idx = np.flatnonzero(used)
    pairs = [(names[idx[a]], names[idx[b]]) for a, b in zip(*np.nonzero(np.triu(cos, 1) > alike))]
    return used, left, pairs


def _dct_eigen(F):
    """Eigenvalues of the first-difference Laplacian (free ends) on F frames, in DCT-II order."""
    return 2.0 - 2.0 * np.cos(np.pi * np.arange(F) / F)


def solve_shapes(
    dF, B, names, size, *, smoothing=SMOOTHING, sparsity=SPARSITY, curvature=CURVATURE, keys=None
) -> ShapeSolve:
    """Shape-key weights for marker motion dF (F, M, 3) (NaN: no data, held at rest) from keys B (K, M, 3).

    size: the face's size (for the eligibility rule and the report). keys: the names to use (None: all
    eligible ones); a named key the markers cannot see is used anyway and named in ``notes``.
    """
    dF = np.asarray(dF, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    if dF.ndim != 3 or B.ndim != 3 or dF.shape[1:] != B.shape[1:] or dF.shape[2] != 3:
        raise FaceLBSError(f"the solve needs dF (F, M, 3) and keys (K, M, 3), got {dF.shape} and {B.shape}")
    if len(names) != len(B):
        raise FaceLBSError(f"{len(names)} key names for {len(B)} keys")
    if not (smoothing >= 0 and sparsity >= 0 and curvature >= 0):
        raise FaceLBSError("smoothing, curvature and sparsity must be numbers >= 0")
    F, K = len(dF), len(B)
    used, left, pairs = eligible(B, list(names), size)
    notes = []
    if keys is not None:
        unknown = [k for k in keys if k not in names]
        if unknown:
            raise FaceLBSError(f"no shape key {unknown[0]!r} (keys: {', '.join(names)})")
        chosen = np.isin(np.asarray(names), list(keys))
        notes += [f"{n}: {left[n]}, used as asked" for n in keys if n in left]
        left = {n: "not asked for" for n in names if n not in keys}
        used = chosen
    W = np.zeros((F, K))
    d = np.nan_to_num(dF).reshape(F, -1)
    if used.any() and F:
        W[:, used], rounds = _admm(d, B[used].reshape(used.sum(), -1).T, smoothing, curvature, sparsity)
    else:
        rounds = 0
    fit = np.einsum("fk,kmc->fmc", W, B)
    res = np.nan_to_num(dF) - fit
    err = np.sqrt((res**2).sum(axis=2).mean(axis=1)) if F else np.zeros(0)
    return ShapeSolve(list(names), W, used, left, pairs, fit, res, err, rounds, notes)


def _admm(d, A, smoothing, curvature, sparsity):
    """(W, rounds): min 1/2 |W A^T - d|^2 + s/2 |D W|^2 + c/2 |D2 W|^2 + l sum W, 0 <= W <= 1; d (F, n), A (n, K)."""
    F, K = d.shape[0], A.shape[1]
    AtA = A.T @ A
    lam, Q = np.linalg.eigh(AtA)
    scale = max(float(lam.mean()), 1e-30)
    s, c, l1, rho = smoothing * scale, curvature * scale, sparsity * scale, _RHO * scale
    # (AtA + rho) W_t + (s L + c L^2) W = rhs: diagonal in (DCT over time) x (eigenvectors of AtA).
    mu = _dct_eigen(F)[:, None]
    denom = (lam[None, :] + rho) + s * mu + c * mu**2
    Atd = (d @ A) @ Q  # in the eigenbasis
    # float32 from here: half the memory traffic of each round, far below the weights' precision.
    Q32, denom, rho, l1 = Q.astype(np.float32), denom.astype(np.float32), np.float32(rho), np.float32(l1)
    dAtd = fft.dct(Atd.astype(np.float32), type=2, axis=0, norm="ortho")
    # Warm start: the problem without the bounds and the sparsity (one linear step), clipped.
    # (a key the markers cannot see has a 0 there: a whiff of ridge keeps it at 0)
    Z = np.clip(fft.idct(dAtd / (denom - 0.99 * rho), type=2, axis=0, norm="ortho") @ Q32.T, 0.0, 1.0)
    U = np.zeros((F, K), np.float32)
    rounds = 0
    while rounds < _ROUNDS:
        rounds += 1
        Y = (dAtd + rho * (fft.dct(Z - U, type=2, axis=0, norm="ortho") @ Q32)) / denom
        W = fft.idct(Y, type=2, axis=0, norm="ortho") @ Q32.T
        W = _RELAX * W + (1.0 - _RELAX) * Z  # over-relaxation: fewer rounds for the same answer
        Z_old = Z
        Z = np.clip(W + U - l1 / rho, 0.0, 1.0)
        U += W - Z
        if np.abs(Z - Z_old).max() < _TOL and np.abs(W - Z).max() < 10 * _TOL:
            break
    return Z.astype(np.float64), rounds
