"""Marker identity from the layout of the face: where the dots seen now put a marker (a robust
similarity of its neighbours), where the whole face went (a registration of every marker onto the
frame's dots, for a jump or the end of motion blur), and how sure a sample is (its distance to the
prediction against the dots' spacing, another marker's prediction close by, the detection's own score).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...transforms import fit_similarity_2d_batch

BIG = 1e18
# Cauchy scale of the robust fits, a fraction of the dots' spacing: the non-rigid motion of a face
# between neighbours stays well below it, a neighbour on the wrong dot is a spacing off.
ROBUST_FRACTION = 0.15
# Most translations to try when registering the face onto a frame's dots (markers x detections).
MAX_CANDIDATES = 4096
# A dot found again must be this much nearer its own marker's place than any other's.
AMBIGUITY_RATIO = 0.5


@dataclass
class Layout:
    """The neutral frame's arrangement: positions (N, 2), each marker's nearest-neighbour distance
    (N,) and its k nearest markers (N, k)."""

    ref: np.ndarray
    spacing: np.ndarray
    nbrs: np.ndarray

    @classmethod
    def of(cls, ref, neighbours=6) -> Layout:
        ref = np.asarray(ref, dtype=np.float64).reshape(-1, 2)
        N = len(ref)
        if N < 2:
            return cls(ref, np.full(N, np.inf), np.zeros((N, 0), dtype=np.int64))
        d = np.sqrt(((ref[:, None] - ref[None]) ** 2).sum(-1))
        np.fill_diagonal(d, np.inf)
        k = min(neighbours, N - 1)
        return cls(ref, d.min(1), np.argsort(d, axis=1, kind="stable")[:, :k])


def nearest_other(places, x, j):
    """The distance from x (2,) to the nearest of places (N, 2) other than marker j's (NaN rows skipped)."""
    d = np.linalg.norm(places - x, axis=1)
    d[j] = np.inf
    return np.nanmin(d)


def assign(pred, det, gate):
    """Detection index per predicted point (-1: none within its gate), by optimal assignment.

    A dummy 'no detection' per point, at the cost of its gate squared, means no point takes a
    detection farther than its gate, and the total squared distance is the least possible; one
    detection feeds one point at most.
    """
    from scipy.optimize import linear_sum_assignment

    A, K = len(pred), len(det)
    out = np.full(A, -1, dtype=np.int64)
    ok = np.isfinite(pred).all(1)
    if A == 0 or K == 0 or not ok.any():
        return out
    d2 = ((pred[:, None, :] - det[None, :, :]) ** 2).sum(-1)
    g2 = gate * gate
    far = ~(d2 <= g2[:, None])
    cost = np.full((A, K + A), BIG)
    cost[:, :K] = np.where(far, BIG, d2)
    cost[np.arange(A), K + np.arange(A)] = np.where(np.isfinite(g2), g2, BIG / 2)
    r, c = linear_sum_assignment(cost)
    real = c < K
    real[real] &= ~far[r[real], c[real]]
    out[r[real]] = c[real]
    return out


def _robust_similarity(src, dst, w0, scale, iters=3):
    """Similarities (batched over the leading axis) src -> dst, iteratively reweighted (Cauchy) so
    that a point far off the others' motion hardly counts. Returns s, R, t, ok, weights."""
    w = w0
    for it in range(iters + 1):
        s, R, t, ok = fit_similarity_2d_batch(src, dst, w)
        if it == iters:
            break
        fit = s[..., None, None] * np.einsum("...ab,...kb->...ka", R, src) + t[..., None, :]
        r = np.sqrt(((fit - dst) ** 2).sum(-1))
        w = w0 / (1.0 + (r / scale[..., None]) ** 2)
    return s, R, t, ok, w


def _affine_batch(src, dst, w, at):
    """Weighted affine per leading index src (N, k, 2) -> dst, applied to at (N, 2); ok where at
    least 4 points spread in both directions hold it (N,)."""
    mu, nu, M, ok = _affine_fit(src, dst, w)
    return np.einsum("na,nab->nb", at - mu, M) + nu, ok


def _affine_fit(src, dst, w):
    """The weighted affines of _affine_batch: (mu (N, 2), nu (N, 2), M (N, 2, 2), ok (N,)); y = (x - mu) M + nu."""
    ws = np.maximum(w.sum(-1), 1e-12)
    mu = (w[..., None] * src).sum(1) / ws[:, None]
    nu = (w[..., None] * dst).sum(1) / ws[:, None]
    x, y = src - mu[:, None], dst - nu[:, None]
    C = np.einsum("nk,nka,nkb->nab", w, x, x)
    D = np.einsum("nk,nka,nkb->nab", w, x, y)
    tr = np.einsum("naa->n", C)
    det = np.linalg.det(C)
    # Points along a line (or too few) hold no affine: the smaller spread a fifth of the larger at least.
    ok = ((w > 0).sum(-1) >= 4) & (det > 0.14 * tr * tr / 4)
    C[~ok] = np.eye(2)
    return mu, nu, np.linalg.solve(C, D), ok


def face_motion(src, cur, seen, spacing):
    """One robust similarity of the whole face from src (N, 2) to cur (N, 2) over the markers seen
    (N,) bool; (s, R, t) or None for fewer than 3 markers or a degenerate fit."""
    m = seen & np.isfinite(src).all(1) & np.isfinite(cur).all(1)
    if m.sum() < 3:
        return None
    scale = np.array(ROBUST_FRACTION * float(np.median(spacing[m])))
    s, R, t, ok, _w = _robust_similarity(src[m], cur[m], np.ones(int(m.sum())), scale)
    if not ok or not 0.5 < s < 2.0:
        return None
    return float(s), R, t


def face_affine(src, cur, seen, spacing, at):
    """Where one robust affine of the whole face from src (N, 2) to cur (N, 2), fit over the markers
    seen (N,) bool, puts the points at (M, 2); None for fewer than 6 markers or a degenerate fit. An
    affine holds a head turned far from src's frame (its foreshortening) where a similarity does not."""
    m = seen & np.isfinite(src).all(1) & np.isfinite(cur).all(1)
    if m.sum() < 6:
        return None
    P, Q = src[m][None], cur[m][None]
    scale = ROBUST_FRACTION * float(np.median(spacing[m]))
    w = np.ones((1, len(P[0])))
    for _ in range(4):
        mu, nu, M, ok = _affine_fit(P, Q, w)
        if not ok[0]:
            return None
        fit = (P[0] - mu[0]) @ M[0] + nu[0]
        w = 1.0 / (1.0 + ((np.linalg.norm(fit - Q[0], axis=1) / scale) ** 2))[None]
    mu, nu, M, _ok = _affine_fit(P, Q, w)
    return (np.asarray(at, dtype=np.float64).reshape(-1, 2) - mu[0]) @ M[0] + nu[0]


def apply_motion(motion, pts):
    s, R, t = motion
    return s * pts @ R.T + t


def local_predictions(src, src_nb, cur, weight, layout, motion=None):
    """Where the motion of its neighbours puts each marker now.

    src (N, 2): each marker's position on the frame it was last seen (its anchor); src_nb (N, k, 2):
    its neighbours' positions on that frame; cur (N, 2): the positions found now (NaN: not found);
    weight (N, k): how much each neighbour counts (0: not found now, or not known then). Per marker
    a robust similarity of its neighbours (itself left out) from then to now, applied to its src;
    with one neighbour, that neighbour's shift; with none, ``motion`` (a face_motion, applied to
    src) or NaN. Anchoring on the frame last seen, not the previous frame's prediction, keeps a
    long gap from drifting. Returns predictions (N, 2).
    """
    N = len(src)
    out = np.full((N, 2), np.nan)
    nbrs = layout.nbrs
    if nbrs.shape[1]:
        d_n = cur[nbrs]
        w0 = np.where(np.isfinite(src_nb).all(-1) & np.isfinite(d_n).all(-1), weight, 0.0)
        src0 = np.where(w0[..., None] > 0, src_nb, 0.0)
        dst0 = np.where(w0[..., None] > 0, d_n, 0.0)
        n = (w0 > 0).sum(-1)
        if n.any():
            scale = ROBUST_FRACTION * np.where(np.isfinite(layout.spacing), layout.spacing, 100.0)
            s, R, t, ok, w = _robust_similarity(src0, dst0, w0, scale)
            sim = s[:, None] * np.einsum("nab,nb->na", R, np.nan_to_num(src)) + t
            # Two neighbours close together (or one wrong and weighted away) make a wild scale.
            good = (n >= 2) & ok & (s > 0.5) & (s < 2.0) & (w.sum(-1) > 0.3)
            out[good] = sim[good]
            # Four neighbours or more around it: an affine, for the foreshortening of a turning head.
            aff, aok = _affine_batch(src0, dst0, w, np.nan_to_num(src))
            aok &= good & (
                np.linalg.norm(aff - sim, axis=1) < 0.5 * np.where(np.isfinite(layout.spacing), layout.spacing, 1e9)
            )
            out[aok] = aff[aok]
            one = (n >= 1) & ~good
            if one.any():
                shift = ((dst0 - src0) * w0[..., None]).sum(1) / np.maximum(w0.sum(1), 1e-12)[:, None]
                out[one] = src[one] + shift[one]
    if motion is not None:
        rest = ~np.isfinite(out).all(1) & np.isfinite(src).all(1)
        out[rest] = apply_motion(motion, src[rest])
    return out


def match_score(pred, det, gate, tree=None):
    """How well predictions (..., N, 2) sit on the detections: per prediction 1 - (d / gate)^2 for
    its nearest detection within its gate, summed over N. Returns (...,) scores."""
    from scipy.spatial import cKDTree

    tree = tree if tree is not None else cKDTree(det)
    shape = pred.shape[:-1]
    d, _i = tree.query(pred.reshape(-1, 2), distance_upper_bound=float(np.max(gate)))
    d = d.reshape(shape)
    return np.clip(1.0 - (d / gate) ** 2, 0.0, 1.0).sum(-1)


def register(pred, det, gate, spacing):
    """The motion (s, R, t) that best puts the predicted markers onto the detections, or None.

    For a jump of the whole face (a camera bump) or the first sharp frame after motion blur, where
    the predictions are far off and nearest dots would shift the layout one dot over: every
    detection minus every prediction is a candidate translation, the best few are refined to a
    robust similarity on the dots they bring within the gate, and the best score wins.
    Returns (motion, score) with score as match_score.
    """
    from scipy.spatial import cKDTree

    ok = np.isfinite(pred).all(1)
    P, g = pred[ok], gate[ok]
    if len(P) < 3 or len(det) < 3:
        return None, 0.0
    tree = cKDTree(det)
    cand = (det[None, :, :] - P[:, None, :]).reshape(-1, 2)
    if len(cand) > MAX_CANDIDATES:
        cand = cand[:: int(np.ceil(len(cand) / MAX_CANDIDATES))]
    score = np.concatenate([match_score(P[None] + c[:, None], det, g, tree) for c in np.array_split(cand, 8)])
    best, best_score = None, 0.0
    for j in np.argsort(-score, kind="stable")[:4]:
        moved = P + cand[j]
        m = assign(moved, det, g)
        hit = m >= 0
        if hit.sum() < 3:
            continue
        motion = face_motion(P[hit], det[m[hit]], np.ones(int(hit.sum()), bool), spacing[ok][hit])
        if motion is None:
            continue
        sc = float(match_score(apply_motion(motion, P), det, g, tree))
        if sc > best_score:
            best, best_score = motion, sc
    return best, best_score


def confidence(cur, own, others, tol, det_score=None):
    """How sure each found sample (N, 2) is of being its marker's dot, 0..1 (NaN rows: 0).

    own (N, 2): the marker's prediction; others (N, 2): every marker's prediction, for the
    nearest OTHER prediction to the sample (a detection nearly as close to another marker's
    prediction is ambiguous); tol (N,): the farthest a sample may be from its prediction;
    det_score (N,): the detection's own score (roundness, sharpness), if known.
    """
    found = np.isfinite(cur).all(1)
    c = np.zeros(len(cur))
    if not found.any():
        return c
    x = cur[found]
    r = np.linalg.norm(x - own[found], axis=1)
    r = np.where(np.isfinite(r), r, tol[found])
    fit = np.clip(1.0 - (r / tol[found]) ** 2, 0.0, 1.0)
    d = np.linalg.norm(x[:, None] - others[None], axis=-1)
    d[np.arange(len(x)), np.flatnonzero(found)] = np.inf
    d = np.where(np.isfinite(d), d, np.inf).min(1)
    amb = np.clip(1.0 - (r / np.maximum(d, 1e-9)) ** 2, 0.0, 1.0)
    c[found] = fit * amb
    if det_score is not None:
        c[found] *= np.clip(np.nan_to_num(det_score[found], nan=1.0), 0.0, 1.0)
    return c
