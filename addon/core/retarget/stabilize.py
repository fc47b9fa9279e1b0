"""Neutral pose and head stabilization of 3D marker takes: pure numpy (+ scipy, imported lazily).

A face capture mixes two motions: the head moving as a rigid body and the face
deforming on it. The LBS bake wants only the second (dF = marker(t) -
marker(neutral) in head coordinates), the head motion goes onto the face object
(or a parent) as a transform, so the head still turns like the actor's.

Recipe (what the Blender side runs; frame indices are indices into positions)::

    neutral0 = neutral_pose(p, neutral)                  # a frame or an averaged (start, end) range
    stable = choose_stable_markers(p, neutral0, names)   # or the user's pick
    stab = stabilize(p, neutral0, stable, names=names)
    neutral = neutral_pose(stab.positions, neutral)      # refined: averaged in head coordinates
    dF = stab.positions - neutral                        # lbs.marker_offsets(stab.positions, neutral)
    dF_mesh = retarget.retarget_offsets(dF, sim.s, sim.R, ...)   # into mesh space (retarget.py)
    H = head_motion(stab, to_mesh=sim)                   # (F, 4, 4) in the face object's space

With a range, the first neutral_pose averages raw positions, so the head should
hold still over it (the refined second pass averages stabilized positions).

Conventions: a transform (R, t) maps x -> R @ x + t. ``stabilize`` finds per
frame the (R, t) that puts that frame's stable markers back onto their neutral
positions; ``head_motion`` is its inverse (neutral head -> head at frame f).
A similarity to the mesh is x_mesh = s * R @ x_capture + t (align.py's
``Similarity``; a 4x4 matrix works too).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from ..capture.processing import runs
from ..errors import FaceLBSError
from ..transforms import weighted_umeyama

__all__ = [
    "Stabilization",
    "neutral_pose",
    "rigid_fit",
    "choose_stable_markers",
    "stabilize",
    "head_motion",
    "similarity_matrix",
    "STABLE_HINTS",
    "NON_RIGID_NAMES",
]

# Name hints: markers on the skull (tie-break bonus) and markers that never belong in the stable set.
STABLE_HINTS = re.compile(r"forehead|head|temple|nose.?(bridge|head|root|top)|ear", re.IGNORECASE)
NON_RIGID_NAMES = re.compile(r"jaw|mouth|lip|chin|cheek", re.IGNORECASE)

# rigid_fit refuses point sets thinner than this (second over largest spread): numerically on a line.
_FIT_SPREAD = 1e-6
# stabilize counts a frame as good only if its visible stable markers are at least this far off a line;
# a thinner set pins the rotation about that line only through noise.
_STAB_SPREAD = 0.05
# choose_stable_markers wants a set clearly off a line (three forehead markers on an arc are not).
_CHOOSE_SPREAD = 0.2
# Distance variations (relative to the face size) below this are ties: finer than any capture's noise.
_VARIATION_FLOOR = 1e-5
# A hinted name counts as if its variation were this much lower.
_HINT_FACTOR = 0.75
# After min_count, a marker joins while its variation with the set is at most this times the set's own,
_GROW_FACTOR = 2.0
# or at most this (relative to the face size: 0.4 mm on a 20 cm face) anyway.
_GROW_FLOOR = 0.002
# Markers seen in less than this share of the take are left out of the stable set when enough others exist.
_MIN_VISIBLE = 0.5
# A stable marker whose distances to the others vary this many times the set's median (and more than
# the floor, relative to the face size) is named in the warnings.
_OUTLIER_FACTOR = 2.0
_OUTLIER_FLOOR = 0.002
# Frame-block size for the pairwise-distance statistics (frames * markers^2 values per block).
_BLOCK_VALUES = 2_000_000
# choose_stable_markers looks at this many frames of a longer take, evenly spread.
_MAX_FRAMES = 3000
_SHOWN = 5


# ---------------------------------------------------------------- helpers


def _positions(positions, dims=None) -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 3 or (dims is not None and p.shape[2] != dims):
        want = f"(frames, markers, {dims})" if dims else "(frames, markers, axes)"
        raise FaceLBSError(f"marker positions must be {want}, got shape {p.shape}")
    return p


def _take_and_neutral(positions, neutral_positions, names):
    """(positions (F, M, 3), neutral (M, 3) float64, names) checked against each other."""
    p = _positions(positions, 3)
    m = p.shape[1]
    ref = np.asarray(neutral_positions, dtype=np.float64)
    if ref.shape != (m, 3):
        raise FaceLBSError(f"neutral positions have shape {ref.shape}, expected {(m, 3)}")
    return p, ref, _names(names, m)


def _label(j, names) -> str:
    return str(names[j]) if names is not None else f"#{j}"


def _names(names, m):
    if names is None:
        return None
    names = list(names)
    if len(names) != m:
        raise FaceLBSError(f"{len(names)} marker names for {m} markers")
    return names


def _span_text(frames, first_frame=0) -> str:
    """'frames 3-7, 12, 40-41' from sorted indices."""
    idx = np.asarray(frames, dtype=np.int64)
    if not len(idx):
        return ""
    breaks = np.flatnonzero(np.diff(idx) != 1)
    starts = np.concatenate(([idx[0]], idx[breaks + 1]))
    ends = np.concatenate((idx[breaks], [idx[-1]]))
    parts = [
        f"{a + first_frame}" if a == b else f"{a + first_frame}-{b + first_frame}"
        for a, b in zip(starts.tolist(), ends.tolist())
    ]
    more = f", and {len(parts) - _SHOWN} more" if len(parts) > _SHOWN else ""
    return ("frame " if len(idx) == 1 else "frames ") + ", ".join(parts[:_SHOWN]) + more


def _face_size(neutral: np.ndarray) -> float:
    """Diagonal of the bounding box of the neutral markers that were seen."""
    ok = np.isfinite(neutral).all(axis=1)
    if ok.sum() < 2:
        return 0.0
    q = neutral[ok]
    return float(np.linalg.norm(q.max(axis=0) - q.min(axis=0)))


def _spread(points: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """sqrt(second / largest eigenvalue) of the weighted covariance: 0 on a line, 1 for a round blob.

    points (..., K, 3), weights (..., K) summing to 1 (zero rows hold finite values).
    """
    c = np.einsum("...k,...ka->...a", weights, points)
    a = points - c[..., None, :]
    cov = np.einsum("...k,...ka,...kb->...ab", weights, a, a)
    lam = np.linalg.eigvalsh(cov)
    top = lam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.sqrt(np.clip(lam[..., 1], 0.0, None) / top)
    return np.where(top > 0, r, 0.0)


def _fit_batch(src, dst, w, with_scale, min_spread):
    """Weighted Umeyama fits dst ~ s R src + t for many point sets at once.

    src, dst (F, K, 3) (dst may be (K, 3)); w (F, K) >= 0, zero where a point is not to be used
    (its coordinates may be NaN). Returns R (F, 3, 3) proper rotations, t (F, 3), s (F,) and
    ok (F,): at least 3 points with weight and both sets off a line by ``min_spread``.
    Sets that are not ok get the identity.
    """
    w = np.asarray(w, dtype=np.float64)
    use = w > 0
    src = np.where(use[..., None], src, 0.0)
    dst = np.where(use[..., None], np.broadcast_to(dst, src.shape), 0.0)
    total = w.sum(axis=-1)
    ok = (use.sum(axis=-1) >= 3) & (total > 0)
    wn = w / np.where(total > 0, total, 1.0)[..., None]
    ok &= (_spread(src, wn) >= min_spread) & (_spread(dst, wn) >= min_spread)
    rot, ca, cb, tr, var, _ = weighted_umeyama(src, dst, wn)
    if with_scale:
        s = np.where(var > 0, tr / np.where(var > 0, var, 1.0), 1.0)
    else:
        s = np.ones(len(w))
    t = cb - s[:, None] * np.einsum("fab,fb->fa", rot, ca)
    rot[~ok] = np.eye(3)
    t[~ok] = 0.0
    s[~ok] = 1.0
    return rot, t, s, ok


def similarity_matrix(similarity) -> np.ndarray:
    """4x4 matrix of x -> s R x + t from a Similarity-like object (attributes s, R, t) or a 4x4 array."""
    if hasattr(similarity, "R") and hasattr(similarity, "t"):
        s = float(getattr(similarity, "s", 1.0))
        m = np.eye(4)
        m[:3, :3] = s * np.asarray(similarity.R, dtype=np.float64)
        m[:3, 3] = np.asarray(similarity.t, dtype=np.float64)
        return m
    m = np.asarray(similarity, dtype=np.float64)
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise FaceLBSError(f"a similarity must have s, R, t or be a finite 4x4 matrix, got shape {m.shape}")
    return m


# ---------------------------------------------------------------- neutral pose


def _whole(v) -> int:
    if isinstance(v, (bool, str, bytes)) or float(v) != int(v):
        raise ValueError(v)
    return int(v)


def _frame_range(neutral):
    if np.ndim(neutral) == 0:
        start = end = _whole(neutral)
    else:
        start, end = (_whole(v) for v in neutral)
    return start, end


def neutral_pose(positions, neutral, names=None, first_frame=0) -> np.ndarray:
    """The neutral marker positions (markers, axes).

    neutral: a frame index, or an inclusive (start, end) index range whose
    samples are averaged per marker over the frames it was seen (nanmean).
    A marker seen at none of those frames raises FaceLBSError naming it and the
    range. names / first_frame only make messages read like the file
    (frame numbers there are first_frame + index).
    """
    p = _positions(positions)
    n_frames, m = p.shape[:2]
    names = _names(names, m)
    try:
        start, end = _frame_range(neutral)
    except (TypeError, ValueError):
        raise FaceLBSError(f"the neutral pose must be a frame or a (start, end) range, not {neutral!r}") from None
    what = f"frame {start + first_frame}" if start == end else f"frames {start + first_frame}-{end + first_frame}"
    if n_frames == 0:
        raise FaceLBSError("the take has no frames to take a neutral pose from")
    if start > end:
        raise FaceLBSError(f"the neutral range {what} is empty: its start is after its end")
    if start < 0 or end >= n_frames:
        raise FaceLBSError(
            f"the neutral {what} is outside the take (frames {first_frame}-{first_frame + n_frames - 1})"
        )
    block = p[start : end + 1]
    seen = np.isfinite(block).all(axis=2)  # a sample with any axis missing is a gap
    never = np.flatnonzero(~seen.any(axis=0))
    if len(never):
        shown = ", ".join(_label(j, names) for j in never[:_SHOWN])
        more = f" and {len(never) - _SHOWN} more" if len(never) > _SHOWN else ""
        s = "s" if len(never) > 1 else ""
        raise FaceLBSError(
            f"marker{s} {shown}{more} {'are' if s else 'is'} missing at every neutral {what}: "
            f"pick a neutral pose where {'they were' if s else 'it was'} seen",
            marker=_label(never[0], names),
        )
    count = seen.sum(axis=0)
    return np.where(seen[..., None], block, 0.0).sum(axis=0) / count[:, None]


# ---------------------------------------------------------------- rigid fit


def rigid_fit(src, dst, weights=None, with_scale=False) -> tuple:
    """(R, t, s) with dst ~ s * R @ src + t in the (weighted) least-squares sense (Kabsch / Umeyama).

    src, dst: (K, 3) corresponding points. weights: (K,) >= 0 or None. Rows with
    a NaN in src or dst are left out. R is a proper rotation (det +1): a
    mirrored dst gets the closest rotation, never a reflection. s is 1 unless
    with_scale. Fewer than 3 usable points, or points on a line, raise FaceLBSError.
    """
    a = np.asarray(src, dtype=np.float64)
    b = np.asarray(dst, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or b.shape != a.shape:
        raise FaceLBSError(f"rigid_fit needs two (points, 3) arrays of the same shape, got {a.shape} and {b.shape}")
    if weights is None:
        w = np.ones(len(a))
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (len(a),) or not np.isfinite(w).all() or (w < 0).any():
            raise FaceLBSError(f"rigid_fit weights must be {len(a)} finite numbers >= 0")
    w = np.where(np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1), w, 0.0)
    n = int((w > 0).sum())
    if n < 3:
        raise FaceLBSError(f"a rigid fit needs at least 3 points seen in both sets, got {n}")
    rot, t, s, ok = _fit_batch(a[None], b[None], w[None], with_scale, _FIT_SPREAD)
    if not ok[0]:
        raise FaceLBSError(f"the {n} points of the rigid fit lie on a line: the rotation about it is undetermined")
    return rot[0], t[0], float(s[0])


# ---------------------------------------------------------------- stable markers


def _distance_variation(p: np.ndarray, neutral: np.ndarray):
    """(M, M) NaN-aware std over frames of each pair's distance (inf for pairs never seen together).

    Long takes are sampled evenly (at most _MAX_FRAMES frames): rigidity shows in any spread of samples.
    """
    n_frames, m = p.shape[:2]
    if n_frames > _MAX_FRAMES:
        p = p[np.linspace(0, n_frames - 1, _MAX_FRAMES).round().astype(np.int64)]
        n_frames = _MAX_FRAMES
    ref = np.linalg.norm(neutral[:, None] - neutral[None], axis=-1)
    ref = np.where(np.isfinite(ref), ref, 0.0)
    s1 = np.zeros((m, m))
    s2 = np.zeros((m, m))
    cnt = np.zeros((m, m))
    step = max(1, _BLOCK_VALUES // max(1, m * m))
    for lo in range(0, n_frames, step):
        q = p[lo : lo + step]
        seen = np.isfinite(q).all(axis=2)
        # Centred per frame, so |a - b|^2 = |a|^2 + |b|^2 - 2 a.b loses nothing to a far-away origin.
        q = np.where(seen[..., None], q, 0.0)
        q = q - (q.sum(axis=1) / np.maximum(seen.sum(axis=1), 1)[:, None])[:, None]
        q = np.where(seen[..., None], q, 0.0)
        sq = (q * q).sum(axis=2)
        d = np.sqrt(np.clip(sq[:, :, None] + sq[:, None] - 2 * q @ np.swapaxes(q, 1, 2), 0.0, None))
        ok = seen[:, :, None] & seen[:, None]
        # Deviation from the neutral distance: no cancellation when summing squares.
        e = np.where(ok, d - ref, 0.0)
        s1 += e.sum(axis=0)
        s2 += (e * e).sum(axis=0)
        cnt += ok.sum(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        mean = s1 / cnt
        var = np.clip(s2 / cnt - mean * mean, 0.0, None)
    return np.where(cnt > 0, np.sqrt(var), np.inf)


def choose_stable_markers(positions, neutral_positions, names=None, min_count=4, max_count=8) -> list:
    """Indices (sorted) of the markers that move most like one rigid body over the take.

    Each pair's distance is followed over the take; its variation (std over
    frames, NaN-aware, relative to the face size) is 0 for two points on the
    skull. Starting from the most rigid pair, the set grows greedily by the
    marker with the lowest mean variation against the set, up to ``max_count``,
    and past ``min_count`` only while that marker is about as rigid as the set.
    Names matching STABLE_HINTS (forehead, head, temple, nose bridge, ear) win
    near ties; names matching NON_RIGID_NAMES (jaw, mouth, lip, chin, cheek)
    are never chosen. Markers missing at the neutral pose are not candidates;
    markers seen in less than half the take only if needed. The set is kept
    well off a line. Fewer than 3 candidates raise FaceLBSError.
    """
    p, ref, names = _take_and_neutral(positions, neutral_positions, names)
    n_frames, m = p.shape[:2]
    min_count, max_count = int(min_count), int(max_count)
    if min_count < 3 or max_count < min_count:
        raise FaceLBSError(
            f"stable marker counts must satisfy 3 <= min_count <= max_count, got {min_count} and {max_count}"
        )
    size = _face_size(ref)
    if not size > 0:
        raise FaceLBSError("the neutral pose has fewer than 2 distinct markers: no face to stabilize")

    cand = np.isfinite(ref).all(axis=1)
    if names is not None:
        cand &= np.array([not NON_RIGID_NAMES.search(str(n)) for n in names])
        hinted = np.array([bool(STABLE_HINTS.search(str(n))) for n in names])
    else:
        hinted = np.zeros(m, dtype=bool)
    seen = np.isfinite(p).all(axis=2).mean(axis=0) if n_frames else np.ones(m)
    if (cand & (seen >= _MIN_VISIBLE)).sum() >= 3:
        cand &= seen >= _MIN_VISIBLE
    if cand.sum() < 3:
        excl = " that are not on the jaw, mouth, lips, chin or cheeks" if names is not None else ""
        raise FaceLBSError(
            f"stabilizing needs at least 3 markers{excl} seen at the neutral pose; there are {int(cand.sum())}"
        )

    var = _distance_variation(p, ref)
    var = np.maximum(var / size, _VARIATION_FLOOR)
    bonus = np.where(hinted, _HINT_FACTOR, 1.0)
    idx = np.flatnonzero(cand)
    sub = var[np.ix_(idx, idx)]
    np.fill_diagonal(sub, np.inf)
    pair = sub * bonus[idx][:, None] * bonus[idx][None]
    i, j = np.unravel_index(int(np.argmin(pair)), pair.shape)
    chosen = [int(idx[i]), int(idx[j])]
    ok_ref = np.where(np.isfinite(ref), ref, 0.0)
    while len(chosen) < max_count:
        rest = np.array([k for k in idx if k not in chosen], dtype=np.int64)
        if not len(rest):
            break
        mean_var = var[np.ix_(rest, chosen)].mean(axis=1)
        # Each candidate must keep the set well off a line (this is what picks the third marker).
        sets = ok_ref[np.concatenate([np.repeat(np.array(chosen)[None], len(rest), 0), rest[:, None]], 1)]
        spread = _spread(sets, np.full(sets.shape[:2], 1.0 / sets.shape[1]))
        fine = spread >= _CHOOSE_SPREAD
        if not fine.any():
            if len(chosen) < 3:
                raise FaceLBSError(
                    "the markers that could hold the face still all lie on a line: pick the stable markers by hand"
                )
            break
        score = np.where(fine & np.isfinite(mean_var), mean_var * bonus[rest], np.inf)
        best = int(np.argmin(score))
        if not np.isfinite(score[best]):
            break
        if len(chosen) >= min_count:
            own = var[np.ix_(chosen, chosen)][np.triu_indices(len(chosen), 1)].mean()
            if mean_var[best] > max(_GROW_FACTOR * own, _GROW_FLOOR):
                break
        chosen.append(int(rest[best]))
    if len(chosen) < 3:
        raise FaceLBSError("could not find 3 markers off a line to hold the face still: pick them by hand")
    return sorted(chosen)


# ---------------------------------------------------------------- stabilization


@dataclass
class Stabilization:
    """Result of ``stabilize``: the take in neutral head coordinates and the head motion taken out.

    rotations (F, 3, 3), translations (F, 3): x_stab = R[f] @ x + t[f] puts frame f's stable
    markers back onto their neutral positions. positions (F, M, 3): every marker so moved
    (NaN stays NaN). residual (F,): RMS distance of frame f's visible stable markers from their
    neutral positions after the transform (NaN where none was seen). marker_residual (M,): each
    stable marker's RMS residual over the fitted frames (NaN for markers outside the stable set).
    n_visible (F,): stable markers seen per frame. flagged (F,): frames without a fit of their own
    (too few stable markers, or only ones on a line); interpolated (F,): the flagged frames in short
    gaps between good frames, whose transform is interpolated; the other flagged frames hold the
    nearest earlier good transform (the first good one at the start of the take).
    stable: marker indices used. neutral (M, 3): the neutral positions given. warnings: notes for the user.
    """

    rotations: np.ndarray
    translations: np.ndarray
    positions: np.ndarray
    residual: np.ndarray
    marker_residual: np.ndarray
    n_visible: np.ndarray
    flagged: np.ndarray
    interpolated: np.ndarray
    stable: list
    neutral: np.ndarray
    warnings: list = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def held(self) -> np.ndarray:
        """(F,) frames whose transform is held from a good frame (flagged, not interpolated)."""
        return self.flagged & ~self.interpolated

    def matrices(self) -> np.ndarray:
        """(F, 4, 4) the stabilizing transforms (x_stab = M @ [x, 1])."""
        m = np.zeros((self.n_frames, 4, 4))
        m[:, :3, :3] = self.rotations
        m[:, :3, 3] = self.translations
        m[:, 3, 3] = 1.0
        return m


def _hat(w: np.ndarray) -> np.ndarray:
    z = np.zeros(w.shape[:-1])
    return np.stack(
        [
            np.stack([z, -w[..., 2], w[..., 1]], -1),
            np.stack([w[..., 2], z, -w[..., 0]], -1),
            np.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def _se3_v(w: np.ndarray) -> np.ndarray:
    """The matrix V of the SE(3) exponential for rotation vectors w (..., 3): t = V(w) @ u."""
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    small = th < 1e-4
    th2 = np.where(small, 1.0, th * th)
    a = np.where(small, 0.5 - th * th / 24, (1 - np.cos(th)) / th2)
    b = np.where(small, 1 / 6 - th * th / 120, (th - np.sin(th)) / (th2 * np.where(small, 1.0, th)))
    k = _hat(w)
    return np.eye(3) + a * k + b * (k @ k)


def _fill_bad_frames(rot, t, good, max_gap):
    """Transforms for the frames without a fit: interpolated in short interior gaps, else held.

    The head motion across a gap is interpolated as a screw (constant twist, the SE(3)
    geodesic between the two good poses), so a head turning steadily about any fixed axis,
    e.g. through the neck, while sliding along it, comes out exactly. Returns the mask of
    interpolated frames; rot, t are filled in place.
    """
    n = len(good)
    interp = np.zeros(n, dtype=bool)
    lo, hi, tau = [], [], []
    starts, lengths = runs(~good)
    for s, k in zip(starts.tolist(), lengths.tolist()):
        if s > 0 and s + k < n and k <= max_gap:
            interp[s : s + k] = True
            lo.extend([s - 1] * k)
            hi.extend([s + k] * k)
            tau.extend((np.arange(1, k + 1) / (k + 1)).tolist())
        else:
            src = s - 1 if s > 0 else s + k  # hold the last good transform (the first at the start)
            rot[s : s + k] = rot[src]
            t[s : s + k] = t[src]
    if interp.any():
        from scipy.spatial.transform import Rotation

        lo, hi, tau = np.array(lo), np.array(hi), np.array(tau)[:, None]
        # Head poses H = T^-1 (neutral -> capture); D = H_hi H_lo^-1 = T_hi^-1 T_lo is the motion across the gap.
        r_d = np.swapaxes(rot[hi], 1, 2) @ rot[lo]
        t_d = np.einsum("fba,fb->fa", rot[hi], t[lo] - t[hi])
        w = Rotation.from_matrix(r_d).as_rotvec()
        u = np.linalg.solve(_se3_v(w), t_d[..., None])[..., 0]
        r_s = Rotation.from_rotvec(tau * w).as_matrix()  # exp(tau log D)
        t_s = np.einsum("fab,fb->fa", _se3_v(tau * w), tau * u)
        # T = (exp(tau log D) H_lo)^-1 = T_lo exp(tau log D)^-1
        f = np.flatnonzero(interp)
        rot[f] = rot[lo] @ np.swapaxes(r_s, 1, 2)
        t[f] = t[lo] - np.einsum("fab,fcb,fc->fa", rot[lo], r_s, t_s)
    return interp


def _checked_stable(stable, ref, names, n_frames, max_gap):
    """The stable marker indices (list) and their neutral positions, after checking them and max_gap."""
    m = len(ref)
    if isinstance(max_gap, bool) or not isinstance(max_gap, (int, np.integer)) or max_gap < 0:
        raise FaceLBSError(
            f"the longest stabilization gap to interpolate must be a whole number of frames >= 0, not {max_gap!r}"
        )
    try:
        stable = [int(k) for k in stable]
    except (TypeError, ValueError):
        raise FaceLBSError(f"stable markers must be marker indices, not {stable!r}") from None
    bad = [k for k in stable if not 0 <= k < m]
    if bad:
        raise FaceLBSError(f"stable marker index {bad[0]} is outside the take's {m} markers")
    if len(set(stable)) != len(stable):
        raise FaceLBSError("a stable marker is listed twice")
    if len(stable) < 3:
        raise FaceLBSError(f"stabilizing needs at least 3 stable markers, got {len(stable)}")
    miss = [k for k in stable if not np.isfinite(ref[k]).all()]
    if miss:
        raise FaceLBSError("a stable marker must be seen at the neutral pose", marker=_label(miss[0], names))
    nref = ref[stable]
    if _spread(nref, np.full(len(stable), 1.0 / len(stable))) < _STAB_SPREAD:
        raise FaceLBSError("the stable markers lie (almost) on a line: add one off that line")
    if n_frames == 0:
        raise FaceLBSError("the take has no frames to stabilize")
    return stable, nref


def _stabilize_notes(flagged, interp, stable, sp, nref, ref, names, first_frame):
    """Warnings of a stabilization: frames without a fit, stable markers sliding on the skull."""
    notes = []
    if flagged.any():
        held = flagged & ~interp
        parts = []
        if interp.any():
            parts.append(f"interpolated in {_span_text(np.flatnonzero(interp), first_frame)}")
        if held.any():
            parts.append(f"held at the nearest earlier good pose in {_span_text(np.flatnonzero(held), first_frame)}")
        notes.append(
            f"{int(flagged.sum())} frames had fewer than 3 stable markers seen (off a line): "
            f"head transform {'; '.join(parts)}"
        )
    if len(stable) >= 4:
        # A stable marker that slides on the skull changes its distance to all the others, a good one
        # only to that one: judged on distances, not on fit residuals (a bad marker drags the fit).
        var = _distance_variation(sp, nref)
        pair = np.isfinite(var) & ~np.eye(len(stable), dtype=bool)
        with np.errstate(invalid="ignore", divide="ignore"):
            own = np.where(pair, var, 0.0).sum(axis=1) / pair.sum(axis=1)
        limit = max(_OUTLIER_FACTOR * float(np.nanmedian(own)), _OUTLIER_FLOOR * _face_size(ref))
        loose = [(k, v) for k, v in zip(stable, own) if np.isfinite(v) and v > limit]
        if loose:
            txt = ", ".join(f"{_label(k, names)} ({v:.3g})" for k, v in loose)
            notes.append(
                f"stable markers moving against the others (std of their distances to the rest): "
                f"{txt}; consider leaving them out of the stable set"
            )
    return notes


def stabilize(positions, neutral_positions, stable, *, max_gap=10, names=None, first_frame=0) -> Stabilization:
    """Take the rigid head motion out of a 3D take (see Stabilization for what comes back).

    positions (F, M, 3) capture; neutral_positions (M, 3) (e.g. from neutral_pose);
    stable: indices of at least 3 markers that move rigidly with the skull (e.g.
    choose_stable_markers), seen at the neutral pose and not on a line there.
    Per frame, the rotation and translation that best put the visible stable markers
    onto their neutral positions (Kabsch) is applied to every marker. Frames with
    fewer than 3 visible stable markers (or only ones close to a line) are flagged:
    gaps of at most ``max_gap`` frames between good frames are interpolated, others
    hold the last good transform. names / first_frame only make warnings read like the file.
    """
    p, ref, names = _take_and_neutral(positions, neutral_positions, names)
    n_frames, m = p.shape[:2]
    stable, nref = _checked_stable(stable, ref, names, n_frames, max_gap)

    sp = p[:, stable]
    vis = np.isfinite(sp).all(axis=2)
    rot, t, _, good = _fit_batch(sp, nref, vis.astype(np.float64), False, _STAB_SPREAD)
    if not good.any():
        raise FaceLBSError(
            "no frame of the take has 3 stable markers seen off a line: "
            "pick other stable markers or fill their gaps first"
        )
    interp = _fill_bad_frames(rot, t, good, int(max_gap))
    flagged = ~good

    out = np.einsum("fab,fmb->fma", rot, p) + t[:, None]
    d2 = np.sum((out[:, stable] - nref[None]) ** 2, axis=2)  # NaN where not seen
    n_vis = vis.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        residual = np.sqrt(np.where(vis, d2, 0.0).sum(axis=1) / n_vis)
        fitted = vis & good[:, None]
        per = np.sqrt(np.where(fitted, d2, 0.0).sum(axis=0) / fitted.sum(axis=0))
    residual[n_vis == 0] = np.nan
    marker_residual = np.full(m, np.nan)
    marker_residual[stable] = per

    notes = _stabilize_notes(flagged, interp, stable, sp, nref, ref, names, first_frame)
    return Stabilization(
        rotations=rot,
        translations=t,
        positions=out,
        residual=residual,
        marker_residual=marker_residual,
        n_visible=n_vis,
        flagged=flagged,
        interpolated=interp,
        stable=list(stable),
        neutral=ref.copy(),
        warnings=notes,
    )


def head_motion(stab: Stabilization, to_mesh=None) -> np.ndarray:
    """(F, 4, 4) the head motion stabilization removed: neutral head -> head at frame f.

    It is the inverse of each stabilizing transform: x_capture = H[f] @ [x_stab, 1].
    to_mesh: the capture -> mesh similarity (Similarity with s, R, t, or a 4x4 matrix);
    then the motion is expressed in mesh space, S @ H @ S^-1 (scale cancels out of the
    rotation). With W the face object's rest matrix_world, key ``W @ H[f]`` as its
    matrix_world; or, keeping the face's own transform, ``W @ H[f] @ W^-1`` onto a parent
    that rests at the identity. Either way the face turns like the actor's head.
    """
    r_inv = np.swapaxes(stab.rotations, 1, 2)
    h = np.zeros((stab.n_frames, 4, 4))
    h[:, :3, :3] = r_inv
    h[:, :3, 3] = -np.einsum("fab,fb->fa", r_inv, stab.translations)
    h[:, 3, 3] = 1.0
    if to_mesh is None:
        return h
    s = similarity_matrix(to_mesh)
    return s[None] @ h @ np.linalg.inv(s)[None]
