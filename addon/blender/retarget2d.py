"""2D (image) tracks onto a Blender face: the face's mesh, its feature points and ray casting for the lift.

The lift itself (feature points from the face, the layout or a fit; the similarity onto the front
plane; depth from the surface) is core (``retarget.place2d``, ``retarget.project2d``). This room gives
it the face: its rest mesh, its feature-point empties and ``BVHRayCaster``, Blender's BVHTree, a
Python call per ray but C inside (50,000 rays on a 53k-triangle head: ~0.13 s, plus ~0.07 s to build
the tree), about three times faster than core meshgeom. Options come from the call or, for an
import, from ``Object.facelbs_mapping`` (mapping_ui): depth, view axis, y down, pairs, stable markers.
"""

from __future__ import annotations

import math

import numpy as np
from mathutils import Vector
from mathutils.bvhtree import BVHTree

from ..core.errors import FaceLBSError
from ..core.retarget import place2d, project2d
from ..core.retarget.place2d import (
    SOURCE_BOX,
    SOURCE_FEATURE_POINT,
    SOURCE_FIT,
    SOURCE_LAYOUT,
    SOURCES,
    Lift2DResult,
)
from ..core.track import Track
from . import faceobjects

__all__ = [
    "DEPTH_MODES",
    "VIEW_AXES",
    "SOURCES",
    "SOURCE_BOX",
    "SOURCE_FEATURE_POINT",
    "SOURCE_FIT",
    "SOURCE_LAYOUT",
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


def face_mesh(ob) -> tuple:
    """(rest vertices (N, 3) float64, triangles (T, 3) int64), face-local: what the feature points sit on."""
    verts = faceobjects.rest_positions(ob)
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


def existing_feature_points(ob) -> dict:
    """Feature-point name -> face-local position (3,) of the face's feature-point empties, as they are now."""
    fps = faceobjects.feature_points(ob)
    if not fps:
        return {}
    names = list(fps)
    pos = faceobjects.local_positions(ob, [fps[n] for n in names])
    return {n: pos[i] for i, n in enumerate(names)}


def place_feature_points(
    ob, names, neutral_2d, *, targets=None, view_axis="-Y", up_axis=None, existing=None, mesh=None, caster=None,
    guessed=(),
) -> tuple:  # fmt: skip
    """place2d.place_feature_points on ``ob``: (feature points (M, 3), their SOURCES, the layout used).

    existing defaults to the face's feature-point empties, mesh to its rest mesh, caster to a
    BVHRayCaster on it (none for a mesh without faces).
    """
    existing = existing_feature_points(ob) if existing is None else existing
    verts, tris = face_mesh(ob) if mesh is None else mesh
    if len(verts) == 0:
        raise FaceLBSError(f"{ob.name!r} has no vertices")
    if caster is None and len(tris):
        caster = BVHRayCaster(verts, tris)
    return place2d.place_feature_points(
        names, neutral_2d, targets=targets, view_axis=view_axis, up_axis=up_axis, existing=existing,
        mesh=(verts, tris), caster=caster, guessed=guessed,
    )  # fmt: skip


def lift_details(
    ob, track: Track, neutral_index: int, *, depth="SURFACE", view_axis="-Y", up_axis=None, y_down=False,
    stable=None, mapping=None, feature_points=None, ray_cast=None,
) -> Lift2DResult:  # fmt: skip
    """lift() with everything it found (see place2d.Lift2DResult)."""
    verts, tris = face_mesh(ob)
    if len(verts) == 0:
        raise FaceLBSError(f"{ob.name!r} has no vertices")
    caster = ray_cast
    if caster is None and len(tris):
        caster = BVHRayCaster(verts, tris)
    existing = existing_feature_points(ob) if feature_points is None else feature_points
    return place2d.lift_2d(
        track, neutral_index, (verts, tris), depth=depth, view_axis=view_axis, up_axis=up_axis, y_down=y_down,
        stable=stable, mapping=mapping, existing=existing, caster=caster, face=repr(ob.name),
    )  # fmt: skip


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
) -> tuple:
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
