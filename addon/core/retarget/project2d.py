"""2D (image) marker tracks onto a 3D face: front plane, 2D similarities, depth. Pure numpy.

A 2D track is pixels from a video or a Blender movie clip. Our Tracks keep image
y pointing UP (Blender's movie-clip pixels); a reader that gives y down (most
video tools, OpenCV) is handled by ``y_down=True`` in ``face_map_2d`` (the flip is
part of the returned map) or converted up front with ``flip_y``.

The mesh's front plane. The face looks along ``view_axis`` (Blender's front view:
'-Y', up +Z). ``front_basis`` gives (u, v, w): u = image right, v = image up,
w = towards the camera (the camera looks along -w). A camera facing the actor
sees the actor's left on the right of the image, so u is the character's left
(+X for '-Y'), the same convention as ``sample.face_frame``.

How a 2D take becomes 3D marker motion (``lift_track`` does all of it):

1. ``stabilize_2d`` (optional): per frame, the 2D similarity taking the stable
   markers (forehead, nose bridge) back onto their neutral positions removes
   head motion in the image plane.
2. ``face_map_2d``: one similarity from the neutral frame's pixels onto the
   feature points' (u, v) (least squares; per-marker residuals say how well the
   drawn layout fits the mesh).
3. ``motion_3d_from_2d``: each marker's image displacement from its neutral
   position, mapped through that similarity, moves its feature point in (u, v);
   so the neutral frame lands exactly on the feature points, whatever the fit
   residuals. Depth: 'ZERO' keeps the feature point's w (dF has no w part);
   'SURFACE' casts a ray along -w onto the mesh, so a marker sliding over the
   cheek follows the cheek.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..capture.sample import face_frame
from ..capture.track import Track
from ..errors import FaceLBSError
from ..transforms import Sim2D, Sim2DSeries, as_points, fit_similarity_2d, fit_similarity_2d_batch

__all__ = [
    "DEPTH_MODES",
    "Sim2D",
    "Sim2DSeries",
    "Lift2DInfo",
    "front_basis",
    "flip_y",
    "fit_similarity_2d",
    "face_map_2d",
    "stabilize_2d",
    "motion_3d_from_2d",
    "lift_track",
]

DEPTH_MODES = ("SURFACE", "ZERO")


def default_up(view_axis: str) -> str:
    s = str(view_axis).upper().strip().lstrip("+-")
    # Looking along Z means a Y-up mesh (the usual OBJ convention); otherwise Blender's Z up.
    return "Y" if s == "Z" else "Z"


def front_basis(view_axis: str = "-Y", up_axis: str | None = None) -> tuple:
    """(u, v, w) unit vectors (3,) of the front plane for a face looking along ``view_axis``.

    u = image right (the character's left), v = image up, w = towards the camera;
    right-handed (u x v = w). ``up_axis`` defaults to Z, or Y when the face looks along +-Z.
    """
    up = default_up(view_axis) if up_axis is None else up_axis
    left, upv, front = face_frame(view_axis, up)
    return left, upv, front


def flip_y(positions2d, height=None) -> np.ndarray:
    """y-down pixels -> y-up (``height - y``; ``-y`` if the image height is not known).

    Every map here absorbs a translation, so ``-y`` gives the same 3D motion; the
    height only makes the numbers match Blender's movie-clip pixels.
    """
    p = np.array(positions2d, dtype=np.float64)
    if p.shape[-1] != 2:
        raise FaceLBSError(f"2D positions must end in 2 coordinates, got shape {p.shape}")
    p[..., 1] = (float(height) - p[..., 1]) if height is not None else -p[..., 1]
    return p


def _plane(points3d, basis):
    u, v, w = basis
    p = np.asarray(points3d, dtype=np.float64)
    return np.stack([p @ u, p @ v], -1), p @ w


def face_map_2d(neutral_2d, feature_points, view_axis="-Y", *, up_axis=None, y_down=False, weights=None) -> Sim2D:
    """The similarity from the neutral frame's pixels (M, 2) onto the feature points' (u, v).

    feature_points (M, 3) are in mesh space, in the same marker order. Markers
    missing (NaN) at the neutral frame are left out of the fit. The result's
    ``residuals`` (mesh units, per marker) say how far each marker's neutral
    pixel lands from its feature point; ``motion_3d_from_2d`` moves feature
    points by displacements, so the neutral frame still lands exactly on them.
    """
    n2 = as_points(neutral_2d, "neutral 2D positions")
    fp = as_points(feature_points, "feature points", 3)
    if len(n2) != len(fp):
        raise FaceLBSError(f"{len(n2)} neutral 2D positions but {len(fp)} feature points")
    if not np.isfinite(fp).all():
        raise FaceLBSError("feature points must all be finite")
    uv, _w = _plane(fp, front_basis(view_axis, up_axis))
    return fit_similarity_2d(n2, uv, weights, y_down=y_down)


def _hold(ok):
    """Index of the frame each frame takes its value from: itself if ok, else the last ok before
    (the first ok one for leading frames)."""
    n = len(ok)
    idx = np.where(ok, np.arange(n), -1)
    idx = np.maximum.accumulate(idx)
    first = int(np.argmax(ok))
    return np.where(idx < 0, first, idx)


def stabilize_2d(positions2d, neutral_2d, stable_idx, *, min_markers=2) -> tuple:
    """Remove head motion in the image: per frame, the similarity taking the stable markers back to neutral.

    positions2d (F, M, 2) pixels, NaN for gaps; neutral_2d (M, 2); stable_idx:
    indices of markers that move with the skull, not the skin (forehead, nose
    bridge; 3 or more make the fit overdetermined). A frame with fewer than
    ``min_markers`` stable markers seen holds the last good frame's similarity.
    The image's y direction does not matter here (a proper similarity of
    mirrored points is the mirror of one).

    Returns (stabilized (F, M, 2), Sim2DSeries, residuals (F, K)): residuals[f, k]
    is how far stable marker k stays from its neutral position after
    stabilization (NaN where it was not seen).
    """
    p = np.asarray(positions2d, dtype=np.float64)
    if p.ndim != 3 or p.shape[2] != 2:
        raise FaceLBSError(f"2D positions must be (frames, markers, 2), got shape {p.shape}")
    n2 = as_points(neutral_2d, "neutral 2D positions")
    F, M, _ = p.shape
    if len(n2) != M:
        raise FaceLBSError(f"{M} markers in the take but {len(n2)} neutral positions")
    idx = np.asarray(stable_idx, dtype=np.int64).reshape(-1)
    if idx.size == 0:
        raise FaceLBSError("stabilizing needs stable markers (ones that move only with the head)")
    if (idx < 0).any() or (idx >= M).any():
        raise FaceLBSError(f"stable marker index out of range 0..{M - 1}: {idx[(idx < 0) | (idx >= M)].tolist()}")
    if len(set(idx.tolist())) != idx.size:
        raise FaceLBSError("a stable marker is listed twice")
    if int(min_markers) < 2:
        raise FaceLBSError("a 2D similarity needs at least 2 stable markers per frame")
    ref = n2[idx]
    bad_ref = ~np.isfinite(ref).all(1)
    if bad_ref.any():
        raise FaceLBSError(f"stable marker {int(idx[bad_ref][0])} has no neutral position")
    if F == 0:
        raise FaceLBSError("the take has no frames")
    src = p[:, idx]  # (F, K, 2)
    seen = np.isfinite(src).all(2)
    w = seen.astype(np.float64)
    s, R, t, ok = fit_similarity_2d_batch(np.where(seen[..., None], src, 0.0), np.broadcast_to(ref, src.shape), w)
    ok &= seen.sum(1) >= int(min_markers)
    if not ok.any():
        raise FaceLBSError(
            f"no frame shows {int(min_markers)} or more of the stable markers spread apart; cannot stabilize"
        )
    take = _hold(ok)
    series = Sim2DSeries(s=s[take], R=R[take], t=t[take], fitted=ok.copy(), held=~ok)
    out = series.apply(p)
    res = np.linalg.norm(out[:, idx] - ref[None], axis=2)
    return out, series, res


@dataclass
class Lift2DInfo:
    """What motion_3d_from_2d had to decide, for the import report.

    missed (F, M): SURFACE rays that hit nothing (the marker left the mesh's
    outline); those samples keep the feature point's depth. occluded (M,): the
    mesh lies in front of the feature point as seen from the camera, so its
    depth cannot come from the surface; those markers keep ZERO depth all take.
    residuals (M,): the face map's fit residuals (mesh units).
    """

    depth: str
    missed: np.ndarray
    occluded: np.ndarray
    residuals: np.ndarray | None = None
    stabilization: Sim2DSeries | None = None
    stable_residuals: np.ndarray | None = None

    def notes(self, names=None) -> list:
        """Short sentences for the user."""
        label = (lambda j: repr(names[j])) if names is not None else (lambda j: f"#{j}")
        out = []
        if self.occluded.any():
            js = np.flatnonzero(self.occluded)
            out.append(
                f"{len(js)} feature points are hidden behind the mesh as seen from the front; they keep "
                f"their depth: " + ", ".join(label(j) for j in js[:6]) + (" ..." if len(js) > 6 else "")
            )
        if self.missed.any():
            per = self.missed.sum(0)
            js = np.flatnonzero(per)
            out.append(
                f"{int(per.sum())} samples of {len(js)} markers fell outside the mesh as seen from the "
                f"front; they keep their feature point's depth: "
                + ", ".join(f"{label(j)} ({int(per[j])})" for j in js[:6])
                + (" ..." if len(js) > 6 else "")
            )
        if self.stabilization is not None and self.stabilization.held.any():
            out.append(
                f"{int(self.stabilization.held.sum())} frames had too few stable markers; they reuse the "
                "nearest good frame's head motion"
            )
        return out


def _ray_cast(origins, directions, verts, tris, index=None):
    from ..deform.meshgeom import ray_cast

    return ray_cast(origins, directions, verts, tris, index=index)


def _check_mesh(mesh):
    if mesh is None:
        raise FaceLBSError("depth 'SURFACE' needs the mesh (vertices, triangles)")
    try:
        verts, tris = mesh
    except (TypeError, ValueError):
        raise FaceLBSError("mesh must be a (vertices, triangles) pair") from None
    verts = as_points(verts, "mesh vertices", 3)
    tris = np.asarray(tris)
    if tris.ndim != 2 or tris.shape[1] != 3 or len(tris) == 0:
        raise FaceLBSError(f"mesh triangles must be a non-empty (n, 3) index array, got shape {tris.shape}")
    if not np.issubdtype(tris.dtype, np.integer) or tris.min() < 0 or tris.max() >= len(verts):
        raise FaceLBSError(f"mesh triangles must index the {len(verts)} vertices")
    return verts, tris


def _surface_w(uv, basis, verts, tris, w_start, index=None, ray_cast=None):
    """Depth (w) of the first surface hit along -w at each (u, v) (N, 2); NaN where the ray misses."""
    u, v, w = basis
    origins = uv[:, :1] * u + uv[:, 1:] * v + w_start * w
    directions = np.broadcast_to(-w, origins.shape).copy()
    if ray_cast is None:
        hits, mask, _tri, _dist = _ray_cast(origins, directions, verts, tris, index)
    else:
        hits, mask, _tri, _dist = ray_cast(origins, directions)
    mask = np.asarray(mask, dtype=bool).reshape(-1)
    if mask.shape != (len(uv),):
        raise FaceLBSError(f"ray_cast returned {mask.shape[0]} hit flags for {len(uv)} rays")
    out = np.full(len(uv), np.nan)
    out[mask] = np.asarray(hits, dtype=np.float64).reshape(-1, 3)[mask] @ w
    return out


def _motion_inputs(positions2d, neutral_2d, feature_points, sim, depth):
    """motion_3d_from_2d's inputs, checked: positions (F, M, 2), neutral (M, 2), feature points (M, 3), depth."""
    p = np.asarray(positions2d, dtype=np.float64)
    if p.ndim != 3 or p.shape[2] != 2:
        raise FaceLBSError(f"2D positions must be (frames, markers, 2), got shape {p.shape}")
    M = p.shape[1]
    n2 = as_points(neutral_2d, "neutral 2D positions")
    fp = as_points(feature_points, "feature points", 3)
    if len(n2) != M or len(fp) != M:
        raise FaceLBSError(f"{M} markers in the take, {len(n2)} neutral positions, {len(fp)} feature points")
    missing = np.flatnonzero(~np.isfinite(n2).all(1))
    if missing.size:
        raise FaceLBSError(
            "the marker has no neutral 2D position; fill the neutral frame first", marker=int(missing[0])
        )
    if not np.isfinite(fp).all():
        raise FaceLBSError("feature points must all be finite")
    mode = str(depth).upper()
    if mode not in DEPTH_MODES:
        raise FaceLBSError(f"depth must be one of {', '.join(DEPTH_MODES)}, got {depth!r}")
    if not isinstance(sim, Sim2D):
        raise FaceLBSError("sim must be a Sim2D (from face_map_2d)")
    return p, n2, fp, mode


def _surface_depth(uv, gap, fp_uv, fp_w, basis, mesh, mesh_index, occlusion_tol, ray_cast):
    """SURFACE depth: offsets dw (F, M), rays that missed (F, M), hidden feature points (M,)."""
    F, M = gap.shape
    w = basis[2]
    dw = np.zeros((F, M))
    verts, tris = _check_mesh(mesh)
    vw = verts @ w
    size = float(np.ptp(verts, axis=0).max()) or 1.0
    # Start well in front of everything, so the first hit is what the camera sees.
    w_start = max(float(vw.max()), float(fp_w.max())) + 0.1 * size
    ok = ~gap
    rays = np.concatenate([fp_uv, uv[ok]])
    hit_w = _surface_w(rays, basis, verts, tris, w_start, mesh_index, ray_cast)
    h0, ht = hit_w[:M], hit_w[M:]
    occluded = np.isfinite(h0) & (h0 - fp_w > float(occlusion_tol) * size)
    # A neutral ray that misses (feature point on the outline) is measured from the point itself.
    h0 = np.where(np.isfinite(h0), h0, fp_w)
    d = np.zeros((F, M))
    d[ok] = ht - np.broadcast_to(h0, (F, M))[ok]
    miss = np.zeros((F, M), dtype=bool)
    miss[ok] = ~np.isfinite(ht)
    use = ok & ~miss & ~occluded[None]
    dw[use] = d[use]
    missed = miss & ~occluded[None]
    return dw, missed, occluded


def motion_3d_from_2d(
    positions2d,
    neutral_2d,
    feature_points,
    sim: Sim2D,
    *,
    view_axis="-Y",
    up_axis=None,
    depth="ZERO",
    mesh=None,
    mesh_index=None,
    occlusion_tol=1e-4,
    return_info=False,
    ray_cast=None,
) -> tuple:
    """3D marker positions (F, M, 3) in mesh space from a 2D take (F, M, 2) pixels.

    Per frame, each marker's displacement from neutral_2d, mapped through
    ``sim`` (``face_map_2d``), moves its feature point within the front plane:
    (u, v) = fp(u, v) + sim.matrix @ (p - p_neutral). So a frame equal to the
    neutral lands exactly on the feature points.

    depth 'ZERO': every marker keeps its feature point's depth w (dF has no w
    component). 'SURFACE' (needs ``mesh=(verts, tris)`` in the same space):
    the marker's depth follows the first surface hit of a ray cast from in front
    of the face along -w at its (u, v), relative to the hit at its neutral (u, v),
    so the neutral frame stays exact. A ray that misses keeps the feature
    point's depth; a feature point more than ``occlusion_tol`` (relative to the
    mesh's size) behind the first hit is hidden from the camera and keeps ZERO
    depth. Both are flagged in the info (``return_info=True`` returns
    (positions, Lift2DInfo)). ``mesh_index``: a meshgeom.MeshIndex of that
    mesh, to reuse one across calls. ``ray_cast``: a callable
    (origins (K, 3), directions (K, 3)) -> (hits (K, 3), hit mask (K,), tri (K,),
    dist (K,)) casting on that same mesh, used instead of meshgeom.ray_cast
    (Blender passes one over its BVHTree); the mesh is still needed
    for its extent.

    NaN samples (gaps) stay NaN. Every marker needs a neutral position.
    """
    p, n2, fp, mode = _motion_inputs(positions2d, neutral_2d, feature_points, sim, depth)
    basis = front_basis(view_axis, up_axis)
    u, v, w = basis
    fp_uv, fp_w = _plane(fp, basis)
    duv = sim.apply_vectors(p - n2[None])  # (F, M, 2); NaN stays NaN
    uv = fp_uv[None] + duv
    gap = ~np.isfinite(uv).all(2)
    if mode == "SURFACE":
        dw, missed, occluded = _surface_depth(uv, gap, fp_uv, fp_w, basis, mesh, mesh_index, occlusion_tol, ray_cast)
    else:
        F, M = gap.shape
        dw, missed, occluded = np.zeros((F, M)), np.zeros((F, M), dtype=bool), np.zeros(M, dtype=bool)
    # Displacements added to the feature points: a neutral sample gives the feature point bit for bit.
    out = fp[None] + duv[..., :1] * u + duv[..., 1:] * v + dw[..., None] * w
    out[gap] = np.nan
    if return_info:
        return out, Lift2DInfo(
            depth=mode,
            missed=missed,
            occluded=occluded,
            residuals=None if sim.residuals is None else np.array(sim.residuals),
        )
    return out


def _track_pixels(track: Track, neutral_index, y_down):
    """The 2D track's positions with y up (F, M, 2) and the neutral frame's index, every marker seen there."""
    if track.dims != 2:
        raise FaceLBSError(f"lifting to 3D needs a 2D track; this one is {track.dims}D", path=track.source or None)
    n = track.n_frames
    if not 0 <= int(neutral_index) < n:
        raise FaceLBSError(
            f"neutral frame index {neutral_index} is outside the take (0..{n - 1})", path=track.source or None
        )
    p = np.array(track.positions, dtype=np.float64)
    if y_down:
        # Stabilization and the face map see y up; the flip's offset is absorbed by the maps.
        p = flip_y(p)
    nf = int(neutral_index)
    neutral = p[nf]
    unseen = np.flatnonzero(~np.isfinite(neutral).all(1))
    if unseen.size:
        raise FaceLBSError(
            "the marker is missing at the neutral frame; fill its gaps or pick another frame",
            path=track.source or None,
            frame=track.first_frame + nf,
            marker=track.names[int(unseen[0])],
        )
    return p, nf


def _stable_indices(track: Track, stable) -> list:
    """Marker indices of the stable markers, given by name or index."""
    idx = []
    for s in stable:
        if isinstance(s, str):
            if s not in track.names:
                raise FaceLBSError("the stable marker is not in the track", path=track.source or None, marker=s)
            idx.append(track.names.index(s))
        else:
            idx.append(int(s))
    return idx


def lift_track(
    track: Track,
    feature_points,
    neutral_index: int,
    *,
    view_axis="-Y",
    up_axis=None,
    y_down=False,
    depth="ZERO",
    mesh=None,
    mesh_index=None,
    stable=None,
    min_stable=2,
    occlusion_tol=1e-4,
    ray_cast=None,
    map_weights=None,
) -> tuple:
    """A 2D Track (pixels) as a 3D Track in mesh space, moving the feature points (M, 3).

    neutral_index: the track index (0-based) of the neutral frame; every marker
    must be seen there (fill gaps first). stable: marker names or indices to
    stabilize head motion with (None: no stabilization). y_down: the track's
    pixels have y pointing down. ray_cast: see motion_3d_from_2d. map_weights (M,): each marker's
    weight in the face map's fit (0: left out of the fit, e.g. a neutral position that was guessed;
    the marker is still lifted). Returns (Track (dims 3, units of the mesh), Lift2DInfo); the
    Track's warnings carry the info's notes.
    """
    p, nf = _track_pixels(track, neutral_index, y_down)
    neutral = p[nf]
    series = stable_res = None
    if stable is not None:
        idx = _stable_indices(track, stable)
        p, series, stable_res = stabilize_2d(p, neutral, idx, min_markers=min_stable)
        neutral = p[nf]
    sim = face_map_2d(neutral, feature_points, view_axis, up_axis=up_axis, weights=map_weights)
    pos, info = motion_3d_from_2d(
        p,
        neutral,
        feature_points,
        sim,
        view_axis=view_axis,
        up_axis=up_axis,
        depth=depth,
        mesh=mesh,
        mesh_index=mesh_index,
        occlusion_tol=occlusion_tol,
        return_info=True,
        ray_cast=ray_cast,
    )
    info.stabilization = series
    info.stable_residuals = stable_res
    warnings = (
        list(track.warnings)
        + [
            f"2D track lifted to 3D on the face's front plane ({view_axis}), depth "
            f"{info.depth}; face map rms {sim.rms:.4g}"
        ]
        + info.notes(track.names)
    )
    out = Track(
        names=list(track.names),
        positions=pos,
        rate=track.rate,
        first_frame=track.first_frame,
        units="unknown",
        up_axis=None,
        source=track.source,
        rate_from_file=track.rate_from_file,
        warnings=warnings,
        format=track.format,
    )
    return out, info
