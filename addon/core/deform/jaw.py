"""The jaw: which rigid parts of a head ride on it (the lower teeth, gums and tongue), which feature points
measure it (chin and jaw), its rigid motion per frame fitted to them, and that motion as four LBS
channels whose sum is exactly the rigid transform: v' = v + (R - I)(v - c) + (R c + t - c) is linear in
the columns of R - I and in the move, so shape keys carry it with no bone and without bending a tooth.

The skin has a share of the jaw too (skin_share, J in [0, 1]: chin and lower lip, fading over the cheeks
below the mouth corners and down the neck), as a production rig's jaw weights: the skin moves by
J(v) (R v + t - v) plus the markers' offsets less what the jaw already moves their feature points by
(residual_offsets), so an opening jaw carries the chin and the lip's inner side and the markers still
land exactly on their feature points."""

from __future__ import annotations

import re

import numpy as np

from ..transforms import best_rotation
from .parts import JAW, RIGID
from .surface_weights import MarkerField, smoothstep

# Marker names that say the jaw; without them, the feature points in the lowest LOW_SHARE of the feature
# points' height measure it.
_JAW_NAMES = re.compile(r"chin|jaw|mandib", re.IGNORECASE)
LOW_SHARE = 0.2
# Rigid parts below this share of the feature points' height are the mouth's (the eyes sit above it).
MOUTH_SHARE = 0.5
# A gap in height between the mouth's parts at least this share of the face size splits the upper row
# (with the head) from the lower one (with the jaw).
GAP = 0.01
# Without such a gap, a mouth part named so stays with the head (the upper row alone, say).
_UPPER_NAMES = re.compile(r"upper|top|maxill", re.IGNORECASE)
# The four channels' names as the bake keys them: the rotation's columns, then the move of the centre.
# The bake's pull of the jaw's rotation towards none: the chin markers' rigid fit alone turns with the chin's
# soft tissue (on the AnimFace takes 17 degrees at the 95th percentile, about a pivot 3.5 cm behind the chin
# where the hinge is 8-10 cm back) and swings the tongue and gums at 1.4-1.5x the chin's move; at 1 they
# move 0.7x, and the lower teeth 0.55x.
PRIOR = 1.0
CHANNELS = ("Jaw rot X", "Jaw rot Y", "Jaw rot Z", "Jaw move")
# The skin's share of the jaw at a feature point, by its height: 1 at the jaw markers' mean height and
# below, 0 from RAMP of the feature points' height above it (about the nose's base), smooth between; the
# mouth corners and the cheeks below them about half, as in a production rig's jaw weights.
RAMP = 0.35
# The share fades beyond the marker net over a run twice the weights' (full to 0.5 marker spacings from
# the nearest marker, none beyond 2.5): the skin under the jaw line stretches over a longer run.
SHARE_FADE = (0.5, 2.5)


def jaw_markers(names, feature_points, up) -> np.ndarray:
    """Indices of the feature points that measure the jaw: the ones named chin, jaw or mandible, else the
    ones in the lowest fifth of the feature points' height along up (face-local)."""
    named = [i for i, n in enumerate(names) if _JAW_NAMES.search(str(n))]
    if named:
        return np.asarray(named, dtype=np.int64)
    h = np.asarray(feature_points, dtype=np.float64) @ np.asarray(up, dtype=np.float64)
    if not len(h):
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(h <= h.min() + LOW_SHARE * np.ptp(h))


def split_jaw(parts, verts, feature_points, up) -> list:
    """The parts with the rigid ones of the lower row of the mouth made JAW: of the rigid parts lower than
    half the feature points' height (the mouth's, not the eyes), the ones below the widest gap between
    their heights, or all of them when no gap is as wide as GAP of the face size (but the ones named upper,
    top or maxilla)."""
    verts = np.asarray(verts, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    h = np.asarray(feature_points, dtype=np.float64) @ up
    if not len(h):
        return parts
    top = h.min() + MOUTH_SHARE * np.ptp(h)
    mouth = [(float(verts[p.vertices].mean(axis=0) @ up), p) for p in parts if p.kind == RIGID]
    mouth = sorted((x for x in mouth if x[0] < top), key=lambda x: x[0])
    if not mouth:
        return parts
    heights = np.array([x[0] for x in mouth])
    size = float(np.linalg.norm(np.ptp(verts, axis=0))) or 1.0
    cut = len(mouth)
    if len(mouth) > 1:
        gaps = np.diff(heights)
        k = int(np.argmax(gaps))
        if gaps[k] >= GAP * size:
            cut = k + 1
    for height, p in mouth[:cut]:
        if cut == len(mouth) and _UPPER_NAMES.search(p.name):
            continue
        p.kind = JAW
        p.why += f"; in the mouth's lower row ({height:.3g} along up), rides on the jaw"
    return parts


def jaw_motion(rest, moved, prior=0.0) -> tuple:
    """(R (F, 3, 3), t (F, 3)): the least-squares rigid motion per frame taking the jaw's feature points
    rest (K, 3) to moved (F, K, 3), its rotation drawn towards none by ``prior`` (the weight of no turn
    against the points' own spread: 0 the plain fit). Fewer than three points: the mean move."""
    rest = np.asarray(rest, dtype=np.float64)
    moved = np.asarray(moved, dtype=np.float64)
    n_frames, k = moved.shape[:2]
    if k < 3:
        rot = np.broadcast_to(np.eye(3), (n_frames, 3, 3)).copy()
        return rot, (moved - rest[None]).mean(axis=1) if k else np.zeros((n_frames, 3))
    cs, cd = rest.mean(axis=0), moved.mean(axis=1)
    a = rest - cs
    h = np.einsum("ka,fkb->fab", a, moved - cd[:, None]) / k + prior * (a * a).sum() / k * np.eye(3)
    rot, _tr = best_rotation(h)
    return rot, cd - rot @ cs


def jaw_offsets(rot, t, centre) -> np.ndarray:
    """(F, 4, 3): the four channels' motion per frame, the columns of R - I, then R c + t - c."""
    rot = np.asarray(rot, dtype=np.float64)
    c = np.asarray(centre, dtype=np.float64)
    cols = np.swapaxes(rot - np.eye(3), 1, 2)  # (F, column, axis)
    move = np.einsum("fab,b->fa", rot, c) + np.asarray(t, dtype=np.float64) - c
    return np.concatenate([cols, move[:, None]], axis=1)


def jaw_weights(verts, member, centre) -> np.ndarray:
    """(N, 4): each vertex's weight in the four channels, (v - c) along X, Y, Z, then 1, times its share
    of the jaw (member (N,), 1 on its parts): sum_k w_k dF_k is then member * (R v + t - v)."""
    member = np.asarray(member, dtype=np.float64)
    d = np.asarray(verts, dtype=np.float64) - np.asarray(centre, dtype=np.float64)
    return np.concatenate([d, np.ones((len(d), 1))], axis=1) * member[:, None]


def jaw_centre(verts, member) -> np.ndarray:
    """(3,) the jaw parts' centre (the member-weighted mean; the origin for an empty jaw)."""
    member = np.asarray(member, dtype=np.float64)
    total = member.sum()
    return member @ np.asarray(verts, dtype=np.float64) / total if total > 0 else np.zeros(3)


def rigid_misfit(rest, moved) -> np.ndarray:
    """(F,) per frame the largest distance of a point of moved (F, n, 3) from the best rigid fit of rest
    (n, 3) onto it, over the size of rest (its bounding-box diagonal): 0 for a rigid motion."""
    rest = np.asarray(rest, dtype=np.float64)
    moved = np.asarray(moved, dtype=np.float64)
    rot, t = jaw_motion(rest, moved)
    fit = np.einsum("fab,nb->fna", rot, rest) + t[:, None]
    size = float(np.linalg.norm(np.ptp(rest, axis=0))) or 1.0
    return np.linalg.norm(moved - fit, axis=2).max(axis=1) / size


def marker_shares(feature_points, jaw_idx, up) -> np.ndarray:
    """(M,) the jaw's share of the skin at each feature point (RAMP: by height along up); zeros without jaw
    markers."""
    h = np.asarray(feature_points, dtype=np.float64) @ np.asarray(up, dtype=np.float64)
    jaw_idx = np.asarray(jaw_idx, dtype=np.int64)
    if not len(jaw_idx) or not len(h) or np.ptp(h) <= 0:
        return np.zeros(len(h))
    low = h[jaw_idx].mean()
    return smoothstep((low + RAMP * np.ptp(h) - h) / (RAMP * np.ptp(h)))


def skin_share(field: MarkerField, feature_points, jaw_idx, up) -> np.ndarray:
    """(N,) the jaw's share J of each vertex the markers' weights reach (field: the SMOOTH weights'
    MarkerField; feature_points (M, 3) at its sources): the markers' shares spread as their weights spread
    motion, fading beyond the net over SHARE_FADE; exactly each marker's share at its feature point."""
    return np.clip(field.interpolate(marker_shares(feature_points, jaw_idx, up), fade=SHARE_FADE)[:, 0], 0.0, 1.0)


def motion_at(offsets, points, centre) -> np.ndarray:
    """(F, K, 3): the rigid motion of the channels' offsets (F, 4, 3) (jaw_offsets) at points (K, 3)."""
    d = np.asarray(points, dtype=np.float64) - np.asarray(centre, dtype=np.float64)
    return np.einsum("kb,fba->fka", np.concatenate([d, np.ones((len(d), 1))], axis=1), offsets)


def residual_offsets(dF, offsets, points, shares, centre) -> np.ndarray:
    """dF (F, M, 3) less each marker's share (M,) of the jaw's motion at its feature point (points (M, 3)):
    what the markers' weights carry once the jaw's channels move the skin by its share."""
    shares = np.asarray(shares, dtype=np.float64)
    if not shares.any():
        return np.asarray(dF, dtype=np.float64)
    return dF - shares[None, :, None] * motion_at(offsets, points, centre)
