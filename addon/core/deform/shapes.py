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

By default the curvature is chosen from the take itself, by generalised cross-validation (GCV) of the
problem without bounds: in the same diagonal basis its score for a curvature is a sum over the
transformed data, so 25 candidates cost less than one ADMM round each. A clean take gets almost none
(fast expressions stay sharp); a noisy one as much as its noise asks for.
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
# Small: the curvature takes the noise out; first differences also flatten and delay (0.1: skin error +5-10 %).
SMOOTHING = 0.01
# None: the curvature penalty chosen by GCV. A fixed one either leaves marker noise in slow expressions or
# flattens fast ones (ICT-FaceKit, 0.1 % noise: GCV picks about 180 for 12-30-frame expressions, 18 for 6-14).
CURVATURE = None
CURVATURE_FIXED = 30.0  # a fixed choice's starting value (in the operator, with the automatic one off)
CURVATURE_GRID = np.concatenate([[0.0], np.geomspace(1e-2, 1e4, 25)])
SPARSITY = 0.0005
# With the curvature chosen by GCV, the sparsity is scaled by it over this (at most 1): clean takes get next
# to no curvature (under 1) and so next to no shrinking, noisy ones (ICT-FaceKit, 0.1 % noise: 18-180) all.
NOISY_CURVATURE = 10.0
# The ADMM penalty, in units of the mean eigenvalue of B^T B: with a strong curvature (a noisy take) a
# larger one converges in half the rounds (ICT-FaceKit, 10,000 frames: 250-300 rounds against 500).
# Residual balancing and Nesterov restarts were tried: no fewer rounds over clean, noisy and real takes.
_RHO, _RHO_COUPLED, _COUPLED = 0.1, 0.25, 10.0
_ROUNDS = 1000
_RELAX = 1.6
_TOL = 1e-4  # stop when the weights change by less than this (max over frames and keys) in a round
_COARSEN, _COARSEST = 4, 256  # the coarser levels' frame step; no level shorter than this
_CHECK = 4  # rounds between convergence checks (a check costs a fifth of a round)
_WORKERS = 2  # threads for the DCTs


@dataclass
class ShapeSolve:
    """weights (F, K) in [0, 1] (0 for keys left out); used (K,) bool; left_out: name -> why;
    alike: pairs of key names the markers cannot tell apart; fit (F, M, 3) sum_k w_k B_k at the
    feature points; residual (F, M, 3) dF - fit; error (F,) RMS of the residual over the markers;
    rounds: ADMM rounds run, on all levels; curvature: the one used (chosen by GCV unless given)."""

    names: list
    weights: np.ndarray
    used: np.ndarray
    left_out: dict
    alike: list
    fit: np.ndarray
    residual: np.ndarray
    error: np.ndarray
    rounds: int
    curvature: float = 0.0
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
    curvature: None chooses it by GCV (``ShapeSolve.curvature`` says which).
    """
    dF = np.asarray(dF, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    if dF.ndim != 3 or B.ndim != 3 or dF.shape[1:] != B.shape[1:] or dF.shape[2] != 3:
        raise FaceLBSError(f"the solve needs dF (F, M, 3) and keys (K, M, 3), got {dF.shape} and {B.shape}")
    if len(names) != len(B):
        raise FaceLBSError(f"{len(names)} key names for {len(B)} keys")
    if not (smoothing >= 0 and sparsity >= 0 and (curvature is None or curvature >= 0)):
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
    rounds, chosen = 0, curvature or 0.0
    if used.any() and F:
        A = B[used].reshape(used.sum(), -1).T
        basis = _Basis(_padded(d), A)
        chosen = basis.gcv_curvature(smoothing) if curvature is None else float(curvature)
        if curvature is None:  # the sparsity follows the take's noise too: a clean take is fitted, not shrunk
            sparsity = sparsity * min(1.0, chosen / NOISY_CURVATURE)
        sol, _dual, rounds = _levels(basis, d, A, smoothing, chosen, sparsity)
        W[:, used] = sol[:F]
    fit = (W @ B.reshape(K, -1)).reshape(dF.shape)  # a matrix product: einsum took a sixth of the solve
    res = np.nan_to_num(dF) - fit
    err = np.sqrt((res**2).sum(axis=2).mean(axis=1)) if F else np.zeros(0)
    return ShapeSolve(list(names), W, used, left, pairs, fit, res, err, rounds, chosen, notes)


def _padded(d):
    """d with its last frame held up to a length the DCT is fast at (a prime length is 4-5x slower)."""
    return np.concatenate([d, np.repeat(d[-1:], fft.next_fast_len(len(d), real=True) - len(d), axis=0)])


def _levels(basis, d, A, smoothing, curvature, sparsity):
    """(W, Y, rounds) of _admm on d (F, n), warm-started from the same problem on the means of each
    _COARSEN frames (recursively, down to _COARSEST frames): the weights and the dual there,
    interpolated. A smooth take's solution is mostly found at a fraction of the cost (10,000 clean
    frames: 120 full rounds become 24, after 72 at a quarter of the size and fewer below). The penalties
    keep their meaning per unit of time: over h frames first differences are h times larger, second
    differences h^2 times, and the data term counts 1/h as many frames (so s / h^2, c / h^4)."""
    F, warm, coarse_rounds = len(d), None, 0
    if F >= 2 * _COARSEST:
        h = _COARSEN
        n = F // h
        dc = d[: n * h].reshape(n, h, -1).mean(axis=1)  # block means: the noise averages out, not aliased
        Zc, Uc, coarse_rounds = _levels(_Basis(_padded(dc), A), dc, A, smoothing / h**2, curvature / h**4, sparsity)
        # Block i is centred on frame h i + (h - 1) / 2; frames beyond the first or last centre are held.
        t = np.clip((np.arange(len(basis.b)) - (h - 1) / 2) / h, 0, n - 1)
        i0 = np.minimum(t.astype(np.int64), n - 2)
        f = (t - i0)[:, None].astype(np.float32)
        warm = tuple(X[i0] * (1 - f) + X[i0 + 1] * f for X in (Zc[:n].astype(np.float32), Uc[:n]))
    Z, U, rounds = _admm(basis, smoothing, curvature, sparsity, warm)
    return Z, U, rounds + coarse_rounds


class _Basis:
    """The problem in the basis that makes its linear step diagonal: d (F, n) data, A (n, K) keys.
    lam (K,) eigenvalues of A^T A, Q its eigenvectors, mu (F,) the first-difference Laplacian's
    eigenvalues in DCT-II order, b (F, K) the DCT of A^T d in the eigenbasis, scale: mean of lam."""

    def __init__(self, d, A):
        self.lam, self.Q = np.linalg.eigh(A.T @ A)
        self.scale = max(float(self.lam.mean()), 1e-30)
        self.mu = _dct_eigen(len(d))[:, None]
        self.b = fft.dct((d @ A) @ self.Q, type=2, axis=0, norm="ortho")

    def penalty(self, smoothing, curvature):
        """(F, 1) the temporal penalty's eigenvalues."""
        return self.scale * (smoothing * self.mu + curvature * self.mu**2)

    def gcv_curvature(self, smoothing, grid=CURVATURE_GRID) -> float:
        """The curvature of ``grid`` with the least GCV score of the unbounded problem inside the keys' span:
        there the data are y = b / sqrt(lam) (white noise stays white), each component is shrunk by
        lam / (lam + p), and the score is N |y - fit|^2 / (N - trace)^2 with N = frames x keys. What the keys
        cannot reach at all (the actor's face is not the rig's) is left out: counted as noise, it would
        ask for a smoother solve the more the rig differs from the face."""
        lam = np.maximum(self.lam, 1e-12 * self.scale)[None, :]
        y2, n, best = self.b**2 / lam, self.b.size, (np.inf, 0.0)
        for c in grid:
            p = self.penalty(smoothing, c)
            rss = float((y2 * (p / (lam + p)) ** 2).sum())
            dof = n - float((lam / (lam + p)).sum())
            if dof > 0 and (score := n * rss / dof**2) < best[0]:
                best = (score, float(c))
        return best[1]


def _admm(basis, smoothing, curvature, sparsity, warm=None):
    """(W, Y, rounds): min 1/2 |W A^T - d|^2 + s/2 |D W|^2 + c/2 |D2 W|^2 + l sum W, 0 <= W <= 1; Y is the
    dual (it warm-starts a finer level); warm: (Z, Y) to start from."""
    lam, scale = basis.lam, basis.scale
    F, K = basis.b.shape
    l1, rho = sparsity * scale, (_RHO_COUPLED if curvature >= _COUPLED else _RHO) * scale
    # (AtA + rho) W_t + (s L + c L^2) W = rhs: diagonal in (DCT over time) x (eigenvectors of AtA).
    denom = (lam[None, :] + rho) + basis.penalty(smoothing, curvature)
    # float32 from here: half the memory traffic of each round, far below the weights' precision.
    Q32, denom, rho, l1 = basis.Q.astype(np.float32), denom.astype(np.float32), np.float32(rho), np.float32(l1)
    dAtd = basis.b.astype(np.float32)
    # Warm start: the problem without the bounds and the sparsity (one linear step), clipped.
    # (a key the markers cannot see has a 0 there: a whiff of ridge keeps it at 0)
    Z = np.clip(fft.idct(dAtd / (denom - 0.99 * rho), type=2, axis=0, norm="ortho") @ Q32.T, 0.0, 1.0)
    U = np.zeros((F, K), np.float32)
    if warm is not None:  # a coarser level's answer: its dual unscaled, so this level's rho may differ
        Z, U = warm[0], warm[1] / rho
    # The linear step as rhs + gain * (...): multiplications, and buffers reused, in the loop.
    rhs, gain = dAtd / denom, rho / denom
    shift, rounds = l1 / rho, 0
    T = np.empty_like(U)
    while rounds < _ROUNDS:
        rounds += 1
        np.subtract(Z, U, out=T)
        Y = fft.dct(T, type=2, axis=0, norm="ortho", workers=_WORKERS) @ Q32
        Y *= gain
        Y += rhs
        W = fft.idct(Y, type=2, axis=0, norm="ortho", workers=_WORKERS) @ Q32.T
        W *= _RELAX  # over-relaxation: fewer rounds for the same answer
        W += np.multiply(Z, 1.0 - _RELAX, out=T)
        Z_old = Z
        Z = np.add(W, U, out=np.empty_like(U))
        Z -= shift
        np.clip(Z, 0.0, 1.0, out=Z)
        U += W
        U -= Z
        if rounds % _CHECK == 0 and np.abs(Z - Z_old).max() < _TOL and np.abs(W - Z).max() < 10 * _TOL:
            break
    return Z.astype(np.float64), U * rho, rounds
