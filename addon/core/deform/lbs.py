"""Linear blend skinning of translations (paper eq. 3/12) and its shape-key form."""

from __future__ import annotations

import numpy as np

from ..errors import FaceLBSError


def marker_offsets(positions, neutral) -> np.ndarray:
    """dF(t) = marker(t) - marker(neutral) (paper eq. 5-7).

    positions: (frames, markers, d). neutral: a frame index into positions, or
    an (markers, d) array of neutral positions. Gaps (NaN) stay NaN; callers
    decide how to hold them.
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 3:
        raise FaceLBSError(f"marker positions must be (frames, markers, axes), got shape {p.shape}")
    if np.isscalar(neutral) or np.ndim(neutral) == 0:
        k = int(neutral)
        if not 0 <= k < p.shape[0]:
            raise FaceLBSError(f"neutral frame {k} is outside the take (0..{p.shape[0] - 1})")
        ref = p[k]
    else:
        ref = np.asarray(neutral, dtype=np.float64)
        if ref.shape != p.shape[1:]:
            raise FaceLBSError(f"neutral positions have shape {ref.shape}, expected {p.shape[1:]}")
    return p - ref[None]


def _axis_weights(weights: np.ndarray) -> np.ndarray:
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 3 or w.shape[2] not in (1, 3):
        raise FaceLBSError(f"weights must be (vertices, markers, 1|3), got shape {w.shape}")
    return np.broadcast_to(w, w.shape[:2] + (3,))


def offsets(weights, dF) -> np.ndarray:
    """sum_j w_j(v) * dF_j, axis by axis. dF (m, 3) -> (n, 3); (f, m, 3) -> (f, n, 3)."""
    w = _axis_weights(weights)
    d = np.asarray(dF, dtype=np.float64)
    if d.ndim == 2:
        return np.einsum("nma,ma->na", w, d)
    return np.einsum("nma,fma->fna", w, d)


def deform(verts, weights, dF) -> np.ndarray:
    """v' = v + sum_j w_j(v) * dF_j (paper eq. 3/12)."""
    return np.asarray(verts, dtype=np.float64) + offsets(weights, dF)


def axis_key_scales(dF) -> np.ndarray:
    """s_ja = max_t |dF_ja(t)| per marker and axis (1 where the marker never moves).

    A shape key for (j, a) holds w_ja * s_ja along axis a; its value curve is
    dF_ja(t) / s_ja, which then lies in [-1, 1]: exact for any take length.
    """
    d = np.asarray(dF, dtype=np.float64)
    s = np.nanmax(np.abs(d), axis=0) if d.shape[0] else np.zeros(d.shape[1:])
    s = np.where(np.isfinite(s) & (s > 0), s, 1.0)
    return s
