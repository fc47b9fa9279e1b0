"""Marker motion from the actor to the character: pure numpy.

The capture -> mesh similarity (align.py: x_mesh = s * R @ x_capture + t) maps
positions; a marker's offset dF = marker(t) - marker(neutral) is a difference
of positions, so only s * R applies to it. On top of that come a global gain,
per-marker gains and, optionally, the character's local proportions: a marker
whose neighbourhood on the character is twice the actor's (after the
similarity) moves twice as far.
"""

from __future__ import annotations

import warnings

import numpy as np

from ..capture.processing import unknown_names
from ..errors import FaceLBSError

__all__ = ["retarget_offsets", "local_scale_ratios", "marker_gain_array", "LOCAL_SCALE_RANGE"]

# Local ratios outside this are clamped: beyond it the feature points and markers hardly correspond.
LOCAL_SCALE_RANGE = (0.25, 4.0)
# Orthonormality slack for the similarity's rotation.
_ROT_TOL = 1e-6
_SHOWN = 5


def _note(notes, text):
    if notes is None:
        warnings.warn(text, stacklevel=3)
    else:
        notes.append(text)


def _label(j, names) -> str:
    return str(names[j]) if names is not None else f"#{j}"


def _check_similarity(sim_scale, sim_rotation):
    try:
        s = float(sim_scale)
    except (TypeError, ValueError):
        raise FaceLBSError(f"the similarity scale must be a number, not {sim_scale!r}") from None
    if not (np.isfinite(s) and s > 0):
        raise FaceLBSError(f"the similarity scale must be a positive number, not {s:g}")
    r = np.asarray(sim_rotation, dtype=np.float64)
    if r.shape != (3, 3) or not np.isfinite(r).all():
        raise FaceLBSError(f"the similarity rotation must be a finite 3x3 matrix, got shape {r.shape}")
    if np.abs(r.T @ r - np.eye(3)).max() > _ROT_TOL or np.linalg.det(r) < 0:
        raise FaceLBSError("the similarity rotation is not a rotation (it is not orthonormal with det +1)")
    return s, r


def marker_gain_array(marker_gains, m, names=None) -> np.ndarray:
    """(m,) per-marker gains from None (all 1), an array of m numbers, or a {name: gain} dict (others 1)."""
    if marker_gains is None:
        return np.ones(m)
    if isinstance(marker_gains, dict):
        if names is None:
            raise FaceLBSError("per-marker gains given by name need the marker names")
        names = [str(n) for n in names]
        bad = [k for k in marker_gains if str(k) not in names]
        if bad:
            raise unknown_names(bad, names)
        g = np.ones(m)
        for k, v in marker_gains.items():
            try:
                g[names.index(str(k))] = float(v)
            except (TypeError, ValueError):
                raise FaceLBSError(f"the gain of marker {k!r} must be a number, not {v!r}") from None
    else:
        g = np.asarray(marker_gains, dtype=np.float64)
        if g.shape != (m,):
            raise FaceLBSError(f"{g.size} per-marker gains for {m} markers")
    bad = np.flatnonzero(~np.isfinite(g) | (g < 0))
    if len(bad):
        raise FaceLBSError(f"marker gains must be numbers >= 0, not {g[bad[0]]:g}", marker=_label(bad[0], names))
    return g


def local_scale_ratios(
    capture_neutral, mesh_points, sim_scale, *, k_neighbours=4, names=None, clamp=LOCAL_SCALE_RANGE, notes=None
) -> np.ndarray:
    """(M,) how much bigger the character is around each feature point than the actor (after the similarity).

    For marker j, its k nearest other markers on the actor's neutral are its
    neighbours; the ratio is the mean distance from feature point j to those
    neighbours' feature points on the mesh over s times the same mean on the
    capture neutral. 1 everywhere when the character is the actor under the
    similarity. Markers missing on either side are nobody's neighbours and get
    1; ratios outside ``clamp`` are clamped. Both are reported in ``notes``
    (a list to append to; None: Python warnings).
    """
    cap = np.asarray(capture_neutral, dtype=np.float64)
    mesh = np.asarray(mesh_points, dtype=np.float64)
    if cap.ndim != 2 or cap.shape[1] != 3 or mesh.shape != cap.shape:
        raise FaceLBSError(
            f"local scaling needs the capture neutral and the feature points as two (markers, 3) "
            f"arrays, got {cap.shape} and {mesh.shape}"
        )
    m = len(cap)
    s = float(sim_scale)
    if isinstance(k_neighbours, bool) or not isinstance(k_neighbours, (int, np.integer)) or k_neighbours < 1:
        raise FaceLBSError(f"the number of neighbours must be a whole number >= 1, not {k_neighbours!r}")
    lo, hi = (float(v) for v in clamp)
    ok = np.isfinite(cap).all(axis=1) & np.isfinite(mesh).all(axis=1)
    idx = np.flatnonzero(ok)
    if len(idx) < 2:
        raise FaceLBSError("local scaling needs at least 2 markers seen on both the actor and the character")
    k = min(int(k_neighbours), len(idx) - 1)
    ratios = np.ones(m)
    d_cap = s * np.linalg.norm(cap[idx, None] - cap[None, idx], axis=-1)
    d_mesh = np.linalg.norm(mesh[idx, None] - mesh[None, idx], axis=-1)
    np.fill_diagonal(d_cap, np.inf)
    nn = np.argsort(d_cap, axis=1, kind="stable")[:, :k]
    rows = np.arange(len(idx))[:, None]
    actor = d_cap[rows, nn].mean(axis=1)
    character = d_mesh[rows, nn].mean(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = character / actor
    flat = ~(np.isfinite(r) & (actor > 0))
    r[flat] = 1.0
    ratios[idx] = r
    missing = np.flatnonzero(~ok)
    if len(missing):
        _note(
            notes,
            f"local scaling: no ratio for {_list(missing, names)} (missing on the actor or the "
            f"character); they keep scale 1",
        )
    if flat.any():
        _note(
            notes,
            f"local scaling: {_list(idx[flat], names)} sit on top of their neighbours on the actor; they keep scale 1",
        )
    out = (ratios < lo) | (ratios > hi)
    if out.any():
        j = np.flatnonzero(out)
        txt = ", ".join(f"{_label(i, names)} ({ratios[i]:.3g})" for i in j[:_SHOWN])
        more = f" and {len(j) - _SHOWN} more" if len(j) > _SHOWN else ""
        _note(
            notes,
            f"local scaling: ratios clamped to {lo:g}..{hi:g} for {txt}{more}: check that the "
            f"feature points sit where the markers are on the actor",
        )
        ratios = np.clip(ratios, lo, hi)
    return ratios


def _list(js, names) -> str:
    shown = ", ".join(_label(j, names) for j in js[:_SHOWN])
    return shown + (f" and {len(js) - _SHOWN} more" if len(js) > _SHOWN else "")


def retarget_offsets(
    dF_capture,
    sim_scale,
    sim_rotation,
    *,
    gain=1.0,
    marker_gains=None,
    names=None,
    local_scale=False,
    capture_neutral=None,
    mesh_points=None,
    k_neighbours=4,
    notes=None,
) -> np.ndarray:
    """Marker offsets in mesh space: dF_mesh = gain * g_j * r_j * s * R @ dF_j.

    dF_capture: (F, M, 3) (or (M, 3)) offsets from the neutral in capture space (NaN stays NaN).
    sim_scale, sim_rotation: s and R of the capture -> mesh similarity (its translation
    does not apply to offsets). gain: global factor. marker_gains: None, (M,) array or
    {name: gain} (needs names). local_scale: also scale each marker by
    local_scale_ratios(capture_neutral, mesh_points, s, k_neighbours) (both (M, 3); mesh_points
    are the feature points in mesh space). notes: a list that gets notes for the user
    (clamped or missing ratios); None: they are issued as Python warnings.
    """
    d = np.asarray(dF_capture, dtype=np.float64)
    if d.ndim not in (2, 3) or d.shape[-1] != 3:
        raise FaceLBSError(f"marker offsets must be (frames, markers, 3), got shape {d.shape}")
    m = d.shape[-2]
    s, r = _check_similarity(sim_scale, sim_rotation)
    try:
        g = float(gain)
    except (TypeError, ValueError):
        raise FaceLBSError(f"the gain must be a number, not {gain!r}") from None
    if not np.isfinite(g):
        raise FaceLBSError(f"the gain must be a finite number, not {g:g}")
    if names is not None and len(names) != m:
        raise FaceLBSError(f"{len(names)} marker names for {m} markers")
    per = marker_gain_array(marker_gains, m, names) * (g * s)
    if local_scale:
        if capture_neutral is None or mesh_points is None:
            raise FaceLBSError("local scaling needs the capture neutral pose and the feature points on the mesh")
        if np.shape(capture_neutral)[:1] != (m,) or np.shape(mesh_points)[:1] != (m,):
            raise FaceLBSError(
                f"local scaling needs {m} neutral markers and {m} feature points, got "
                f"{np.shape(capture_neutral)} and {np.shape(mesh_points)}"
            )
        per = per * local_scale_ratios(
            capture_neutral, mesh_points, s, k_neighbours=k_neighbours, names=names, notes=notes
        )
    return np.einsum("ab,...mb->...ma", r, d) * per[:, None]
