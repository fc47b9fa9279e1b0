"""Similarity and rigid fits shared by the stages: 2D similarities (Sim2D, fitted in closed form) and the
weighted Umeyama core of the 3D ones. Pure numpy; the fits work on whole batches of point sets."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .errors import FaceLBSError

__all__ = [
    "Sim2D",
    "Sim2DSeries",
    "as_points",
    "fit_similarity_2d",
    "fit_similarity_2d_batch",
    "rotation_2d",
    "best_rotation",
    "weighted_umeyama",
]

# A fit needs the source points spread out; below this (relative to their
# squared magnitude) the rotation and scale are round-off.
_DEGENERATE = 1e-12


def rotation_2d(angle) -> np.ndarray:
    """(..., 2, 2) rotation matrices of angles (radians, counter-clockwise in y-up coordinates)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


# eq=False: fields are arrays, and == on them is elementwise.
@dataclass(frozen=True, eq=False)
class Sim2D:
    """x -> s R F x + t, with R a proper rotation and F = diag(1, -1) if ``y_down`` else I.

    ``y_down`` lets a map from y-down pixels be a similarity of y-up ones (the
    flip is a reflection no proper rotation can undo). ``residuals``: per-point
    distance left by the fit that made it (target units, NaN for points not
    used), or None.
    """

    s: float
    R: np.ndarray
    t: np.ndarray
    y_down: bool = False
    residuals: np.ndarray | None = None

    @property
    def angle(self) -> float:
        """Rotation in radians, counter-clockwise in y-up coordinates."""
        return float(np.arctan2(self.R[1, 0], self.R[0, 0]))

    @property
    def matrix(self) -> np.ndarray:
        """The (2, 2) linear part s R F."""
        A = self.s * np.asarray(self.R, dtype=np.float64)
        return A * np.array([1.0, -1.0]) if self.y_down else A

    @property
    def rms(self) -> float:
        if self.residuals is None:
            return float("nan")
        r = np.asarray(self.residuals)
        r = r[np.isfinite(r)]
        return float(np.sqrt(np.mean(r * r))) if r.size else float("nan")

    def apply(self, points) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        return p @ self.matrix.T + self.t

    def apply_vectors(self, vectors) -> np.ndarray:
        """Displacements: the linear part only."""
        return np.asarray(vectors, dtype=np.float64) @ self.matrix.T

    def inverse(self) -> Sim2D:
        Ai = np.linalg.inv(self.matrix)
        # F R^T F is a proper rotation again, so the inverse is a Sim2D with the same flip.
        Ri = self.R.T if not self.y_down else np.diag([1.0, -1.0]) @ self.R.T @ np.diag([1.0, -1.0])
        return Sim2D(1.0 / self.s, Ri, -(Ai @ self.t), self.y_down)

    @staticmethod
    def identity() -> Sim2D:
        return Sim2D(1.0, np.eye(2), np.zeros(2))


@dataclass(frozen=True, eq=False)
class Sim2DSeries:
    """One Sim2D per frame: s (F,), R (F, 2, 2), t (F, 2).

    fitted[f]: frame f had enough stable markers for its own fit; held[f]: it
    did not and reuses the nearest earlier good frame (the first good one
    before any).
    """

    s: np.ndarray
    R: np.ndarray
    t: np.ndarray
    fitted: np.ndarray
    held: np.ndarray

    def __len__(self) -> int:
        return int(len(self.s))

    def __getitem__(self, f) -> Sim2D:
        return Sim2D(float(self.s[f]), self.R[f].copy(), self.t[f].copy())

    @property
    def angle(self) -> np.ndarray:
        return np.arctan2(self.R[:, 1, 0], self.R[:, 0, 0])

    def apply(self, positions) -> np.ndarray:
        """(F, M, 2) -> (F, M, 2), frame f through its own similarity."""
        p = np.asarray(positions, dtype=np.float64)
        return self.s[:, None, None] * np.einsum("fab,fmb->fma", self.R, p) + self.t[:, None, :]


def as_points(a, what, dims=2) -> np.ndarray:
    p = np.asarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != dims:
        raise FaceLBSError(f"{what} must be an (n, {dims}) array, got shape {p.shape}")
    return p


def fit_similarity_2d_batch(src, dst, w) -> tuple:
    """Weighted proper 2D similarity per leading index: src, dst (..., M, 2), w (..., M) >= 0.

    Closed form of Umeyama in 2D: with centred points, a = sum w x.y and
    b = sum w x^y (2D cross), the rotation is atan2(b, a) and the scale
    hypot(a, b) / sum w |x|^2 -- a proper rotation by construction, never a
    reflection. Returns s, angle, t, ok (spread of src large enough).
    """
    wsum = w.sum(-1)
    safe = np.where(wsum > 0, wsum, 1.0)
    mx = (w[..., None] * src).sum(-2) / safe[..., None]
    my = (w[..., None] * dst).sum(-2) / safe[..., None]
    xc = src - mx[..., None, :]
    yc = dst - my[..., None, :]
    a = (w * (xc[..., 0] * yc[..., 0] + xc[..., 1] * yc[..., 1])).sum(-1)
    b = (w * (xc[..., 0] * yc[..., 1] - xc[..., 1] * yc[..., 0])).sum(-1)
    vx = (w * (xc * xc).sum(-1)).sum(-1)
    # Spread relative to the points' own magnitude: coincident points leave only round-off.
    mag = (w * (src * src).sum(-1)).sum(-1)
    ok = (wsum > 0) & (vx > 0) & (vx > _DEGENERATE * mag)
    angle = np.arctan2(b, a)
    s = np.hypot(a, b) / np.where(ok, vx, 1.0)
    R = rotation_2d(angle)
    t = my - s[..., None] * np.einsum("...ab,...b->...a", R, mx)
    return s, R, t, ok


def _valid_weights(src, dst, weights):
    n = len(src)
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != (n,):
        raise FaceLBSError(f"weights must have one value per point ({n}), got {w.shape[0]}")
    if not np.all(np.isfinite(w)) or (w < 0).any():
        raise FaceLBSError("weights must be finite and not negative")
    good = np.isfinite(src).all(1) & np.isfinite(dst).all(1) & (w > 0)
    return np.where(good, w, 0.0), good


def fit_similarity_2d(src, dst, weights=None, *, y_down=False) -> Sim2D:
    """The least-squares similarity (scale, proper rotation, translation) taking src (M, 2) onto dst (M, 2).

    Points with NaN in either array (or weight 0) are left out. Never returns a
    reflection; if src is mirrored relative to dst (y-down pixels), say
    ``y_down=True`` and the flip becomes part of the map. The result's
    ``residuals`` are |sim(src) - dst| per point (NaN for points left out).
    """
    src = as_points(src, "source points")
    dst = as_points(dst, "target points")
    if src.shape != dst.shape:
        raise FaceLBSError(f"source and target points differ in shape: {src.shape} vs {dst.shape}")
    w, good = _valid_weights(src, dst, weights)
    if good.sum() < 2:
        raise FaceLBSError(f"a 2D similarity needs at least 2 points seen in both sets, got {int(good.sum())}")
    flip = np.array([1.0, -1.0]) if y_down else np.ones(2)
    s_ = np.where(good[:, None], src * flip, 0.0)
    d_ = np.where(good[:, None], dst, 0.0)
    s, R, t, ok = fit_similarity_2d_batch(s_, d_, w)
    if not ok:
        raise FaceLBSError("the source points all sit on one spot; a 2D similarity needs them spread out")
    sim = Sim2D(float(s), R, t, bool(y_down))
    res = np.full(len(src), np.nan)
    res[good] = np.linalg.norm(sim.apply(src[good]) - dst[good], axis=1)
    return replace(sim, residuals=res)


def best_rotation(h) -> tuple:
    """(R (..., 3, 3), tr (...,)): the proper rotation maximising trace(R h) for cross-covariances h
    (..., 3, 3) (the Kabsch step), and that trace (the singular values' sum, the last one signed like the
    reflection fix)."""
    u, sig, vt = np.linalg.svd(h)
    # R = V D U^T with D = diag(1, 1, det(V U^T)): the best PROPER rotation, never a reflection.
    d = np.where(np.linalg.det(u @ vt) < 0, -1.0, 1.0)
    dd = np.stack([np.ones_like(d), np.ones_like(d), d], axis=-1)
    rot = np.swapaxes(vt, -1, -2) @ (dd[..., :, None] * np.swapaxes(u, -1, -2))
    return rot, (sig * dd).sum(axis=-1)


def weighted_umeyama(src, dst, wn) -> tuple:
    """The shared core of the weighted Umeyama fits dst ~ s R src + t (stabilize and align).

    src (F, K, 3) or (K, 3), dst (F, K, 3); wn (F, K) weights summing to 1 per set. Returns the best
    PROPER rotation R (F, 3, 3) of the centred src onto the centred dst, the centroids of src and dst
    (F, 3), tr (F,) = the sum of singular values (the last one signed like the rotation's reflection
    fix), and the weighted variances of src and dst (F,). Callers pick their scale from tr and the
    variances and take t = c_dst - s R c_src.
    """
    src = np.broadcast_to(src, dst.shape)
    cs = np.einsum("fk,fka->fa", wn, src)
    cd = np.einsum("fk,fka->fa", wn, dst)
    a = src - cs[:, None]
    b = dst - cd[:, None]
    rot, tr = best_rotation(np.einsum("fk,fka,fkb->fab", wn, a, b))
    var_src = np.einsum("fk,fka,fka->f", wn, a, a)
    var_dst = np.einsum("fk,fka,fka->f", wn, b, b)
    return rot, cs, cd, tr, var_src, var_dst
