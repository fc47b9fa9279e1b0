"""The solver steps of auto_align: batched similarity ICP over many candidate poses at once.

Every function works on C candidates side by side: scales s (C,), rotations R (C, 3, 3),
translations t (C, 3) of the markers p (M, 3). FitProblem holds the markers, the mesh and
the scale bounds; its refine() runs Levenberg-Marquardt on the marker-to-surface distances
(or point-to-point ICP on a point cloud). Misfits are measured in the markers' own units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..deform.meshgeom import MeshIndex
from ..transforms import weighted_umeyama

__all__ = ["CONVERGED", "OUTLIER", "FitProblem", "plane_step", "rodrigues", "transform", "trim_weights", "umeyama"]

OUTLIER = 0.05  # a marker farther than this x face size off the surface is an outlier
CONVERGED = 1e-8  # largest parameter step (radians, log-scale, face sizes) that counts as converged


def rodrigues(w) -> np.ndarray:
    """(C, 3, 3) rotations by the rotation vectors w (C, 3)."""
    th = np.linalg.norm(w, axis=1)
    k = np.where(th[:, None] > 1e-300, w / np.where(th > 0, th, 1.0)[:, None], 0.0)
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3)[None] + s * K + (1 - c) * (K @ K)


def transform(p, s, R, t) -> np.ndarray:
    return s[:, None, None] * np.einsum("cij,mj->cmi", R, p) + t[:, None, :]


def trim_weights(d, keep) -> np.ndarray:
    """(C, M) weight 1 for each candidate's ``keep`` closest markers, 0 for the rest."""
    w = np.zeros_like(d)
    idx = np.argsort(d, axis=1)[:, :keep]
    np.put_along_axis(w, idx, 1.0, axis=1)
    return w


def umeyama(p, c, w, s_lo, s_hi) -> tuple:
    """Weighted similarity (s, R, t) per candidate taking p (M, 3) onto c (C, M, 3).

    Minimises sum w |s R p + t - c|^2 / s^2, the misfit in the markers' own units
    (Umeyama's rotation; the scale of the inverse fit). Plain Umeyama measures it in
    mesh units, where shrinking the markers always pays when the shapes differ.
    """
    wn = w / w.sum(axis=1, keepdims=True)
    R, mp, mc, tr, _, var = weighted_umeyama(p, c, wn)
    s = np.clip(var / np.maximum(tr, 1e-300), s_lo, s_hi)
    t = mc - s[:, None] * np.einsum("cij,cj->ci", R, mp)
    return s, R, t


def plane_step(p, s, R, t, c, n, w, s_lo, s_hi, lam=1e-3, mu=1e-9) -> tuple:
    """One Gauss-Newton step of point-to-plane (plus lam x point-to-point) ICP with scale, per candidate.

    Residuals are divided by the markers' current spread (scale included in the
    linearisation), so the misfit is measured in the markers' units, as in umeyama.
    """
    q = transform(p, s, R, t)
    wn = w / w.sum(axis=1, keepdims=True)
    g = np.einsum("cm,cmi->ci", wn, q)
    L = np.sqrt(np.einsum("cm,cmi,cmi->c", wn, q - g[:, None], q - g[:, None]))
    L = np.where(L > 0, L, 1.0)
    a = (q - g[:, None]) / L[:, None, None]
    e = (q - c) / L[:, None, None]
    C, M = w.shape
    rn = np.sum(n * e, axis=2)
    # r / e^sigma: d/dsigma of the residual is (its direction . arm) - r.
    Jn = np.concatenate([(np.sum(n * a, axis=2) - rn)[..., None], np.cross(a, n), n], axis=2)  # (C, M, 7)
    Jp = np.zeros((C, M, 3, 7))
    Jp[..., :, 0] = a - e
    Jp[..., 0, 2], Jp[..., 0, 3] = a[..., 2], -a[..., 1]  # d(w x a)/dw = -[a]x
    Jp[..., 1, 1], Jp[..., 1, 3] = -a[..., 2], a[..., 0]
    Jp[..., 2, 1], Jp[..., 2, 2] = a[..., 1], -a[..., 0]
    Jp[..., :, 4:] = np.eye(3)
    H = np.einsum("cm,cmi,cmj->cij", wn, Jn, Jn) + lam * np.einsum("cm,cmki,cmkj->cij", wn, Jp, Jp)
    H += np.asarray(mu, dtype=np.float64).reshape(-1, 1, 1) * np.eye(7)[None]
    gr = np.einsum("cm,cmi,cm->ci", wn, Jn, rn) + lam * np.einsum("cm,cmki,cmk->ci", wn, Jp, e)
    x = -np.linalg.solve(H, gr[..., None])[..., 0]
    sig, om, tau = x[:, 0], x[:, 1:4], x[:, 4:] * L[:, None]
    Rw = rodrigues(om)
    es = np.exp(sig)
    s_new = np.clip(es * s, s_lo, s_hi)
    es = s_new / s
    R_new = Rw @ R
    t_new = es[:, None] * np.einsum("cij,cj->ci", Rw, t - g) + g + tau
    return s_new, R_new, t_new, np.abs(x).max(axis=1)


@dataclass
class FitProblem:
    """The markers to fit, the mesh to fit them onto and the bounds of the scale."""

    p: np.ndarray  # (M, 3) markers with positions, capture units
    index: MeshIndex
    s_lo: float
    s_hi: float
    rp: float  # RMS distance of the markers from their centroid

    def closest(self, s, R, t, exact=False):
        """Per candidate: fitted markers q, closest surface points c, their triangles, distances d."""
        q = transform(self.p, s, R, t)
        c, tri, d = self.index.closest_points(q.reshape(-1, 3), exact=exact)
        return q, c.reshape(q.shape), tri.reshape(q.shape[:2]), d.reshape(q.shape[:2])

    def refine(self, s, R, t, iters):
        """Truncated least squares ICP to convergence, per candidate; returns (s, R, t, iterations).

        With faces: Levenberg-Marquardt on the markers' distances to the surface (linearised along
        each distance's gradient; a step that raises the misfit is undone and damped harder).
        Without faces (a point cloud): point-to-point iterations.
        """
        s, R, t = s.copy(), R.copy(), t.copy()
        n_c = len(s)
        # Per candidate: the last accepted misfit, the damping, the pose to fall back to.
        lm = (np.full(n_c, np.inf), np.full(n_c, 1e-6), (s.copy(), R.copy(), t.copy()))
        active = np.arange(n_c)
        done = 0
        for done in range(1, iters + 1):  # noqa: B007 (the count is returned)
            a = active
            q, c, tri, d = self.closest(s[a], R[a], t[a])
            fs = np.ptp(q, axis=1).max(axis=1)
            thr = OUTLIER * fs[:, None]
            w = (d <= thr).astype(float)
            w[w.sum(axis=1) < 4] = 1.0
            if self.index.n_tris == 0:
                active = self._point_step(a, s, R, t, c, w)
            else:
                active = self._lm_step(a, s, R, t, lm, (q, c, tri, d), fs, thr, w)
            if len(active) == 0:
                break
        return s, R, t, done

    def _point_step(self, a, s, R, t, c, w):
        """One point-to-point (Umeyama) step of candidates a, in place; returns those still moving."""
        s1, R1, t1 = umeyama(self.p, c, w, self.s_lo, self.s_hi)
        step = (
            np.abs(s1 / s[a] - 1)
            + np.abs(R1 - R[a]).max(axis=(1, 2))
            + np.abs(t1 - t[a]).max(axis=1) / (s[a] * self.rp)
        )
        s[a], R[a], t[a] = s1, R1, t1
        return a[step >= CONVERGED]

    def _lm_step(self, a, s, R, t, lm, near, fs, thr, w):
        """One damped point-to-surface step of candidates a, in place; returns those not converged."""
        q, c, tri, d = near
        prev, damp, saved = lm
        n_c = len(s)
        obj = (np.minimum(d, thr) ** 2).mean(axis=1) / (s[a] * self.rp) ** 2
        worse = obj > prev[a] * (1.0 + 1e-12)
        if worse.any():
            # Undo those steps and retry them shorter (from the saved state, next iteration).
            wa = a[worse]
            s[wa], R[wa], t[wa] = saved[0][wa], saved[1][wa], saved[2][wa]
            damp[wa] *= 8.0
        ok = a[~worse]
        stalled = ok[prev[ok] - obj[~worse] <= 1e-9 * obj[~worse]]
        prev[ok] = obj[~worse]
        damp[ok] = np.maximum(damp[ok] * 0.25, 1e-9)
        conv = np.zeros(n_c, dtype=bool)
        conv[stalled] = True
        if len(ok):
            k = ~worse
            # The distance's gradient: towards the closest point, which off an edge or corner of the
            # surface (a marker beyond the mesh border) is not the face normal.
            n = np.where(
                (d[k] > 1e-9 * fs[k, None])[..., None],
                (q[k] - c[k]) / np.maximum(d[k], 1e-300)[..., None],
                self.index.normals[tri[k]],
            )
            saved[0][ok], saved[1][ok], saved[2][ok] = s[ok], R[ok], t[ok]
            s1, R1, t1, step = plane_step(self.p, s[ok], R[ok], t[ok], c[k], n, w[k], self.s_lo, self.s_hi, mu=damp[ok])
            s[ok], R[ok], t[ok] = s1, R1, t1
            conv[ok[step < CONVERGED]] = True
        conv[a[worse & (damp[a] > 1e4)]] = True  # no step lowers the misfit: at the minimum (restored)
        return a[~conv[a]]
