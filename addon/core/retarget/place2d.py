"""2D tracks onto a face mesh: where each marker's feature point is, and the lift of the pixels to 3D.

The feature point of each marker, face-local, is found in this order:
1. FEATURE_POINT: the face already has a feature point of the marker's feature-point name (through the
   mapping) or of its own name.
2. LAYOUT: the feature-point name is one of the 33-marker face layout's (sample.FACE_MARKERS_33): the
   layout's vertex on this mesh (of sample.LAYOUTS, the one the neutral pixels fit best).
3. FIT: the rest, from their neutral pixels through the similarity fitted on those placed by 1 and 2;
   with fewer than two of those, BOX: the pixels' bounding box fitted into the front of the mesh.
   Both take their depth from a ray cast onto the surface along the view axis.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..capture import mapping as core_mapping
from ..capture import sample
from ..capture.names import parse_marker_list
from ..capture.track import Track
from ..deform import meshgeom
from ..errors import FaceLBSError
from . import project2d

SOURCE_FEATURE_POINT = "FEATURE_POINT"
SOURCE_LAYOUT = "LAYOUT"
SOURCE_FIT = "FIT"
SOURCE_BOX = "BOX"
SOURCES = (SOURCE_FEATURE_POINT, SOURCE_LAYOUT, SOURCE_FIT, SOURCE_BOX)

# The front of the mesh, as sample.place_markers takes it: seen from the front and
# within this fraction of the seen depth range from the front-most point.
FRONT_DEPTH = 0.4
_SHOWN = 6


def mesh_caster(verts, tris) -> Callable:
    """A ray caster on the mesh with meshgeom's first-hit ray casting (the pure-Python default)."""
    index = meshgeom.MeshIndex(verts, tris)

    def cast(origins, directions):
        return index.ray_cast(origins, directions)

    return cast


def front_region(verts, basis) -> tuple:
    """(lo (2,), hi (2,)) of the front part of the mesh in (u, v), and the seen-vertex mask."""
    u, v, w = basis
    local = verts @ np.stack([u, v, w], axis=1)
    vis = sample.visible_from_front(local)
    d = local[:, 2]
    dmin, dmax = d[vis].min(), d[vis].max()
    face = vis & (d >= dmax - FRONT_DEPTH * (dmax - dmin))
    return local[face, :2].min(axis=0), local[face, :2].max(axis=0), vis, local


def box_similarity(neutral_2d, lo, hi) -> project2d.Sim2D:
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


def on_surface(uv, basis, verts, caster, vis, local) -> tuple:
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


def layout_positions(
    verts, view_axis, up_axis, targets, want, neutral_2d, known_idx, known_fp, basis, skip=frozenset()
) -> tuple:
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
    names,
    neutral_2d,
    *,
    targets=None,
    view_axis="-Y",
    up_axis=None,
    existing=None,
    mesh,
    caster=None,
    guessed=(),
) -> tuple:
    """Face-local feature point (M, 3) of each marker, and where each came from (SOURCES), and the layout used.

    neutral_2d (M, 2): the markers' pixels at the neutral frame, y up, all finite.
    targets: each marker's feature-point name (the mapping applied; default its own
    name). existing: feature-point name -> position of the face's feature points
    (none if None). mesh: (verts, tris) face-local; caster: a ray caster on it
    (meshgeom.ray_cast's signature; default meshgeom's, none for a mesh without faces).
    guessed: indices of markers whose neutral pixel is a guess (interpolated): they
    are placed but kept out of the fits. See the module notes for the order.
    """
    names = list(names)
    m = len(names)
    n2 = np.asarray(neutral_2d, dtype=np.float64).reshape(m, 2)
    targets = list(names) if targets is None else [t or n for t, n in zip(targets, names)]
    existing = {} if existing is None else existing
    verts, tris = mesh
    if len(verts) == 0:
        raise FaceLBSError("the face has no vertices")
    if caster is None and len(tris):
        caster = mesh_caster(verts, tris)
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
        pos, layout = layout_positions(
            verts, view_axis, up_axis, targets, want, n2, known, fp[known], basis, skip=guessed
        )
        if pos is not None:
            fp[want] = pos
            for j in want:
                src[j] = SOURCE_LAYOUT
    rest = [j for j in range(m) if not src[j]]
    if rest:
        lo, hi, vis, local = front_region(verts, basis)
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
            sim = box_similarity(n2, lo, hi)
        fp[rest], _missed = on_surface(sim.apply(n2[rest]), basis, verts, caster, vis, local)
        for j in rest:
            src[j] = how
    return fp, src, layout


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


def resolve_stable(stable, names, targets, notes) -> list:
    """Track marker names of ``stable`` (marker or feature-point names), those of the track only."""
    if not stable:
        return []
    items = parse_marker_list(stable) or []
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


def count_sources(src) -> str:
    words = {
        SOURCE_FEATURE_POINT: "from the face's feature points",
        SOURCE_LAYOUT: "placed by the face layout",
        SOURCE_FIT: "fitted from the others' neutral pixels",
        SOURCE_BOX: "placed by fitting the markers' box to the front of the mesh",
    }
    parts = [f"{src.count(k)} {words[k]}" for k in SOURCES if src.count(k)]
    return ", ".join(parts)


def _pixels(track, nf, y_down, notes, src_path):
    """(p (F, M, 2) y up, markers with samples, those patched at the neutral frame) of a 2D track."""
    m = track.n_markers
    names = list(track.names)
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
    return p, use, patched


def _stable_for_lift(stable, sub, targets, patched_names, notes):
    """The stable markers 2D stabilization may use: in the take, seen at the neutral frame, two or more."""
    stable_names = resolve_stable(stable, sub, targets, notes)
    unsure = [n for n in patched_names if n in stable_names]
    if unsure:
        # Their neutral is a guess: holding them to it would add motion, not remove it.
        notes.append(f"stable markers missing at the neutral frame, not used to stabilize: {', '.join(unsure)}")
        stable_names = [n for n in stable_names if n not in unsure]
    if stable_names and len(stable_names) < 2:
        notes.append(f"2D stabilization needs 2 or more stable markers, the take has {len(stable_names)}: off")
        stable_names = []
    return stable_names


def _check_lift(track, neutral_index, depth, view_axis, up_axis):
    src_path = track.source or None
    if track.dims != 2:
        raise FaceLBSError(f"a 2D lift needs a 2D track; this one is {track.dims}D", path=src_path)
    mode = str(depth).upper()
    if mode not in project2d.DEPTH_MODES:
        raise FaceLBSError(f"depth must be one of {', '.join(project2d.DEPTH_MODES)}, got {depth!r}")
    project2d.front_basis(view_axis, up_axis)  # a bad axis is refused before anything else
    nf = int(neutral_index)
    if not 0 <= nf < track.n_frames:
        raise FaceLBSError(f"neutral frame {nf} is outside the take (0..{track.n_frames - 1})", path=src_path)
    return mode, nf


def lift_2d(
    track: Track,
    neutral_index: int,
    mesh,
    *,
    depth="SURFACE",
    view_axis="-Y",
    up_axis=None,
    y_down=False,
    stable=None,
    mapping=None,
    existing=None,
    caster=None,
    face="the face",
) -> Lift2DResult:
    """A 2D track (pixels) as face-local 3D marker positions on the mesh (verts, tris), with what was found.

    existing: feature-point name -> face-local position of the face's feature points. caster: a ray
    caster on the mesh (default meshgeom's). face: how messages name the mesh. The other options are
    the 2D import's (see the module notes and project2d.lift_track). NaN samples stay NaN; a marker
    missing at the neutral frame gets its neutral pixel interpolated from the samples around it.
    """
    src_path = track.source or None
    mode, nf = _check_lift(track, neutral_index, depth, view_axis, up_axis)
    n, m = track.n_frames, track.n_markers
    names = list(track.names)
    notes = []
    try:
        targets = core_mapping.apply_mapping(names, mapping) if mapping else [None] * m
    except FaceLBSError as err:
        raise err.at_path(src_path) from None
    targets = [t or nm for t, nm in zip(targets, names)]
    p, use, patched = _pixels(track, nf, y_down, notes, src_path)
    verts, tris = mesh
    if len(verts) == 0:
        raise FaceLBSError(f"{face} has no vertices")
    if caster is None and len(tris):
        caster = mesh_caster(verts, tris)
    if mode == "SURFACE" and len(tris) == 0:
        notes.append(f"{face} has no faces, so 2D markers keep their feature points' depth (ZERO)")
        mode = "ZERO"
    sub = [names[j] for j in use]
    sub_targets = [targets[j] for j in use]
    fp, src, layout = place_feature_points(
        sub, p[nf, use], targets=sub_targets, view_axis=view_axis, up_axis=up_axis, existing=existing,
        mesh=(verts, tris), caster=caster, guessed=[use.index(j) for j in patched],
    )  # fmt: skip
    stable_names = _stable_for_lift(stable, sub, sub_targets, [names[j] for j in patched], notes)
    # A guessed neutral pixel would pull the face map off: such markers are lifted but not fitted.
    weights = np.array([0.0 if j in patched else 1.0 for j in use])
    tr2 = Track(
        names=sub, positions=p[:, use], rate=track.rate, first_frame=track.first_frame, units=track.units,
        source=track.source, rate_from_file=track.rate_from_file, warnings=[], format=track.format,
    )  # fmt: skip
    try:
        out, info = project2d.lift_track(
            tr2, fp, nf, view_axis=view_axis, up_axis=up_axis, y_down=False, depth=mode,
            mesh=(verts, tris) if mode == "SURFACE" else None, stable=stable_names or None, ray_cast=caster,
            map_weights=weights if weights.sum() >= 2 else None,
        )  # fmt: skip
    except FaceLBSError as err:
        raise err.at_path(src_path) from None
    pos = np.full((n, m, 3), np.nan)
    pos[:, use] = out.positions
    pos[nf, patched] = np.nan
    notes.append("2D feature points: " + count_sources(src) + (f" ({layout} layout)" if layout else ""))
    if stable_names:
        notes.append(f"2D head motion removed on {len(stable_names)} stable markers: {', '.join(stable_names)}")
    notes += out.warnings
    return Lift2DResult(pos, fp, src, layout, info, sub, stable_names, notes)
