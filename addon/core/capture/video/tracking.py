"""Markers followed through a take: identities come from the neutral frame's dots, then each frame
(forwards, then backwards) every marker's position is predicted (constant velocity) and detections
are assigned by an optimal (Hungarian) assignment within a gate of half its nearest-neighbour
distance, so two markers never trade identity. An unmatched marker is a gap (NaN); a lost one is
looked for where its neighbours' rigid motion puts it, so it gets its identity back.
"""

from __future__ import annotations

import numpy as np

BIG = 1e18


def _assign(pred, det, gate):
    """Detection index per predicted point (-1: none within its gate), by optimal assignment.

    A dummy 'no detection' per point, at the cost of its gate squared, means no point takes a
    detection farther than its gate, and the total squared distance is the least possible.
    """
    from scipy.optimize import linear_sum_assignment

    A, K = len(pred), len(det)
    out = np.full(A, -1, dtype=np.int64)
    if A == 0 or K == 0:
        return out
    d2 = ((pred[:, None, :] - det[None, :, :]) ** 2).sum(-1)
    g2 = gate * gate
    far = ~(d2 <= g2[:, None])
    cost = np.full((A, K + A), BIG)
    cost[:, :K] = np.where(far, BIG, d2)
    cost[np.arange(A), K + np.arange(A)] = g2
    r, c = linear_sum_assignment(cost)
    real = c < K
    real[real] &= ~far[r[real], c[real]]
    out[r[real]] = c[real]
    return out


def _global_shift(pred, det, gate, lost):
    """A translation of all predictions that brings more of them within their gate of a detection
    than the predictions themselves, or None.

    For a jump of the whole face (the first frames of a fast move, a camera bump): matched to the
    nearest dots, a near-regular layout then trades identities with its neighbours as a block, and
    only the markers at its edge find nothing. Each detection minus the prediction of such a
    marker is a candidate shift.
    """
    cand = (det[None, :, :] - pred[lost][:, None, :]).reshape(-1, 2)
    g2 = (gate * gate)[None, :]
    best, best_n = None, 0
    for i in range(0, len(cand), 64):
        c = cand[i : i + 64]
        moved = pred[None, :, :] + c[:, None, :]  # (C, A, 2)
        d2 = ((moved[:, :, None, :] - det[None, None, :, :]) ** 2).sum(-1).min(-1)  # (C, A)
        n = (d2 <= g2).sum(1)
        j = int(np.argmax(n))
        if n[j] > best_n:
            best_n, best = int(n[j]), c[j]
    return best, best_n


def _neighbour_prediction(last, seen_pos, cur, nbrs):
    """Where each marker's neighbours' rigid motion puts it.

    last (N, 2): each marker's last known position; seen_pos (N, k, 2): its neighbours'
    positions on the frame it was last seen; cur (N, 2): every marker's position now (NaN: not
    matched). A similarity per marker from its neighbours then to now (translation if only one
    neighbour is usable). NaN where none is.
    """
    from ...transforms import fit_similarity_2d_batch

    dst = cur[nbrs]  # (N, k, 2)
    w = (np.isfinite(seen_pos).all(-1) & np.isfinite(dst).all(-1)).astype(np.float64)
    src0 = np.where(w[..., None] > 0, seen_pos, 0.0)
    dst0 = np.where(w[..., None] > 0, dst, 0.0)
    n = w.sum(-1)
    out = np.full_like(last, np.nan)
    if not n.any():
        return out
    s, R, t, ok = fit_similarity_2d_batch(src0, dst0, w)
    sim = s[:, None] * np.einsum("nab,nb->na", R, last) + t
    # A scale far from 1 between consecutive frames is a bad fit (two neighbours close together).
    good = (n >= 2) & ok & (s > 0.5) & (s < 2.0)
    out[good] = sim[good]
    one = (n >= 1) & ~good
    if one.any():
        shift = ((dst0 - src0) * w[..., None]).sum(1) / np.maximum(n, 1)[:, None]
        out[one] = last[one] + shift[one]
    return out


def track_detections(frames, neutral=0, *, gate=None, gate_fraction=0.5, reacquire_fraction=1.0, neighbours=6):
    """Follow the markers of frame ``neutral`` through a take of per-frame detections.

    frames: a list of (K_t, 2) arrays of dot centres (any pixel convention). Returns (F, N, 2)
    with N = len(frames[neutral]), column j the marker found at frames[neutral][j]; NaN where a
    marker was not found. gate: the farthest a marker may be from its prediction (pixels; default
    ``gate_fraction`` of its distance to its nearest neighbour on the neutral frame);
    reacquire_fraction: the same for a marker lost and found again by its neighbours' motion.
    """
    F = len(frames)
    ref = np.asarray(frames[neutral], dtype=np.float64).reshape(-1, 2)
    N = len(ref)
    pos = np.full((F, N, 2), np.nan)
    if N == 0:
        return pos
    pos[neutral] = ref
    if N > 1:
        d = np.sqrt(((ref[:, None] - ref[None]) ** 2).sum(-1))
        np.fill_diagonal(d, np.inf)
        nn = d.min(1)
        k = min(neighbours, N - 1)
        nbrs = np.argsort(d, axis=1, kind="stable")[:, :k]
    else:
        nn = np.full(1, np.inf)
        nbrs = np.zeros((1, 0), dtype=np.int64)
    if gate is not None:
        g = np.full(N, float(gate))
        g2 = np.full(N, 2.0 * float(gate))
    else:
        spread = float(np.ptp(ref, axis=0).max()) if N > 1 else 100.0
        nn = np.where(np.isfinite(nn), nn, max(spread, 20.0))
        g = np.maximum(gate_fraction * nn, 1.5)
        g2 = np.maximum(reacquire_fraction * nn, g)
    for order in (range(neutral + 1, F), range(neutral - 1, -1, -1)):
        _track_run(frames, pos, order, neutral, g, g2, nbrs)
    return pos


def _track_run(frames, pos, order, neutral, g, g2, nbrs):
    N = pos.shape[1]
    last = pos[neutral].copy()
    seen_at = np.full(N, neutral, dtype=np.int64)
    vel = np.zeros((N, 2))
    prev = neutral
    idx = np.arange(N)
    for t in order:
        det = np.asarray(frames[t], dtype=np.float64).reshape(-1, 2)
        K = len(det)
        match = np.full(N, -1, dtype=np.int64)
        active = seen_at == prev
        if K:
            a = np.flatnonzero(active)
            if a.size:
                pred = last[a] + vel[a]
                m = _assign(pred, det, g[a])
                if a.size >= 3 and (m < 0).any():
                    shift, n = _global_shift(pred, det, g[a], m < 0)
                    if n > (m >= 0).sum():
                        m2 = _assign(pred + shift, det, g[a])
                        if (m2 >= 0).sum() > (m >= 0).sum():
                            m = m2
                match[a] = m
            cur = np.where((match >= 0)[:, None], det[np.maximum(match, 0)], np.nan)
            # Every marker found, each well inside its gate: nothing to check (most frames).
            sure = bool(
                active.all() and (match >= 0).all() and (np.linalg.norm(cur - (last + vel), axis=1) < 0.25 * g).all()
            )
            if sure:
                npred = cur
            elif nbrs.shape[1]:
                seen_pos = pos[seen_at[:, None], nbrs]  # (N, k, 2)
                npred = _neighbour_prediction(last, seen_pos, cur, nbrs)
                # Rigid-motion check: a match far from where the neighbours put the marker is
                # another dot (the marker's own is hidden and something else showed up).
                off = np.linalg.norm(cur - npred, axis=1)
                bad = (match >= 0) & np.isfinite(off) & (off > g2)
                match[bad] = -1
            else:
                npred = np.full((N, 2), np.nan)
            lost = np.flatnonzero(match < 0)
            if lost.size and not sure:
                free = np.setdiff1d(np.arange(K), match[match >= 0], assume_unique=False)
                if free.size:
                    p2 = np.where(np.isfinite(npred[lost]), npred[lost], last[lost])
                    m2 = _assign(p2, det[free], g2[lost])
                    hit = m2 >= 0
                    match[lost[hit]] = free[m2[hit]]
        found = np.flatnonzero(match >= 0)
        if found.size:
            new = det[match[found]]
            steady = seen_at[found] == prev
            v = np.zeros((found.size, 2))
            v[steady] = new[steady] - last[found[steady]]
            if (~steady).any() and steady.any():
                # Found again: move on with the face's mean motion, not from a standstill.
                v[~steady] = v[steady].mean(0)
            vel[found] = v
            last[found] = new
            seen_at[found] = t
            pos[t, found] = new
        gone = np.setdiff1d(idx, found)
        vel[gone] = 0.0
        prev = t
