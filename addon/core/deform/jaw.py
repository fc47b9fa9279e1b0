"""The jaw: which rigid parts of a head ride on it (the lower teeth, gums and tongue), which feature points
measure it (chin and jaw), its rigid motion per frame fitted to them, and that motion as four LBS
channels whose sum is exactly the rigid transform: v' = v + (R - I)(v - c) + (R c + t - c) is linear in
the columns of R - I and in the move, so shape keys carry it with no bone and without bending a tooth."""

from __future__ import annotations

import re

import numpy as np

from ..transforms import best_rotation
from .parts import JAW, RIGID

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
