"""2D (image) tracks onto a Blender face: where their feature points are, and the lift to 3D.

A 2D track (pixels from a video or a movie clip) becomes 3D marker motion on
the face's front plane (``core.project2d``: a 2D similarity from the neutral
pixels onto the feature points' front-plane coordinates, per-frame motion
mapped through it, depth from the surface or none, optional 2D stabilization).
This module supplies what that needs on a Blender face:

- The feature point of each marker, in face-local coordinates, found in this order:
  1. ``FEATURE_POINT``: the face already has a feature-point empty of the marker's
     feature-point name (through the mapping) or of its own name: its current position.
  2. ``LAYOUT``: the feature-point name is one of the 33-marker face layout's
     (``sample.FACE_MARKERS_33``, what the shipped presets map onto): the layout's
     vertex on this mesh (``sample.place_markers``; of its layouts, the one the
     neutral pixels fit best).
  3. ``FIT``: the rest, from their neutral pixels through the similarity fitted
     on the markers placed by 1 and 2 (two or more), or -- when there are fewer --
     ``BOX``: the neutral pixels' bounding box fitted into the bounding box of the
     front of the mesh (centred, uniform scale, no rotation). Both then take their
     depth from a ray cast onto the surface along the view axis.
- Ray casting through ``mathutils.bvhtree.BVHTree`` (``BVHRayCaster``): a
  Python call per ray but C inside, a few microseconds a ray (50,000 rays on a
  53k-triangle head: ~0.13 s, plus ~0.07 s to build the tree), about three times
  faster than core meshgeom, which stays the default for pure-Python use.

Options come from the call or, for an import, from ``Object.facelbs_mapping``
(``mapping_ui.FACELBS_PG_mapping``): depth ('SURFACE' / 'ZERO'), view axis, y
down, the marker -> feature point pairs and the stable markers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from mathutils import Vector
from mathutils.bvhtree import BVHTree

from ..core.capture import mapping as core_mapping
from ..core.capture import sample
from ..core.errors import FaceLBSError
from ..core.retarget import project2d
from ..core.track import Track
from . import pipeline

__all__ = [
    "DEPTH_MODES",
    "VIEW_AXES",
    "SOURCES",
    "BVHRayCaster",
    "Lift2DResult",
    "face_mesh",
    "existing_feature_points",
    "place_feature_points",
    "lift",
    "lift_details",
    "settings",
    "lift_for_import",
]

DEPTH_MODES = project2d.DEPTH_MODES
VIEW_AXES = ("-Y", "+Y", "-X", "+X", "-Z", "+Z")
SOURCE_FEATURE_POINT = "FEATURE_POINT"
SOURCE_LAYOUT = "LAYOUT"
SOURCE_FIT = "FIT"
SOURCE_BOX = "BOX"
SOURCES = (SOURCE_FEATURE_POINT, SOURCE_LAYOUT, SOURCE_FIT, SOURCE_BOX)

# The front of the mesh, as sample.place_markers takes it: seen from the front and
# within this fraction of the seen depth range from the front-most point.
_FRONT_DEPTH = 0.4
_SHOWN = 6


# ---------------------------------------------------------------- mesh and rays


def face_mesh(ob):
    """(rest vertices (N, 3) float64, triangles (T, 3) int64), face-local: what the feature points sit on."""
    verts = pipeline.rest_positions(ob)
    me = ob.data
    tris = me.loop_triangles
    buf = np.empty(3 * len(tris), dtype=np.int32)
    tris.foreach_get("vertices", buf)
    return verts, buf.reshape(-1, 3).astype(np.int64)


class BVHRayCaster:
    """First-hit ray casting on one triangle mesh through Blender's BVHTree.

    ``caster(origins (K, 3), directions (K, 3))`` -> (hits (K, 3), hit (K,),
    tri (K,), dist (K,)) like ``meshgeom.ray_cast``: misses give NaN, -1, inf.
    Two-sided (a triangle seen from behind is hit too), like meshgeom's default.
    """

    def __init__(self, verts, tris):
        v = np.asarray(verts, dtype=np.float64)
        t = np.asarray(tris, dtype=np.int64)
        if len(t) == 0:
            raise FaceLBSError("the mesh has no faces to cast rays on")
        self.n_tris = len(t)
        self.bvh = BVHTree.FromPolygons(v.tolist(), t.tolist(), all_triangles=True)

    def __call__(self, origins, directions):
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        if len(o) != len(d):
            raise FaceLBSError(f"{len(o)} ray origins but {len(d)} directions")
        k = len(o)
        ln = np.linalg.norm(d, axis=1)
        if k and not (np.isfinite(o).all() and np.isfinite(d).all() and (ln > 0).all()):
            raise FaceLBSError("ray origins and directions must be finite, directions not zero")
        d = d / np.where(ln > 0, ln, 1.0)[:, None]
        cast = self.bvh.ray_cast
        if k and (d == d[0]).all():
            # One direction for all (the view axis): one Vector, built once.
            dv = Vector(d[0].tolist())
            res = [cast(p, dv) for p in o.tolist()]
        else:
            res = [cast(p, q) for p, q in zip(o.tolist(), d.tolist())]
        tri = np.fromiter((-1 if r[2] is None else r[2] for r in res), dtype=np.int64, count=k)
        dist = np.fromiter((math.inf if r[3] is None else r[3] for r in res), dtype=np.float64, count=k)
        hit = tri >= 0
        pts = np.full((k, 3), np.nan)
        pts[hit] = o[hit] + dist[hit, None] * d[hit]
        return pts, hit, tri, dist


# ---------------------------------------------------------------- feature points


def existing_feature_points(ob) -> dict:
    """Feature-point name -> face-local position (3,) of the face's feature-point empties, as they are now."""
    fps = pipeline.feature_points(ob)
    if not fps:
        return {}
    names = list(fps)
    pos = pipeline._local_positions(ob, [fps[n] for n in names])
    return {n: pos[i] for i, n in enumerate(names)}


def _front_region(verts, basis):
    """(lo (2,), hi (2,)) of the front part of the mesh in (u, v), and the seen-vertex mask."""
    u, v, w = basis
    local = verts @ np.stack([u, v, w], axis=1)
    vis = sample.visible_from_front(local)
    d = local[:, 2]
    dmin, dmax = d[vis].min(), d[vis].max()
    face = vis & (d >= dmax - _FRONT_DEPTH * (dmax - dmin))
    return local[face, :2].min(axis=0), local[face, :2].max(axis=0), vis, local


def _box_similarity(neutral_2d, lo, hi) -> project2d.Sim2D:
    """The pixels' bounding box into (lo, hi): centred, one scale (the tighter axis), no rotation."""
    mlo, mhi = neutral_2d.min(axis=0), neutral_2d.max(axis=0)
    ext = mhi - mlo
    room = hi - lo
    ok = ext > 1e-12 * max(float(np.abs(neutral_2d).max()), 1.0)
    if not ok.any():
        raise FaceLBSError("the 2D markers all sit on one spot at the neutral frame; cannot place them on the face")
    s = float(np.min(room[ok] / ext[ok]))
    t = 0.5 * (lo + hi) - s * 0.5 * (mlo + mhi)
    return project2d.Sim2D(s, np.eye(2), t)


def _on_surface(uv, basis, verts, caster, vis, local):
    """3D points on the front of the mesh at front-plane coordinates uv (K, 2), and the rays that missed.

    A ray along -w from in front of the mesh gives the depth; where it misses (off
    the outline, or a mesh without faces) the nearest vertex seen from the front
    in (u, v) stands in.
    """
    u, v, w = basis
    k = len(uv)
    out = np.full((k, 3), np.nan)
    missed = np.ones(k, dtype=bool)
    if caster is not None and k:
        size = float(np.ptp(verts, axis=0).max()) or 1.0
        w0 = float(local[:, 2].max()) + 0.1 * size
        origins = uv[:, :1] * u + uv[:, 1:] * v + w0 * w
        pts, hit, _tri, _dist = caster(origins, np.broadcast_to(-w, origins.shape).copy())
        out[hit] = pts[hit]
        missed = ~hit
    if missed.any():
        cand = np.flatnonzero(vis)
        cuv = local[cand, :2]
        # One point at a time keeps memory at one vertex array (misses are few).
        for i in np.flatnonzero(missed):
            out[i] = verts[cand[int(np.argmin(((cuv - uv[i]) ** 2).sum(-1)))]]
    return out, missed


def _layout_positions(
    verts, view_axis, up_axis, targets, want, neutral_2d, known_idx, known_fp, basis, skip=frozenset()
):
    """Positions of the layout-named feature points ``want`` (indices) and the layout used, or (None, None).

    Each of sample.LAYOUTS is placed on the mesh; the one whose positions (with the
    already known feature points) the neutral pixels fit best by a similarity wins.
    """
    up = project2d.default_up(view_axis) if up_axis is None else up_axis
    index = {n: i for i, n in enumerate(sample.FACE_MARKERS_33)}
    best = None
    for name in sample.LAYOUTS:
        try:
            placed = sample.place_markers(verts, view_axis, up, name)
        except FaceLBSError:
            continue
        pos = placed[[index[targets[j]] for j in want]]
        idx = list(known_idx) + list(want)
        fp = np.concatenate([known_fp.reshape(-1, 3), pos]) if len(known_idx) else pos
        rms = 0.0
        keep = [i for i, j in enumerate(idx) if j not in skip]
        if len(keep) >= 2:
            uv = np.stack([fp[keep] @ basis[0], fp[keep] @ basis[1]], -1)
            try:
                sim = project2d.fit_similarity_2d(neutral_2d[[idx[i] for i in keep]], uv)
            except FaceLBSError:
                continue
            rms = sim.rms / max(float(np.ptp(uv, axis=0).max()), 1e-300)
        if best is None or rms < best[0]:
            best = (rms, name, pos)
    if best is None:
        return None, None
    return best[2], best[1]


def place_feature_points(
    ob,
    names,
    neutral_2d,
    *,
    targets=None,
    view_axis="-Y",
    up_axis=None,
    existing=None,
    mesh=None,
    caster=None,
    guessed=(),
):
    """Face-local feature point (M, 3) of each marker, and where each came from (SOURCES), and the layout used.

    neutral_2d (M, 2): the markers' pixels at the neutral frame, y up, all finite.
    targets: each marker's feature-point name (the mapping applied; default its own
    name). existing: feature-point name -> position (default: the face's
    feature-point empties). mesh: (verts, tris) (default face_mesh(ob)); caster: a
    ray caster on it (default a BVHRayCaster, none for a mesh without faces).
    guessed: indices of markers whose neutral pixel is a guess (interpolated): they
    are placed but kept out of the fits. See the module notes for the order.
    """
    names = list(names)
    m = len(names)
    n2 = np.asarray(neutral_2d, dtype=np.float64).reshape(m, 2)
    targets = list(names) if targets is None else [t or n for t, n in zip(targets, names)]
    existing = existing_feature_points(ob) if existing is None else existing
    verts, tris = face_mesh(ob) if mesh is None else mesh
    if len(verts) == 0:
        raise FaceLBSError(f"{ob.name!r} has no vertices")
    if caster is None and len(tris):
        caster = BVHRayCaster(verts, tris)
    basis = project2d.front_basis(view_axis, up_axis)

    fp = np.full((m, 3), np.nan)
    src = [""] * m
    for j, (n, t) in enumerate(zip(names, targets)):
        for key in (t, n):
            if key in existing:
                fp[j] = np.asarray(existing[key], dtype=np.float64)
                src[j] = SOURCE_FEATURE_POINT
                break
    layout = None
    guessed = set(int(j) for j in guessed)
    known = [j for j in range(m) if src[j] and j not in guessed]
    want = [j for j in range(m) if not src[j] and targets[j] in sample.FACE_MARKERS_33]
    if want:
        pos, layout = _layout_positions(
            verts, view_axis, up_axis, targets, want, n2, known, fp[known], basis, skip=guessed
        )
        if pos is not None:
            fp[want] = pos
            for j in want:
                src[j] = SOURCE_LAYOUT
    rest = [j for j in range(m) if not src[j]]
    if rest:
        lo, hi, vis, local = _front_region(verts, basis)
        known = [j for j in range(m) if src[j] and j not in guessed]
        sim = None
        how = SOURCE_BOX
        if len(known) >= 2:
            uv_known = np.stack([fp[known] @ basis[0], fp[known] @ basis[1]], -1)
            try:
                sim = project2d.fit_similarity_2d(n2[known], uv_known)
                how = SOURCE_FIT
            except FaceLBSError:
                sim = None
        if sim is None:
            sim = _box_similarity(n2, lo, hi)
        fp[rest], _missed = _on_surface(sim.apply(n2[rest]), basis, verts, caster, vis, local)
        for j in rest:
            src[j] = how
    return fp, src, layout


# ---------------------------------------------------------------- the lift


@dataclass
class Lift2DResult:
    """What lift_details did: positions (F, M, 3) face-local (NaN for gaps), the feature points (M, 3)
    and their sources, the layout used (or None), project2d's Lift2DInfo (for the markers lifted) and notes."""

    positions: np.ndarray
    feature_points: np.ndarray
    sources: list
    layout: str | None
    info: object
    lifted: list
    stable: list
    notes: list = field(default_factory=list)


def _err_at(err: FaceLBSError, path) -> FaceLBSError:
    if err.path is not None or not path:
        return err
    return FaceLBSError(err.message, path=path, line=err.line, column=err.column, frame=err.frame, marker=err.marker)


def _resolve_stable(stable, names, targets, notes):
    """Track marker names of ``stable`` (marker or feature-point names), those of the track only."""
    if not stable:
        return []
    items = pipeline.parse_marker_list(stable) or []
    by_target = {t: n for n, t in zip(names, targets)}
    out, unknown = [], []
    for s in items:
        n = s if s in names else by_target.get(s)
        if n is None:
            unknown.append(s)
        elif n not in out:
            out.append(n)
    if unknown:
        notes.append(
            f"stable markers not in the take, ignored: {', '.join(unknown[:_SHOWN])}"
            + (" ..." if len(unknown) > _SHOWN else "")
        )
    return out


def _count_sources(src) -> str:
    words = {
        SOURCE_FEATURE_POINT: "from the face's feature points",
        SOURCE_LAYOUT: "placed by the face layout",
        SOURCE_FIT: "fitted from the others' neutral pixels",
        SOURCE_BOX: "placed by fitting the markers' box to the front of the mesh",
    }
    parts = [f"{src.count(k)} {words[k]}" for k in SOURCES if src.count(k)]
    return ", ".join(parts)


def lift_details(
    ob,
    track: Track,
    neutral_index: int,
    *,
    depth="SURFACE",
    view_axis="-Y",
    up_axis=None,
    y_down=False,
    stable=None,
    mapping=None,
    feature_points=None,
    ray_cast=None,
) -> Lift2DResult:
    """lift() with everything it found (see Lift2DResult)."""
    src_path = track.source or None
    if track.dims != 2:
        raise FaceLBSError(f"a 2D lift needs a 2D track; this one is {track.dims}D", path=src_path)
    mode = str(depth).upper()
    if mode not in DEPTH_MODES:
        raise FaceLBSError(f"depth must be one of {', '.join(DEPTH_MODES)}, got {depth!r}")
    project2d.front_basis(view_axis, up_axis)  # a bad axis is refused before anything else
    n, m = track.n_frames, track.n_markers
    nf = int(neutral_index)
    if not 0 <= nf < n:
        raise FaceLBSError(f"neutral frame {nf} is outside the take (0..{n - 1})", path=src_path)
    names = list(track.names)
    notes = []
    try:
        targets = core_mapping.apply_mapping(names, mapping) if mapping else [None] * m
    except FaceLBSError as err:
        raise _err_at(err, src_path) from None
    targets = [t or nm for t, nm in zip(targets, names)]

    p = np.array(track.positions, dtype=np.float64)
    p[~np.isfinite(p).all(axis=2)] = np.nan
    if y_down:
        # Only the direction matters: every map absorbs the offset.
        p = project2d.flip_y(p)
    seen = np.isfinite(p[..., 0])
    use = [j for j in range(m) if seen[:, j].any()]
    if len(use) < m:
        notes.append(
            f"{m - len(use)} markers have no samples in the take and are not lifted: "
            + ", ".join(names[j] for j in range(m) if j not in use)[:200]
        )
    if len(use) < 2:
        raise FaceLBSError("a 2D track needs at least 2 markers with samples to map it onto the face", path=src_path)
    # A marker missing at the neutral frame gets its neutral pixel from the samples around it
    # (as the import does for 3D); the frame itself stays a gap.
    patched = [j for j in use if not seen[nf, j]]
    for j in patched:
        k = np.flatnonzero(seen[:, j])
        for a in range(2):
            p[nf, j, a] = np.interp(nf, k, p[k, j, a])

    verts, tris = face_mesh(ob)
    if len(verts) == 0:
        raise FaceLBSError(f"{ob.name!r} has no vertices")
    caster = ray_cast
    if caster is None and len(tris):
        caster = BVHRayCaster(verts, tris)
    if mode == "SURFACE" and len(tris) == 0:
        notes.append(f"{ob.name!r} has no faces, so 2D markers keep their feature points' depth (ZERO)")
        mode = "ZERO"

    sub = [names[j] for j in use]
    fp, src, layout = place_feature_points(
        ob,
        sub,
        p[nf, use],
        targets=[targets[j] for j in use],
        view_axis=view_axis,
        up_axis=up_axis,
        existing=feature_points,
        mesh=(verts, tris),
        caster=caster,
        guessed=[use.index(j) for j in patched],
    )
    stable_names = _resolve_stable(stable, sub, [targets[j] for j in use], notes)
    unsure = [names[j] for j in patched if names[j] in stable_names]
    if unsure:
        # Their neutral is a guess: holding them to it would add motion, not remove it.
        notes.append(f"stable markers missing at the neutral frame, not used to stabilize: {', '.join(unsure)}")
        stable_names = [n for n in stable_names if n not in unsure]
    if stable_names and len(stable_names) < 2:
        notes.append(f"2D stabilization needs 2 or more stable markers, the take has {len(stable_names)}: off")
        stable_names = []
    # A guessed neutral pixel would pull the face map off: such markers are lifted but not fitted.
    weights = np.array([0.0 if j in patched else 1.0 for j in use])
    if weights.sum() < 2:
        weights = None
    tr2 = Track(
        names=sub,
        positions=p[:, use],
        rate=track.rate,
        first_frame=track.first_frame,
        units=track.units,
        source=track.source,
        rate_from_file=track.rate_from_file,
        warnings=[],
        format=track.format,
    )
    try:
        out, info = project2d.lift_track(
            tr2,
            fp,
            nf,
            view_axis=view_axis,
            up_axis=up_axis,
            y_down=False,
            depth=mode,
            mesh=(verts, tris) if mode == "SURFACE" else None,
            stable=stable_names or None,
            ray_cast=caster,
            map_weights=weights,
        )
    except FaceLBSError as err:
        raise _err_at(err, src_path) from None
    pos = np.full((n, m, 3), np.nan)
    pos[:, use] = out.positions
    for j in patched:
        pos[nf, j] = np.nan
    notes.append("2D feature points: " + _count_sources(src) + (f" ({layout} layout)" if layout else ""))
    if stable_names:
        notes.append(f"2D head motion removed on {len(stable_names)} stable markers: {', '.join(stable_names)}")
    notes += out.warnings
    return Lift2DResult(
        positions=pos,
        feature_points=fp,
        sources=src,
        layout=layout,
        info=info,
        lifted=sub,
        stable=stable_names,
        notes=notes,
    )


def lift(
    ob,
    track: Track,
    neutral_index: int,
    *,
    depth="SURFACE",
    view_axis="-Y",
    up_axis=None,
    y_down=False,
    stable=None,
    mapping=None,
    feature_points=None,
    ray_cast=None,
):
    """A 2D track (pixels) as face-local 3D marker positions on ``ob``: (positions (F, M, 3), notes).

    neutral_index: the track sample (from 0) where the face is at rest. depth:
    'SURFACE' (a marker follows the neutral surface along the view axis) or 'ZERO'
    (it keeps its feature point's depth). view_axis: the direction the face looks
    along ('-Y': Blender's front view, up +Z). y_down: the pixels' y points down
    (video tools); movie clips are y up. stable: names (marker or feature-point
    names; a list or 'A, B') of markers that move only with the head, for 2D
    stabilization (None: none). mapping: marker -> feature-point names (a dict or a
    mapping document). feature_points: feature-point name -> face-local position,
    instead of the face's feature-point empties. ray_cast: a caster as
    BVHRayCaster (default: one on the face's rest mesh).

    NaN samples stay NaN (so do markers with no samples); a marker missing at the
    neutral frame gets its neutral pixel interpolated from the samples around it.
    """
    r = lift_details(
        ob,
        track,
        neutral_index,
        depth=depth,
        view_axis=view_axis,
        up_axis=up_axis,
        y_down=y_down,
        stable=stable,
        mapping=mapping,
        feature_points=feature_points,
        ray_cast=ray_cast,
    )
    return r.positions, r.notes


# ---------------------------------------------------------------- import settings


def settings(ob) -> dict:
    """The 2D import options of ``ob`` (``ob.facelbs_mapping``; defaults where it is not registered)."""
    pg = getattr(ob, "facelbs_mapping", None)
    if pg is None:
        return {"depth": "SURFACE", "view_axis": "-Y", "y_down": False, "mapping": {}, "stable": None}
    pairs = {p.marker: p.feature_point for p in pg.pairs if p.marker and p.feature_point}
    return {
        "depth": pg.depth_2d,
        "view_axis": pg.view_axis,
        "y_down": bool(pg.y_down),
        "mapping": pairs,
        "stable": pg.stable or None,
    }


def lift_for_import(ob, track: Track, neutral_index: int) -> np.ndarray:
    """lift() with ``ob``'s options (settings), for the import: its notes go onto ``track.warnings``."""
    opt = settings(ob)
    pos, notes = lift(
        ob,
        track,
        neutral_index,
        depth=opt["depth"],
        view_axis=opt["view_axis"],
        y_down=opt["y_down"],
        stable=opt["stable"],
        mapping=opt["mapping"] or None,
    )
    track.warnings = list(track.warnings) + notes
    return pos
