"""FaceLBS on a Blender face, as plain functions: the operators, the CLI and the
tests all go through here.

import_track (a file) / import_track_data (a Track) -> marker empties (keyed location) +
    feature-point empties; gaps left after clean-up are stored per marker (gap_mask)
build_clusters -> vertex groups FP.<marker>[.X/.Y/.Z] (paper fp-NN weights)
bake -> shape keys FaceLBS.<marker>.<axis> + their value F-curves in the take's own action
    "FaceLBS.<take>" on the Key (see "Takes" below)
set_take / remove_take -> switch the Key between baked takes / drop one
clear -> removes exactly what the above made

Takes. Every bake writes into the action of its take (ob.facelbs.take: the file stem or the
import's take_name), one slot for the Key, tagged facelbs_role='KEY_ACTION' and
facelbs_take=<take>, holding only the add-on's curves; the active take IS the Key's active
action (what the timeline, the Graph Editor and the glTF exporter see). A shape-key action the
user had assigned before is moved once into an NLA track (USER_TRACK) below it and keeps
playing: the channels are disjoint, so the active take (REPLACE) and the user's strip both
evaluate; clear puts it back as the active action. Each take can be pushed into the NLA by hand
like any action.
The shape keys are shared by all takes; the scale of key (marker j, axis a) is the largest
|dF_ja| over every take that has a curve for it (stored on the Key, SCALES_PROP). When a bake
raises it, the other takes' curves for that key are divided by the same factor, so their
evaluated result stays what it was (up to float32 rounding) and switching takes needs no
re-bake. A key a take does not use has no curve in that take: assigning the take (bake,
set_take) sets its value to 0. The keys' data
come from the vertex groups at bake time: rebuilding clusters and baking one take re-shapes the
keys of all of them. The marker empties hold the LAST imported take: re-baking an older take
means re-importing it first.

Every function raises FaceLBSError for anything the user can fix and returns a
Result whose message/warnings the operators report.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import bpy
import numpy as np
from bpy_extras import anim_utils
from mathutils import Matrix, Vector

from ..core import track as core_track
from ..core.capture import processing, readers
from ..core.deform import lbs, weights
from ..core.errors import FaceLBSError
from . import anim, vgroups
from .progress import Progress

ROLE = "facelbs_role"  # custom prop on objects/actions the add-on made
MARKER_PROP = "facelbs_marker"  # custom prop on empties: the marker name
ROLE_MARKER = "MARKER"
ROLE_FEATURE = "FEATURE"
ROLE_MARKER_ACTION = "MARKER_ACTION"
ROLE_KEY_ACTION = "KEY_ACTION"
TAKE_PROP = "facelbs_take"  # custom prop on a take's action: the take name
SCALES_PROP = "facelbs_scales"  # custom prop on the Key: shape-key name -> its scale s_ja
USER_TRACK = "FaceLBS: your action"  # the NLA track that holds the user's own shape-key action

KEY_PREFIX = "FaceLBS."
_FC_PREFIX = f'key_blocks["{KEY_PREFIX}'
AXES = "XYZ"
FCURVE_GROUP = "FaceLBS"
_MARKER_FCURVE_GROUP = "Object Transforms"  # Blender's own group for transforms
SNAP_ELEMENTS = {"VERTEX", "FACE_NEAREST"}

# Display sizes of the empties as a fraction of the mesh's bounding-box diagonal.
_MARKER_SIZE = 0.012
_FEATURE_SIZE = 0.008


@dataclass
class Result:
    """What an operation did: ``message`` for the report, ``warnings`` to flag."""

    message: str
    warnings: list = field(default_factory=list)
    info: dict = field(default_factory=dict)


# ---------------------------------------------------------------- helpers


def _check_face(ob):
    if ob is None:
        raise FaceLBSError("no active object: select the face mesh")
    if ob.type != "MESH":
        raise FaceLBSError(f"{ob.name!r} is a {ob.type.lower()} object, not a mesh")
    if ob.mode == "EDIT":
        # Leaving Edit Mode writes the edit-mesh back over shape keys and groups.
        raise FaceLBSError(f"{ob.name!r} is in Edit Mode: switch to Object Mode first")


def _check_track(ob):
    s = ob.facelbs
    if not s.has_track or len(s.markers) == 0:
        raise FaceLBSError(f"{ob.name!r} has no FaceLBS track: import a track first (FaceLBS panel, step 1)")
    return s


def scene_fps(scene) -> float:
    return scene.render.fps / scene.render.fps_base


def marker_names(ob) -> list:
    return [m.name for m in ob.facelbs.markers]


def mesh_connectivity(ob):
    """(edges (e, 2), triangles (t, 3) or None) of the face mesh, read in bulk.

    Triangles add the quads' diagonals to the surface graph (evener geodesic
    distances).
    """
    me = ob.data
    edges = np.empty(2 * len(me.edges), dtype=np.int32)
    me.edges.foreach_get("vertices", edges)
    # A point cloud has no surface: the core then says GEODESIC/SMOOTH need one.
    return (edges.reshape(-1, 2) if len(edges) else None), mesh_triangles(ob)


def rest_positions(ob) -> np.ndarray:
    """(n, 3) float64 rest shape: the reference shape key if any, else the vertices."""
    me = ob.data
    n = len(me.vertices)
    buf = np.empty(3 * n, dtype=np.float32)
    key = me.shape_keys
    if key is not None and key.reference_key is not None:
        key.reference_key.points.foreach_get("co", buf)
    else:
        me.vertices.foreach_get("co", buf)
    return buf.reshape(n, 3).astype(np.float64)


def _empties(ob, role) -> dict:
    """marker name -> the add-on's empty of that role parented to ``ob``."""
    return {c[MARKER_PROP]: c for c in ob.children if c.get(ROLE) == role and MARKER_PROP in c}


def marker_empties(ob) -> dict:
    return _empties(ob, ROLE_MARKER)


def feature_points(ob) -> dict:
    return _empties(ob, ROLE_FEATURE)


def _remove_empties(objs):
    """Remove the add-on's empties and their marker actions that nothing else uses."""
    actions = []
    for o in list(objs):
        act = o.animation_data.action if o.animation_data is not None else None
        if act is not None and act.get(ROLE) in (ROLE_MARKER_ACTION, ROLE_HEAD_ACTION) and act not in actions:
            actions.append(act)
        bpy.data.objects.remove(o)
    if actions:
        users = bpy.data.user_map(subset=actions)
        for act in actions:
            if not users.get(act):
                bpy.data.actions.remove(act)


def _new_empty(ob, coll, name, role, marker, display, size):
    e = bpy.data.objects.new(name, None)
    e.empty_display_type = display
    e.empty_display_size = size
    e[ROLE] = role
    e[MARKER_PROP] = marker
    coll.objects.link(e)
    e.parent = ob
    # Identity parent inverse: location is exactly the face-local position.
    e.matrix_parent_inverse = Matrix.Identity(4)
    return e


def _face_collection(ob, scene):
    s = ob.facelbs
    coll = s.collection
    if coll is None:
        coll = bpy.data.collections.new(f"FaceLBS {ob.name}")
        coll[ROLE] = "COLLECTION"
        s.collection = coll
    if coll != scene.collection and coll not in scene.collection.children_recursive:
        scene.collection.children.link(coll)
    return coll


def _local_positions(ob, objs) -> np.ndarray:
    """Face-local positions of objects, from their current world matrices."""
    # A just-moved empty's matrix_world is stale until the depsgraph runs.
    bpy.context.view_layer.update()
    inv = ob.matrix_world.inverted_safe()
    out = np.array([tuple(inv @ o.matrix_world.translation) for o in objs], dtype=np.float64)
    return out.reshape(-1, 3)


def _place(ob, o, local):
    mw = o.matrix_world.copy()
    mw.translation = ob.matrix_world @ Vector(tuple(local))
    o.matrix_world = mw


def _cover_frames(scene, last_frame) -> str:
    """Extend the scene's end frame to the take; never shrink the user's range."""
    end = int(math.ceil(last_frame - 1e-6))
    if scene.frame_end < end:
        old = scene.frame_end
        scene.frame_end = end
        return f"scene end frame extended from {old} to {end} to cover the take"
    return ""


def _bbox_diagonal(verts) -> float:
    if len(verts) == 0:
        return 1.0
    d = float(np.linalg.norm(np.ptp(verts, axis=0)))
    return d if d > 0 else 1.0


def _all_group_names(markers) -> list:
    out = []
    for m in markers:
        out += weights.group_names(m, "PAPER_AXIS") + weights.group_names(m, "LINEAR")
    return out


def _key_name(marker, axis) -> str:
    return f"{KEY_PREFIX}{marker}.{AXES[axis]}"


def _key_path(name) -> str:
    return f'key_blocks["{bpy.utils.escape_identifier(name)}"].value'


def _is_own_fcurve(fc) -> bool:
    return fc.data_path.startswith(_FC_PREFIX)


def _only_user_is(id_data, owner) -> bool:
    # ID.users is not a reliable "who else" count (undo and the depsgraph can
    # hold extra references); the user map says which IDs really use it.
    users = bpy.data.user_map(subset=[id_data]).get(id_data, set())
    return all(u == owner for u in users)


def _action_is_empty(action) -> bool:
    return all(len(bag.fcurves) == 0 for layer in action.layers for strip in layer.strips for bag in strip.channelbags)


# ---------------------------------------------------------------- import


def _align_none(local, ob):
    return local


# AUTO will fit the track to the face (retargeting, a later issue); until that
# lands it means NONE. Each mode is a function (face-local (F, M, 3), ob) -> same.
_ALIGNERS = {"NONE": _align_none, "AUTO": _align_none}


def _track_to_face_local(tr, ob, align, neutral_frame=0) -> np.ndarray:
    p = np.asarray(tr.positions, dtype=np.float64)
    if tr.dims == 2 and align != "NONE":
        # Pixels onto the face's front plane through its feature points, depth from the surface
        # (options: ob.facelbs_mapping); the notes go onto tr.warnings.
        from . import retarget2d  # lazily: it imports this module

        return retarget2d.lift_for_import(ob, tr, neutral_frame)
    if tr.dims == 2:
        # NONE: a 2D (image) track is the face's front plane as it is: x -> X, y -> Z.
        local = np.zeros(p.shape[:2] + (3,))
        local[..., 0] = p[..., 0]
        local[..., 2] = p[..., 1]
        local[np.isnan(p).any(axis=2)] = np.nan
    elif tr.dims == 3:
        local = p.copy()
        local[np.isnan(p).any(axis=2)] = np.nan
    else:
        raise FaceLBSError(f"tracks must have 2 or 3 coordinates per marker, got {tr.dims}", path=tr.source)
    return _ALIGNERS[align](local, ob)


# Blender truncates shape-key and vertex-group names past 63 bytes; two markers
# could then share a key, so such names are refused up front.
_MAX_NAME_BYTES = 63


def _check_marker_names(names, path):
    seen = set()
    for m in names:
        if not str(m).strip():
            raise FaceLBSError("a marker has an empty name", path=path)
        if m in seen:
            raise FaceLBSError("the marker name appears twice in the track", path=path, marker=m)
        seen.add(m)
        longest = max(_key_name(m, 0), weights.group_names(m, "PAPER_AXIS")[0], key=lambda s: len(s.encode()))
        if len(longest.encode()) > _MAX_NAME_BYTES:
            raise FaceLBSError(
                f"the marker name is too long for Blender: {longest!r} would exceed {_MAX_NAME_BYTES} bytes",
                path=path,
                marker=m,
            )


# ---------------------------------------------------------------- retargeting (3D tracks)

ROLE_HEAD = "HEAD"
ROLE_HEAD_ACTION = "HEAD_ACTION"
HEAD_CONSTRAINT = "FaceLBS Head"
HEAD_MOTION_MODES = ("NONE", "EMPTY")
UP_AXES = {"FILE": None, "Y": "Y", "Z": "Z"}
MESH_UPS = ("AUTO", "Z", "Y")
# The mesh's (up, front) in its own coordinates: Blender's convention (face looking along -Y, Z up), and a
# Y-up mesh looking along +Z (an OBJ/FBX read without axis conversion, or one whose object rotation does it).
_MESH_FRAMES = {"Z": ("Z", "-Y"), "Y": ("Y", "Z")}
# A Z-up fit this clean (no name check broken, median residual below this x face size) is not second-guessed.
_CLEAN_FIT = 0.02
# Stabilization whose stable set misfits more than this x face size (median over frames) is flagged.
_LOOSE_STABLE = 0.01


@dataclass
class Retarget:
    """What the 3D retargeting did: face-local marker positions for the empties and what to report."""

    positions: np.ndarray  # (F, M, 3) face-local, NaN in gaps
    neutral: np.ndarray  # (M, 3) face-local neutral of ``positions``
    feature_points: np.ndarray | None  # (M, 3) surface points (AUTO), None: nearest vertices of neutral
    head: np.ndarray | None  # (F, 4, 4) head motion in face-local space (neutral head -> frame f)
    stab: object = None  # stabilize.Stabilization or None
    fit: object = None  # align.AlignResult or None
    sim: object = None  # align.Similarity capture -> face-local
    ratios: np.ndarray | None = None  # local scale ratios (M,) or None
    stable_names: list = field(default_factory=list)
    face_size: float = 0.0  # capture units
    summary: list = field(default_factory=list)
    warnings: list = field(default_factory=list)


def _neutral_range(neutral_frame, neutral_frame_end, n, src):
    """(start, end) sample indices of the neutral pose; validated."""
    for v, what in ((neutral_frame, "neutral frame"), (neutral_frame_end, "neutral range end")):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise FaceLBSError(f"the {what} must be a whole number, not {v!r}", path=src)
    nf, ne = int(neutral_frame), int(neutral_frame_end)
    if not 0 <= nf < n:
        raise FaceLBSError(
            f"neutral frame {nf} is outside the take: it counts the imported samples from 0 "
            f"(after the frame range and resampling), 0..{n - 1}",
            path=src,
        )
    if ne < 0:
        return nf, nf
    if ne < nf:
        raise FaceLBSError(f"the neutral range {nf}-{ne} ends before it starts", path=src)
    if ne >= n:
        raise FaceLBSError(f"the neutral range end {ne} is outside the take (samples 0..{n - 1})", path=src)
    return nf, ne


def neutral_positions(p, rng, names=None) -> np.ndarray:
    """(M, 3) neutral pose over the sample range ``rng`` (start, end): averaged where seen there.

    A marker missing over the whole range gets the value linearly interpolated from the samples around
    it (as the bake reads its curve); one with no samples at all stays NaN.
    """
    from ..core.retarget import stabilize

    lo, hi = rng
    m = p.shape[1]
    out = np.full((m, 3), np.nan)
    ok = np.isfinite(p).all(axis=2)
    seen = ok[lo : hi + 1].any(axis=0)
    if seen.any():
        out[seen] = stabilize.neutral_pose(
            p[:, seen], (lo, hi) if hi > lo else lo, names=[names[j] for j in np.flatnonzero(seen)] if names else None
        )
    t = np.arange(len(p), dtype=np.float64)
    rows = np.arange(lo, hi + 1, dtype=np.float64)
    for j in np.flatnonzero(~seen & ok.any(axis=0)):  # markers, not vertices
        out[j] = [np.interp(rows, t[ok[:, j]], p[ok[:, j], j, a]).mean() for a in range(3)]
    return out


def _stable_indices(stable_markers, names, src):
    """Indices of the user's stable markers ('A, B, C' or a list), None for automatic."""
    picked = parse_marker_list(stable_markers)
    if picked is None:
        return None
    unknown = [m for m in picked if m not in names]
    if unknown:
        raise processing.unknown_names(unknown, names, "stable marker")
    return [names.index(m) for m in picked]


def mesh_triangles(ob):
    """(T, 3) int vertex indices of the mesh's loop triangles, or None for a point cloud."""
    me = ob.data
    me.calc_loop_triangles()
    nt = len(me.loop_triangles)
    if nt == 0:
        return None
    buf = np.empty(3 * nt, dtype=np.int32)
    me.loop_triangles.foreach_get("vertices", buf)
    return buf.reshape(nt, 3).astype(np.int64)


def _safe_units(units):
    from ..core.retarget import align as core_align

    try:
        core_align.unit_scale(units)
    except FaceLBSError:
        return None
    return units


def _axis_label(v):
    """'Z', '-Y', ... for a unit vector along a coordinate axis; None otherwise."""
    i = int(np.argmax(np.abs(v)))
    if abs(v[i]) < 0.999:
        return None
    return ("-" if v[i] < 0 else "") + AXES[i]


def mesh_frames(ob, mesh_up="AUTO") -> list:
    """The (up, front) axes of the face in its mesh coordinates to try, most likely first.

    AUTO: first the frame that shows the face upright in Blender's front view (world Z up, looking
    along world -Y) through the object's rotation, as an OBJ import's axis conversion leaves it; then
    Z up and Y up in the mesh's own coordinates.
    """
    if mesh_up != "AUTO":
        return [_MESH_FRAMES[mesh_up]]
    rot = np.array(ob.matrix_world.to_quaternion().to_matrix(), dtype=np.float64)
    world = (_axis_label(rot.T @ np.array([0.0, 0.0, 1.0])), _axis_label(rot.T @ np.array([0.0, -1.0, 0.0])))
    out = [world] if None not in world else []
    for f in (_MESH_FRAMES["Z"], _MESH_FRAMES["Y"]):
        if f not in out:
            out.append(f)
    return out


def _fit(neutral, rest, tris, names, units, up_axis, orientation, frames):
    """align.auto_align in the first mesh frame of ``frames`` that gives a clean fit (else the best)."""
    from ..core.deform.meshgeom import MeshIndex
    from ..core.retarget import align as core_align

    index = MeshIndex(rest, tris)
    orient = None if orientation in (None, "", "AUTO") else orientation
    best = None
    for mu, mf in frames:
        r = core_align.auto_align(
            neutral,
            rest,
            tris,
            names=names,
            units=_safe_units(units),
            up_axis=up_axis,
            mesh_units=None,
            mesh_up=mu,
            mesh_front=mf,
            orientation=orient,
            index=index,
        )
        r.mesh_frame = (mu, mf)
        if best is None or r.score < best.score:
            best = r
        clean = not any(v > 0 for v in r.penalties.values()) and np.nanmedian(r.relative_residuals) < _CLEAN_FIT
        if clean or orient is not None:
            break
    return best


def retarget_3d(
    p,
    names,
    rng,
    *,
    align="AUTO",
    stabilize=True,
    stable_markers="",
    units=None,
    up_axis=None,
    orientation="AUTO",
    mesh_frames=(("Z", "-Y"),),
    local_scale=False,
    rest=None,
    tris=None,
    first_frame=0,
    src=None,
) -> Retarget:
    """Neutral pose -> head stabilization -> alignment onto the mesh -> face-local marker positions.

    p (F, M, 3): the capture (NaN in gaps); rng: neutral (start, end) sample range. The result's
    positions are sim(stabilized) (local_scale: each marker's offset from its neutral scaled by the
    character/actor proportions around it), where sim is the fitted capture -> face similarity (AUTO)
    or the identity (NONE: coordinates already face-local). mesh_frames: the mesh's (up, front)
    axes to try (mesh_frames()).
    """
    from ..core.retarget import align as core_align
    from ..core.retarget import proportions as core_retarget
    from ..core.retarget import stabilize as core_stab

    warnings, summary = [], []
    m = p.shape[1]
    neutral0 = neutral_positions(p, rng, names)
    lo, hi = rng
    summary.append(f"neutral frame {lo}" if lo == hi else f"neutral averaged over samples {lo}-{hi}")
    ok_n = np.isfinite(neutral0).all(axis=1)
    face_size = float(np.ptp(neutral0[ok_n], axis=0).max()) if ok_n.sum() >= 2 else 0.0

    stab, stable_names, pos, neutral = None, [], p, neutral0
    user_stable = _stable_indices(stable_markers, names, src)
    if stabilize:
        if user_stable is None:
            try:
                stable = core_stab.choose_stable_markers(p, neutral0, names)
            except FaceLBSError as err:
                stable = None
                warnings.append(f"not stabilized: {err.message}")
        else:
            stable = user_stable
        if stable is not None:
            try:
                stab = core_stab.stabilize(p, neutral0, stable, names=names, first_frame=first_frame)
            except FaceLBSError as err:
                if user_stable is not None:
                    raise FaceLBSError(
                        f"cannot stabilize on the stable markers given: {err.message}", path=src, marker=err.marker
                    ) from None
                warnings.append(f"not stabilized: {err.message}")
    if stab is not None:
        stable_names = [names[k] for k in stab.stable]
        warnings.extend(stab.warnings)
        pos = stab.positions
        neutral = neutral_positions(pos, rng, names)  # refined: averaged in head coordinates
        res = stab.residual[np.isfinite(stab.residual)]
        med = float(np.median(res)) if len(res) else 0.0
        if face_size > 0 and med > _LOOSE_STABLE * face_size:
            warnings.append(
                f"the stable markers do not move as one rigid body (median misfit "
                f"{100 * med / face_size:.1f}% of the face size): stabilization may add motion; "
                f"pick the stable markers by hand or turn stabilization off"
            )

    fit, sim, fps, head, ratios = None, None, None, None, None
    if align == "AUTO":
        try:
            fit = _fit(neutral, rest, tris, names, units, up_axis, orientation, mesh_frames)
        except FaceLBSError as err:
            raise FaceLBSError(
                f"automatic alignment: {err.message} (Align: None uses the track's coordinates as the face's own)",
                path=src,
                marker=err.marker,
            ) from None
        sim = fit.sim
        warnings.extend(fit.warnings)
        fps = fit.closest
    else:
        sim = core_align.Similarity.identity()
    aligned = sim.apply(pos)
    neutral_l = sim.apply(neutral)
    if local_scale:
        fp_ref = fps
        if fp_ref is None:  # NONE: the feature points will be the nearest vertices
            fp_ref = np.full((m, 3), np.nan)
            if ok_n.any():
                fp_ref[ok_n] = rest[weights.nearest_vertices(rest, neutral_l[ok_n])]
        notes = []
        ratios = core_retarget.local_scale_ratios(neutral, fp_ref, sim.s, names=names, notes=notes)
        warnings.extend(notes)
        aligned = neutral_l[None] + ratios[None, :, None] * (aligned - neutral_l[None])
    if stab is not None:
        head = core_stab.head_motion(stab, to_mesh=sim if align == "AUTO" else None)
    return Retarget(
        positions=aligned,
        neutral=neutral_l,
        feature_points=fps,
        head=head,
        stab=stab,
        fit=fit,
        sim=sim,
        ratios=ratios,
        stable_names=stable_names,
        face_size=face_size,
        summary=summary,
        warnings=warnings,
    )


def _check_retarget_options(head_motion, up_axis, mesh_up, orientation, gain):
    from ..core.retarget import align as core_align

    _pick(head_motion, HEAD_MOTION_MODES, "head motion")
    _pick(up_axis, tuple(UP_AXES), "up axis")
    _pick(mesh_up, MESH_UPS, "mesh up axis")
    if orientation not in (None, "", "AUTO"):
        core_align.parse_orientation(orientation, core_align.axis_frame("Z", "-Y"))  # says what is wrong
    try:
        g = float(gain)
    except (TypeError, ValueError):
        raise FaceLBSError(f"the gain must be a number, not {gain!r}") from None
    if not (math.isfinite(g) and g >= 0):
        raise FaceLBSError(f"the gain must be a number >= 0, not {g:g}")


def _pct(x) -> str:
    return f"{100 * x:.2f}%"


def _store_retarget(s, rt, units):
    """The retargeting report on ob.facelbs (take) and its marker items."""
    s.stabilized = s.aligned = s.local_scale = False
    s.stable_markers = s.stabilize_summary = s.align_summary = s.align_orientation = ""
    s.stable_residual_median = s.stable_residual_max = 0.0
    s.n_flagged = 0
    s.align_scale = 1.0
    s.align_face_size = 0.0
    s.align_residual_median = s.align_residual_max = 0.0
    s.align_matrix = tuple(float(i % 5 == 0) for i in range(16))
    for item in s.markers:
        item.residual, item.stable, item.scale_ratio = 0.0, False, 1.0
    if rt is None:
        return
    scale = float(rt.sim.s)
    size = rt.face_size
    if rt.stab is not None:
        st = rt.stab
        res = st.residual[np.isfinite(st.residual)]
        med, worst = (float(np.median(res)), float(res.max())) if len(res) else (0.0, 0.0)
        s.stabilized = True
        s.stable_markers = ", ".join(rt.stable_names)
        s.stable_residual_median, s.stable_residual_max = med * scale, worst * scale
        s.n_flagged = int(st.flagged.sum())
        u = "" if units in ("unknown", "", None) else f" {units}"
        rel = f" ({_pct(med / size)} / {_pct(worst / size)} of the face size)" if size > 0 else ""
        text = f"stabilized on {len(rt.stable_names)} markers: misfit median {med:.3g}{u}, max {worst:.3g}{u}{rel}"
        if s.n_flagged:
            text += f", {s.n_flagged} frames flagged"
        s.stabilize_summary = text
        for k in st.stable:
            s.markers[k].stable = True
    if rt.fit is not None:
        fit = rt.fit
        rel = fit.relative_residuals[np.isfinite(fit.residuals)]
        s.aligned = True
        s.align_orientation = fit.orientation_used
        s.align_scale = scale
        s.align_face_size = float(fit.face_size)
        s.align_residual_median = float(100 * np.median(rel)) if len(rel) else 0.0
        s.align_residual_max = float(100 * rel.max()) if len(rel) else 0.0
        text = fit.summary()
        mu, mf = getattr(fit, "mesh_frame", ("Z", "-Y"))
        if (mu, mf) != ("Z", "-Y"):
            text += f", mesh {mu} up looking along {mf}"
        s.align_summary = text
        for j, r in enumerate(fit.residuals):
            s.markers[j].residual = float(r) if np.isfinite(r) else 0.0
    s.align_matrix = tuple(float(v) for v in rt.sim.matrix().ravel())
    if rt.ratios is not None:
        s.local_scale = True
        for j, r in enumerate(rt.ratios):
            s.markers[j].scale_ratio = float(r)


def _head_empty_matrices(ob, head) -> np.ndarray:
    """(F, 4, 4) world matrices of the head empty: W0 H(f) W0^-1 P, P = the face's rest location and rotation.

    With the face a Child Of the empty (inverse P^-1), the face's world matrix is W0 H(f): its
    face-local head motion, and exactly its rest pose where H is the identity.
    """
    w0 = np.array(ob.matrix_world, dtype=np.float64)
    loc, rot, _scale = ob.matrix_world.decompose()
    pm = np.array(Matrix.LocRotScale(loc, rot, None), dtype=np.float64)
    return w0[None] @ head @ np.linalg.inv(w0)[None] @ pm[None], pm


def remove_head_motion(ob) -> int:
    """Remove the head-motion empty (and its action) and the face's Child Of constraint on it."""
    s = ob.facelbs
    n = 0
    head = s.head_object
    for con in list(ob.constraints):
        if (
            con.type == "CHILD_OF"
            and con.name.startswith(HEAD_CONSTRAINT)
            and (con.target is None or con.target == head or con.target.get(ROLE) == ROLE_HEAD)
        ):
            ob.constraints.remove(con)
            n += 1
    if head is not None:
        s.head_object = None
        _remove_empties([head])
        n += 1
    return n


def _key_head_motion(ob, coll, frames, head, diag):
    """The '<face>.HEAD' empty keyed with the head motion and the face's Child Of constraint on it."""
    from scipy.spatial.transform import Rotation

    mats, pm = _head_empty_matrices(ob, head)
    e = bpy.data.objects.new(f"{ob.name}.HEAD", None)
    e.empty_display_type = "ARROWS"
    e.empty_display_size = 0.1 * diag
    e[ROLE] = ROLE_HEAD
    coll.objects.link(e)
    e.rotation_mode = "QUATERNION"
    lin = mats[:, :3, :3]
    # Non-uniform face scale shears W0 H W0^-1; its closest rotation is what an empty can carry.
    u, _sv, vt = np.linalg.svd(lin)
    rot = u @ vt
    q = Rotation.from_matrix(rot).as_quat()[:, [3, 0, 1, 2]]  # (w, x, y, z)
    # One hemisphere from key to key, so linear interpolation never swings the long way round.
    flips = np.concatenate(([1.0], np.sign(np.einsum("fi,fi->f", q[1:], q[:-1]))))
    flips[flips == 0] = 1.0
    q = q * np.cumprod(flips)[:, None]
    for a in range(3):
        anim.write_fcurve(
            e, "location", a, frames, mats[:, a, 3], group=_MARKER_FCURVE_GROUP, default_action_name=e.name
        )
    for a in range(4):
        anim.write_fcurve(
            e, "rotation_quaternion", a, frames, q[:, a], group=_MARKER_FCURVE_GROUP, default_action_name=e.name
        )
    e.animation_data.action[ROLE] = ROLE_HEAD_ACTION
    e.matrix_world = Matrix(pm.tolist())
    con = ob.constraints.new("CHILD_OF")
    con.name = HEAD_CONSTRAINT
    con.target = e
    con.inverse_matrix = Matrix(np.linalg.inv(pm).tolist())
    ob.facelbs.head_object = e
    return e


# Import options, by the identifiers the operator's enums use.
RATE_MODES = ("RESAMPLE", "TIME", "SET_SCENE")
_FILL_METHODS = {"PCHIP": "pchip", "CUBIC": "cubic", "LINEAR": "linear"}
_FILTER_METHODS = {"BUTTERWORTH": "butterworth", "ONE_EURO": "one_euro"}
_UNITS = {"FILE": None, "M": "m", "CM": "cm", "MM": "mm", "PX": "px", "UNKNOWN": "unknown"}
_MAX_FPS = 32767  # RenderSettings.fps hard maximum
_SHOWN_MARKERS = 5  # markers named in one warning


def _pick(value, allowed, what):
    if value not in allowed:
        raise FaceLBSError(f"unknown {what} {value!r}; expected one of {', '.join(allowed)}")
    return value


def parse_marker_list(markers):
    """Names to keep from 'A, B,C' (or a list of names); None (keep all) when none is given."""
    if markers is None:
        return None
    items = markers.split(",") if isinstance(markers, str) else [str(m) for m in markers]
    names = [m.strip() for m in items if m.strip()]
    return list(dict.fromkeys(names)) or None


def scene_rate_for(rate) -> tuple:
    """(fps, fps_base) for RenderSettings playing ``rate`` frames per second.

    The nearest whole fps with fps_base = fps / rate, so 29.97 Hz (30000/1001) is 30 / 1.001, as
    Blender's own frame-rate presets write it; a base within 1e-5 of 1 or 1.001 is snapped to it
    (a file that prints 29.97 means NTSC).
    """
    rate = float(rate)
    fps = int(min(_MAX_FPS, max(1, round(rate))))
    base = fps / rate
    for nice in (1.0, 1.001):
        if abs(base - nice) <= 1e-5 * nice:
            base = nice
    return fps, base


def _frame_range(frame_range):
    """(start, end) for processing.select_frames, None for the whole take; either end may be None."""
    if frame_range is None:
        return None
    start, end = frame_range
    if start is None and end is None:
        return None
    return (None if start is None else int(start), None if end is None else int(end))


def _with_path(err: FaceLBSError, path) -> FaceLBSError:
    """The same error naming the file, for processing errors that do not know it."""
    if err.path is not None:
        return err
    return type(err)(err.message, path=path, line=err.line, column=err.column, frame=err.frame, marker=err.marker)


def _sniff_reader(path):
    try:
        with open(path, "rb") as f:
            head = f.read(readers.SNIFF_BYTES)
    except OSError:
        return None  # load_track says what is wrong with the file
    return readers.find_reader(head, path)


def import_track(
    ob,
    path,
    *,
    align="AUTO",
    neutral_frame=0,
    scene=None,
    context=None,
    fill_gaps=True,
    max_gap=10,
    fill_method="PCHIP",
    filter_jitter=False,
    cutoff_hz=10.0,
    filter_method="BUTTERWORTH",
    rate_mode="RESAMPLE",
    frame_range=None,
    frame_offset=0,
    markers=None,
    strip_prefixes=True,
    include_unlabeled=False,
    units="FILE",
    stabilize=True,
    stable_markers="",
    neutral_frame_end=-1,
    head_motion="NONE",
    up_axis="FILE",
    orientation="AUTO",
    mesh_up="AUTO",
    gain=1.0,
    local_scale=False,
    take_name="",
    **reader_options,
) -> Result:
    """Read a marker-track file, clean it up and put it on ``ob`` (import_track_data).

    The defaults are the operator's. Processing (addon.core.processing.process) runs in this order:
    strip_prefixes ('Subject:Marker' -> 'Marker') -> markers (names to keep, a list or 'A, B';
    stripped or full names; None/'' = all) -> frame_range ((start, end) in the file's frame
    numbering, inclusive, None = that end of the take) -> fill_gaps (interior gaps of at most
    max_gap capture frames, fill_method 'PCHIP'/'CUBIC'/'LINEAR') -> filter_jitter (cutoff_hz,
    'BUTTERWORTH'/'ONE_EURO'; below half the capture rate) -> rate.

    rate_mode: 'RESAMPLE' (default) resamples to the scene's fps, so there is one key per scene
    frame; 'TIME' keeps every sample, sample k on frame start + k * scene fps / capture rate;
    'SET_SCENE' sets the scene's fps to the capture rate and keys one sample per frame.
    frame_offset: scene frames added to the scene's start frame. units: 'FILE' or an override
    (a label: coordinates are not scaled). include_unlabeled: Motive CSV's 'Unlabeled' markers,
    TRC's unlabelled columns (Unlabeled1..N).
    neutral_frame indexes the PROCESSED samples from 0. reader_options go to load_track.
    take_name names the take (and its baked action FaceLBS.<take>); '' = the file stem.
    The retargeting options (stabilize ... local_scale) are import_track_data's.
    """
    _check_face(ob)
    scene = scene if scene is not None else bpy.context.scene
    _pick(align, _ALIGNERS, "alignment")
    _pick(rate_mode, RATE_MODES, "rate mode")
    _pick(fill_method, _FILL_METHODS, "gap-fill method")
    _pick(filter_method, _FILTER_METHODS, "jitter filter")
    _pick(units, _UNITS, "units")
    _check_retarget_options(head_motion, up_axis, mesh_up, orientation, gain)
    path = bpy.path.abspath(os.fspath(path))
    fps = scene_fps(scene)
    notes = []
    reader = _sniff_reader(path)
    if reader is not None and readers.takes_option(reader, "include_unlabeled"):
        reader_options["include_unlabeled"] = bool(include_unlabeled)
    elif include_unlabeled:
        notes.append("'Include Unlabeled' applies to OptiTrack Motive CSV and TRC files only: ignored")
    try:
        tr = core_track.load_track(path, default_rate=fps, units=_UNITS[units], **reader_options)
    except OSError as err:
        raise FaceLBSError(f"cannot read the track: {err.strerror or err}", path=path) from err
    if tr.n_markers == 0 or tr.n_frames == 0:
        raise FaceLBSError("the track has no samples", path=path)
    if not (np.isfinite(tr.rate) and tr.rate > 0):
        raise FaceLBSError(f"sample rate {tr.rate!r} is not a positive number", path=path)
    try:
        out, summary = processing.process(
            tr,
            fill_max_gap=int(max_gap) if fill_gaps else None,
            fill_method=_FILL_METHODS[fill_method],
            cutoff_hz=float(cutoff_hz) if filter_jitter else None,
            filter_method=_FILTER_METHODS[filter_method],
            rate=fps if rate_mode == "RESAMPLE" else None,
            frame_range=_frame_range(frame_range),
            markers=parse_marker_list(markers),
            strip_prefixes=bool(strip_prefixes),
        )
    except FaceLBSError as err:
        raise _with_path(err, path) from None
    except ImportError as err:
        # Gap filling (cubic/PCHIP), the jitter filter and downsampling use SciPy.
        raise FaceLBSError(
            f"this clean-up needs SciPy, which this Blender cannot import ({err}): use Linear "
            f"gap filling, no jitter filter and Keep Samples timing",
            path=path,
        ) from None
    out.warnings.extend(notes)
    return import_track_data(
        ob,
        out,
        align=align,
        neutral_frame=neutral_frame,
        scene=scene,
        context=context,
        frame_offset=frame_offset,
        set_scene_rate=rate_mode == "SET_SCENE",
        gap_report=summary["gap_report"],
        original=tr,
        rate_mode=rate_mode,
        stabilize=stabilize,
        stable_markers=stable_markers,
        neutral_frame_end=neutral_frame_end,
        head_motion=head_motion,
        up_axis=up_axis,
        orientation=orientation,
        mesh_up=mesh_up,
        gain=gain,
        local_scale=local_scale,
        take_name=take_name or None,
    )


def _named(items) -> str:
    shown = ", ".join(items[:_SHOWN_MARKERS])
    return shown + (f" and {len(items) - _SHOWN_MARKERS} more" if len(items) > _SHOWN_MARKERS else "")


def import_track_data(
    ob,
    track,
    *,
    align="AUTO",
    neutral_frame=0,
    take_name=None,
    scene=None,
    context=None,
    frame_start=None,
    frame_offset=0,
    set_scene_rate=False,
    gap_report=None,
    original=None,
    rate_mode=None,
    stabilize=True,
    stable_markers="",
    neutral_frame_end=-1,
    head_motion="NONE",
    up_axis="FILE",
    orientation="AUTO",
    mesh_up="AUTO",
    gain=1.0,
    local_scale=False,
) -> Result:
    """Put an in-memory Track on ``ob``: animated marker empties and feature points.

    The track is used as it is: no gap filling, filtering or resampling (import_track does those
    through addon.core.processing). Sample k is keyed on scene frame
    ``frame_start + frame_offset + k * scene fps / track.rate`` (frame_start: the scene's start
    frame if None); set_scene_rate=True first sets the scene's fps to the track's rate
    (scene_rate_for), so sample k is frame ``frame_start + frame_offset + k``.
    neutral_frame: the sample (index from 0 into ``track``) where the face is at rest.
    NaN samples are not keyed; each marker's runs of them are stored as its gaps, where the bake
    holds the marker's neutral offset (see gap_mask). gap_report: processing.fill_gaps' report,
    for the filled counts. original: the track as read (before processing) for the summary.
    take_name: names the take and its baked action (default: the file stem of track.source).

    3D tracks (retarget_3d): neutral pose (neutral_frame, or averaged over [neutral_frame,
    neutral_frame_end] unless that is -1) -> head stabilization (stabilize; on stable_markers
    'A, B, C', '' = chosen automatically) -> align='AUTO': the similarity putting the neutral markers
    onto the mesh surface (up_axis 'FILE'/'Y'/'Z': the capture's up; orientation 'AUTO' or e.g.
    'Y_UP_Z_FORWARD'; mesh_up 'AUTO'/'Z'/'Y'); feature points are the closest surface points.
    Marker empties hold sim(stabilized markers) in face-local space (local_scale: offsets scaled by
    the local proportions). head_motion='EMPTY' keys the removed head motion onto '<face>.HEAD'
    with the face its Child Of. gain is stored for the bake (ob.facelbs.gain); per-marker gains live
    on the marker items (kept by name across re-imports).

    Re-importing replaces the previous take's empties; vertex groups and a previous bake stay
    until the next build/bake replaces them.
    """
    _check_face(ob)
    scene = scene if scene is not None else bpy.context.scene
    _pick(align, _ALIGNERS, "alignment")
    src = track.source or None
    n, n_markers = track.n_frames, track.n_markers
    if n_markers == 0 or n == 0:
        raise FaceLBSError("the track has no samples", path=src)
    if not (np.isfinite(track.rate) and track.rate > 0):
        raise FaceLBSError(f"sample rate {track.rate!r} is not a positive number", path=src)
    _check_retarget_options(head_motion, up_axis, mesh_up, orientation, gain)
    nf, ne = _neutral_range(neutral_frame, neutral_frame_end, n, src)
    offset = float(frame_offset)
    if not math.isfinite(offset):
        raise FaceLBSError(f"the frame offset must be a number of frames, not {frame_offset!r}")
    _check_marker_names(track.names, src)
    local = _track_to_face_local(track, ob, align, nf)
    rest = rest_positions(ob)
    if len(rest) == 0:
        raise FaceLBSError(f"{ob.name!r} has no vertices")
    diag = _bbox_diagonal(rest)
    names = list(track.names)
    warnings = list(track.warnings)
    rt = None
    if track.dims == 3:
        up = track.up_axis if up_axis == "FILE" else UP_AXES[up_axis]
        try:
            rt = retarget_3d(
                local,
                names,
                (nf, ne),
                align=align,
                stabilize=bool(stabilize),
                stable_markers=stable_markers,
                units=track.units,
                up_axis=up,
                orientation=orientation,
                mesh_frames=mesh_frames(ob, mesh_up),
                local_scale=bool(local_scale),
                rest=rest,
                tris=mesh_triangles(ob) if align == "AUTO" else None,
                first_frame=track.first_frame,
                src=src,
            )
        except FaceLBSError as err:
            raise _with_path(err, src) from None
        local = rt.positions
        warnings.extend(rt.warnings)
        if head_motion == "EMPTY" and rt.head is None:
            warnings.append("head motion: nothing to key, the take was not stabilized")
    elif head_motion != "NONE" or local_scale:
        warnings.append("head motion and local scaling apply to 3D tracks only: ignored")
    if rt is not None and rt.head is not None and head_motion == "EMPTY":
        sc = np.array(ob.matrix_world.to_scale())
        if np.ptp(sc) > 1e-6 * np.abs(sc).max():
            warnings.append(
                f"{ob.name!r} is scaled non-uniformly: the head motion on the empty is its closest "
                f"rigid motion (apply the scale for an exact one)"
            )

    # Everything above only looked; from here on the scene and the face change.
    rate_note = ""
    if set_scene_rate:
        old = scene_fps(scene)
        fps_i, base = scene_rate_for(track.rate)
        if scene.render.fps != fps_i or not math.isclose(scene.render.fps_base, base, rel_tol=1e-7):
            scene.render.fps = fps_i
            scene.render.fps_base = base
            rate_note = f"scene frame rate set from {old:g} to {scene_fps(scene):g} fps"
        step = 1.0
    else:
        step = scene_fps(scene) / float(track.rate)
        if math.isclose(step, 1.0, rel_tol=1e-9):
            step = 1.0
    first = (scene.frame_start if frame_start is None else frame_start) + offset
    frames = first + np.arange(n, dtype=np.float64) * step
    if frames[0] < scene.frame_start:
        warnings.append(f"the take starts on frame {frames[0]:g}, before the scene's start frame {scene.frame_start}")
    gaps = np.isnan(local).any(axis=2)  # (F, M)
    unfilled = [j for j in range(n_markers) if gaps[:, j].any() and not gaps[:, j].all()]
    if unfilled:
        warnings.append(
            f"{len(unfilled)} markers have unfilled gaps, where the bake holds them at their "
            f"neutral offset: " + _named([f"{names[j]} ({100 * gaps[:, j].mean():.0f}%)" for j in unfilled])
        )
    at_rest_missing = [names[j] for j in unfilled if gaps[nf, j]]
    if at_rest_missing:
        warnings.append(
            f"{len(at_rest_missing)} markers are missing at the neutral frame {nf}; their rest "
            f"positions are interpolated from the samples around it: {_named(at_rest_missing)}"
        )

    _remove_empties(list(marker_empties(ob).values()) + list(feature_points(ob).values()))
    remove_head_motion(ob)
    coll = _face_collection(ob, scene)
    neutral = np.full((n_markers, 3), np.nan)
    # The neutral pose as bake reads it (linear between keys; averaged over a range).
    ref_neutral = rt.neutral if rt is not None else neutral_positions(local, (nf, ne))
    axes = (0, 2) if track.dims == 2 and align == "NONE" else (0, 1, 2)
    with Progress(n_markers + 1, context) as prog:
        for j, m in enumerate(names):
            e = _new_empty(ob, coll, f"{ob.name}.MK.{m}", ROLE_MARKER, m, "PLAIN_AXES", _MARKER_SIZE * diag)
            ok = ~gaps[:, j]
            if not ok.any():
                warnings.append(f"marker {m!r} has no samples in the take: it will not move anything")
                prog.step()
                continue
            for a in axes:
                anim.write_fcurve(
                    e,
                    "location",
                    a,
                    frames[ok],
                    local[ok, j, a],
                    group=_MARKER_FCURVE_GROUP,
                    default_action_name=e.name,
                )
            e.animation_data.action[ROLE] = ROLE_MARKER_ACTION
            neutral[j] = ref_neutral[j]
            e.location = neutral[j]
            prog.step()
        surface = rt.feature_points if rt is not None else None
        seen = np.flatnonzero(np.isfinite(neutral).all(axis=1))
        if surface is not None:
            seen = seen[np.isfinite(surface[seen]).all(axis=1)]
            where = surface[seen]
        else:
            where = rest[weights.nearest_vertices(rest, neutral[seen])] if len(seen) else np.zeros((0, 3))
        for j, co in zip(seen, where):
            m = names[j]
            fp = _new_empty(ob, coll, f"{ob.name}.FP.{m}", ROLE_FEATURE, m, "SPHERE", _FEATURE_SIZE * diag)
            fp.location = co
        if rt is not None and rt.head is not None and head_motion == "EMPTY":
            _key_head_motion(ob, coll, frames, rt.head, diag)
        prog.step()

    filled = gap_report.filled_per_marker if gap_report is not None else {}
    s = ob.facelbs
    old_gains = {m.name: m.gain for m in s.markers}
    s.has_track = True
    s.source_path = track.source
    stem = os.path.splitext(os.path.basename(track.source))[0] if track.source else ""
    s.take = take_name or stem or "take"
    s.markers.clear()
    for j, m in enumerate(names):
        item = s.markers.add()
        item.name = m
        item.gap_fraction = float(gaps[:, j].mean())
        item.filled = int(filled.get(m, 0))
        item.gain = old_gains.get(m, 1.0)
        starts, lengths = processing.runs(gaps[:, j])
        for _ in range(len(starts)):
            item.gaps.add()
        if len(starts):
            item.gaps.foreach_set("start", starts.astype(np.int32))
            item.gaps.foreach_set("length", lengths.astype(np.int32))
    s.marker_index = 0
    s.n_frames = n
    s.rate = float(track.rate)
    s.rate_from_file = bool(track.rate_from_file)
    s.source_rate = float(original.rate if original is not None else track.rate)
    s.source_frames = int(original.n_frames if original is not None else n)
    s.rate_mode = rate_mode or ("SET_SCENE" if set_scene_rate else "TIME")
    s.dims = track.dims
    s.units = track.units
    s.align = align
    s.neutral_frame = nf
    s.neutral_frame_end = ne if int(neutral_frame_end) >= 0 else -1
    s.gain = float(gain)
    _store_retarget(s, rt, track.units)
    kept = [m for m in names if old_gains.get(m, 1.0) != 1.0]
    if kept:
        warnings.append(f"per-marker gains kept from the previous import: {_named(kept)}")
    s.key_frame_start = float(frames[0])
    s.key_frame_end = float(frames[-1])
    s.frame_step = float(step)
    s.n_groups = sum(1 for g in _all_group_names(names) if g in ob.vertex_groups)

    d = processing.summarize(track, gap_report)
    text = processing.format_summary(d)
    if gap_report is not None and not d["filled"]:
        text += ", 0 samples filled"
    if s.source_rate != s.rate:
        text += f", captured at {s.source_rate:g} Hz"
    text += f", {len(warnings)} warning{'' if len(warnings) == 1 else 's'}"
    s.summary = text
    s.n_warnings = len(warnings)
    msg = f"Imported {s.take}: {text}; keys on scene frames {frames[0]:g}-{frames[-1]:g}"
    for part in (s.stabilize_summary, s.align_summary):
        if part:
            msg += f"; {part}"
    if rate_note:
        msg += f"; {rate_note}"
    extended = _cover_frames(scene, frames[-1])
    if extended:
        msg += f"; {extended}"
    return Result(
        msg,
        warnings,
        {
            "track": track,
            "frames": frames,
            "n_feature_points": int(len(seen)),
            "summary": d,
            "gaps": gaps,
            "retarget": rt,
        },
    )


# ---------------------------------------------------------------- feature points


def snap_feature_points(ob) -> Result:
    """Move every feature point onto the mesh vertex nearest its current position."""
    _check_face(ob)
    _check_track(ob)
    fps = feature_points(ob)
    if not fps:
        raise FaceLBSError(f"{ob.name!r} has no feature points: import a track first")
    rest = rest_positions(ob)
    if len(rest) == 0:
        raise FaceLBSError(f"{ob.name!r} has no vertices")
    objs = list(fps.values())
    idx = weights.nearest_vertices(rest, _local_positions(ob, objs))
    for o, vi in zip(objs, idx):
        _place(ob, o, rest[vi])
    return Result(f"Snapped {len(objs)} feature points to vertices", info={"vertices": idx})


def set_snapping(scene, settings, enable):
    """Scene snapping to vertices / nearest face while on; the user's own setting back when off."""
    ts = scene.tool_settings
    applied = settings.snap_applied
    if enable and not applied:
        settings.saved_use_snap = ts.use_snap
        settings.saved_snap_elements = ",".join(sorted(ts.snap_elements))
        ts.use_snap = True
        ts.snap_elements = SNAP_ELEMENTS
        settings.snap_applied = True
    elif not enable and applied:
        ts.use_snap = settings.saved_use_snap
        ts.snap_elements = set(filter(None, settings.saved_snap_elements.split(","))) or {"INCREMENT"}
        settings.snap_applied = False


# ---------------------------------------------------------------- clusters


def build_clusters(ob, *, method="EUCLIDEAN", falloff="PAPER_AXIS", mask_group="", context=None) -> Result:
    """fp-NN clusters around the feature points' current positions, as vertex groups."""
    _check_face(ob)
    s = _check_track(ob)
    names = marker_names(ob)
    fps = feature_points(ob)
    use = [m for m in names if m in fps]
    if not use:
        raise FaceLBSError(f"{ob.name!r} has no feature points: re-import the track")
    warnings = [f"marker {m!r} has no feature point: no cluster" for m in names if m not in fps]
    rest = rest_positions(ob)
    if len(rest) == 0:
        raise FaceLBSError(f"{ob.name!r} has no vertices")
    mask = None
    if mask_group:
        if mask_group not in ob.vertex_groups:
            raise FaceLBSError(f"mask group {mask_group!r} is not a vertex group of {ob.name!r}")
        mask = vgroups.read_groups(ob, [mask_group])[:, 0] > 0
        if not mask.any():
            raise FaceLBSError(f"mask group {mask_group!r} has no vertices with weight > 0")
    pos = _local_positions(ob, [fps[m] for m in use])
    with Progress(len(use) + 1, context) as prog:
        edges, tris = mesh_connectivity(ob) if (method == "GEODESIC" or falloff == "SMOOTH") else (None, None)
        cw = weights.build_clusters(rest, pos, falloff=falloff, method=method, mask=mask, edges=edges, tris=tris)
        prog.step()
        # Only this take's names: a user's group that merely starts with FP. stays.
        vgroups.remove_groups(ob, _all_group_names(names))
        n_groups = 0
        for j, m in enumerate(use):
            gnames = weights.group_names(m, falloff)
            vgroups.write_groups(ob, {g: cw.group_values(j, c) for c, g in enumerate(gnames)})
            n_groups += len(gnames)
            prog.step()
    for j, m in enumerate(use):
        _place(ob, fps[m], rest[cw.centroid_index[j]])

    s.cluster_method = s.built_method = method
    s.cluster_falloff = s.built_falloff = falloff
    s.cluster_mask_group = s.built_mask_group = mask_group
    s.n_groups = n_groups
    sizes = np.bincount(cw.labels[cw.labels >= 0], minlength=len(use))
    msg = (
        f"Built {len(use)} clusters ({falloff}, {n_groups} groups) over "
        f"{int((cw.labels >= 0).sum())} vertices; smallest {int(sizes.min())}, largest {int(sizes.max())}"
    )
    return Result(msg, warnings, {"clusters": cw, "markers": use})


# ---------------------------------------------------------------- bake


def bake_frames(ob) -> np.ndarray:
    """Scene frames of the take's samples (where markers and shape keys are keyed)."""
    s = ob.facelbs
    return s.key_frame_start + np.arange(s.n_frames, dtype=np.float64) * s.frame_step


def sample_markers(ob, frames=None) -> np.ndarray:
    """(F, M, 3) face-local marker positions from the marker empties' location curves.

    Reads the curves as they are now (an animator's edits count), linear
    between keys, held past the ends; an axis with no curve holds its location.
    NaN for markers whose empty is gone.
    """
    names = marker_names(ob)
    frames = bake_frames(ob) if frames is None else np.asarray(frames, dtype=np.float64)
    empties = marker_empties(ob)
    out = np.full((len(frames), len(names), 3), np.nan)
    for j, m in enumerate(names):
        e = empties.get(m)
        if e is None:
            continue
        for a in range(3):
            cur = anim.read_fcurve(e, "location", a)
            if cur is None or len(cur[0]) == 0:
                out[:, j, a] = e.location[a]
            else:
                order = np.argsort(cur[0], kind="stable")
                out[:, j, a] = np.interp(frames, cur[0][order], cur[1][order])
    return out


def _key_frames(e) -> np.ndarray:
    """Sorted frames of all keys on an empty's location curves (any axis)."""
    got = [anim.read_fcurve(e, "location", a) for a in range(3)]
    keys = [g[0] for g in got if g is not None and len(g[0])]
    return np.sort(np.concatenate(keys)) if keys else np.zeros(0)


def gap_mask(ob, frames=None) -> np.ndarray:
    """(F, M) bool at ``frames`` (the bake frames if None): True where the bake holds marker m at
    its neutral offset (dF = 0) because there is no data for it.

    The scheme, chosen to survive saving and to follow the animator's edits: the import keys a
    marker empty only on samples it has data for and stores the runs it had none for (after gap
    filling) on the marker (``ob.facelbs.markers[m].gaps``, sample indices). A stored run is a gap
    for as long as the marker's location curves have no key inside it (between the samples around
    it); once the animator keys the marker anywhere in the run, their curve is data there like any
    other. Key spacing alone is not used: thinning keys (Decimate, Clean, deleting by hand) would
    then turn smooth stretches into gaps that pop the face to rest.
    """
    s = ob.facelbs
    frames = bake_frames(ob) if frames is None else np.asarray(frames, dtype=np.float64)
    out = np.zeros((len(frames), len(s.markers)), dtype=bool)
    step = float(s.frame_step)
    half = 0.5 * abs(step)
    empties = marker_empties(ob)
    for j, item in enumerate(s.markers):
        k = len(item.gaps)
        if k == 0:
            continue
        start = np.empty(k, dtype=np.int32)
        length = np.empty(k, dtype=np.int32)
        item.gaps.foreach_get("start", start)
        item.gaps.foreach_get("length", length)
        end = start.astype(np.int64) + length - 1
        lo = s.key_frame_start + start * step - half
        hi = s.key_frame_start + end * step + half
        # Nothing before the first sample or after the last one either.
        lo[start <= 0] = -np.inf
        hi[end >= s.n_frames - 1] = np.inf
        e = empties.get(item.name)
        keys = _key_frames(e) if e is not None else np.zeros(0)
        keyed = np.zeros(k, dtype=bool)
        if len(keys):
            i = np.searchsorted(keys, lo, side="right")  # the first key after lo
            keyed = (i < len(keys)) & (keys[np.minimum(i, len(keys) - 1)] < hi)
        for a, b in zip(lo[~keyed], hi[~keyed]):
            out[(frames > a) & (frames < b), j] = True
    return out


def neutral_sample_range(ob) -> tuple:
    """(start, end) sample indices of the take's neutral pose (end == start: one sample)."""
    s = ob.facelbs
    nf, ne = s.neutral_frame, s.neutral_frame_end
    if not 0 <= nf < s.n_frames:
        raise FaceLBSError(f"neutral frame {nf} is outside the take (0..{s.n_frames - 1})")
    if ne < 0:
        return nf, nf
    if not nf <= ne < s.n_frames:
        raise FaceLBSError(
            f"the neutral range {nf}-{ne} is not inside the take (0..{s.n_frames - 1}) or ends before it starts"
        )
    return nf, ne


def marker_gains(ob) -> np.ndarray:
    """(M,) what bake multiplies each marker's motion by: the take's gain times the marker's."""
    s = ob.facelbs
    g = np.empty(len(s.markers), dtype=np.float32)
    s.markers.foreach_get("gain", g)
    return g.astype(np.float64) * float(s.gain)


def _bake_plan(ob, names):
    """[(marker index, axis, group name)] from the groups as they are now, plus warnings."""
    plan, warnings = [], []
    vg = ob.vertex_groups
    for j, m in enumerate(names):
        per_axis = weights.group_names(m, "PAPER_AXIS")
        single = weights.group_names(m, "LINEAR")[0]
        present = [g in vg for g in per_axis]
        if any(present):
            for a, g in enumerate(per_axis):
                if present[a]:
                    plan.append((j, a, g))
                else:
                    warnings.append(f"marker {m!r}: no group {g!r}, so no motion on {AXES[a]}")
        elif single in vg:
            plan += [(j, a, single) for a in range(3)]
        else:
            warnings.append(f"marker {m!r} has no FP.{m} group: it contributes nothing")
    return plan, warnings


def bake(ob, *, scene=None, context=None) -> Result:
    """Shape keys FaceLBS.<marker>.<axis> and their value curves from the current groups and marker curves."""
    _check_face(ob)
    s = _check_track(ob)
    scene = scene if scene is not None else bpy.context.scene
    names = marker_names(ob)
    nf, ne = neutral_sample_range(ob)
    gains = marker_gains(ob)
    plan, warnings = _bake_plan(ob, names)
    if not plan:
        raise FaceLBSError(
            f"no FP.* vertex groups for the markers of {s.take!r} on {ob.name!r}: "
            "build clusters first (FaceLBS panel, step 3)"
        )
    empties = marker_empties(ob)
    warnings += [f"marker {m!r} has no marker empty: it contributes nothing" for m in names if m not in empties]

    frames = bake_frames(ob)
    pos = sample_markers(ob, frames)
    with np.errstate(invalid="ignore"):
        neutral = pos[nf] if ne == nf else np.nanmean(pos[nf : ne + 1], axis=0)
    # Gains are applied here, not at import, so animators can tweak them and re-bake.
    dF = (pos - neutral[None]) * gains[None, :, None]
    # Where a marker has no data it holds its neutral offset (see gap_mask).
    held = gap_mask(ob, frames)
    dF[held] = 0.0
    dF[np.isnan(dF)] = 0.0
    scale = lbs.axis_key_scales(dF)
    # An axis a marker never moves on would give a key that is zero all take long.
    wanted = {}
    for j, a, g in plan:
        if np.any(dF[:, j, a] != 0.0):
            wanted[_key_name(names[j], a)] = (j, a, g)

    me = ob.data
    if me.shape_keys is not None and not me.shape_keys.use_relative:
        raise FaceLBSError(
            f"the shape keys of {ob.name!r} are absolute ('Relative' is off): FaceLBS needs relative shape keys"
        )
    if me.shape_keys is None:
        ob.shape_key_add(name="Basis", from_mix=False)
        s.made_basis = True
    key = me.shape_keys
    ref = key.reference_key
    take = s.take or "take"
    pushed = _push_user_action(ob, key)
    item = _ensure_take(ob, key, take)
    act = item.action
    _assign_take(key, act)
    others = [bag for bag in (_take_channelbag(t.action) for t in s.takes if t.name != take) if bag is not None]
    scales = dict(key[SCALES_PROP].to_dict()) if SCALES_PROP in key else {}
    n_rescaled = 0

    with Progress(len(wanted) + 2, context) as prog:
        # This take's curves for keys it no longer has; the keys themselves go once no take uses them.
        stale = {
            kb.name for kb in key.key_blocks if kb.name.startswith(KEY_PREFIX) and kb != ref and kb.name not in wanted
        }
        if stale:
            stale_paths = {_key_path(n) for n in stale}
            anim.remove_fcurves(key, lambda fc: fc.data_path in stale_paths)
            used = _keys_used(key, others)
            for n in stale - used:
                ob.shape_key_remove(key.key_blocks[n])
                scales.pop(n, None)
        gnames = sorted({g for (_j, _a, g) in wanted.values()})
        col = {g: i for i, g in enumerate(gnames)}
        W = vgroups.read_groups(ob, gnames) if gnames else None
        basis = rest_positions(ob).astype(np.float32)
        co = basis.copy()
        prog.step()
        for name, (j, a, g) in wanted.items():
            path = _key_path(name)
            # The common scale: the largest motion of any take on this key. Raising it divides the
            # other takes' curves by the same factor, so what they evaluate to does not change.
            old = scales.get(name)
            theirs = [fc for fc in (bag.fcurves.find(path, index=0) for bag in others) if fc is not None]
            sc = float(scale[j, a])
            if old is not None:
                for fc in theirs:
                    sc = max(sc, _fcurve_abs_max(fc) * old)
                if sc != old:
                    for fc in theirs:
                        _scale_fcurve(fc, old / sc)
                        n_rescaled += 1
            scales[name] = sc
            kb = key.key_blocks.get(name)
            if kb is None:
                kb = ob.shape_key_add(name=name, from_mix=False)
            # Only axis a differs from the basis: offset that column, write, restore it.
            co[:, a] += W[:, col[g]] * np.float32(sc)
            kb.points.foreach_set("co", co.ravel())
            co[:, a] = basis[:, a]
            kb.relative_key = ref
            kb.vertex_group = ""
            kb.slider_min = -1.0
            kb.slider_max = 1.0
            kb.mute = False
            anim.write_fcurve(key, path, 0, frames, dF[:, j, a] / sc, group=FCURVE_GROUP, default_action_name=act.name)
            prog.step()
        key[SCALES_PROP] = scales
        prog.step()
    me.update()

    s.n_keys = len(wanted)
    s.bake_frame_start = float(frames[0])
    s.bake_frame_end = float(frames[-1])
    item.frame_start = float(frames[0])
    item.frame_end = float(frames[-1])
    item.n_markers = len(names)
    item.n_keys = len(wanted)
    s.take_index = list(s.takes).index(item)
    msg = f"Baked {len(wanted)} shape keys, frames {frames[0]:g}-{frames[-1]:g} into action {act.name!r}"
    if pushed:
        msg += f"; {pushed}"
    if n_rescaled:
        msg += f"; {n_rescaled} curves of other takes re-normalised to the shared key scales (same result)"
    n_held = int(held.any(axis=0).sum())
    if n_held:
        msg += f"; {n_held} markers held at rest in their gaps ({int(held.sum())} marker-frames)"
    extended = _cover_frames(scene, frames[-1])
    if extended:
        msg += f"; {extended}"
    if np.any(gains != 1.0):
        msg += f"; gain {s.gain:g}" + (", per-marker gains" if np.ptp(gains) > 0 else "")
    return Result(
        msg,
        warnings,
        {
            "keys": list(wanted),
            "frames": frames,
            "dF": dF,
            "scales": scale,
            "held": held,
            "gains": gains,
            "action": act,
            "key_scales": {k: scales[k] for k in wanted},
        },
    )


# ---------------------------------------------------------------- takes


def _fcurve_abs_max(fc) -> float:
    n = len(fc.keyframe_points)
    if n == 0:
        return 0.0
    co = np.empty(2 * n, dtype=np.float32)
    fc.keyframe_points.foreach_get("co", co)
    return float(np.abs(co[1::2]).max())


def _scale_fcurve(fc, factor):
    """Multiply a curve's values (keys and handles) by factor, in bulk."""
    kp = fc.keyframe_points
    n = len(kp)
    if n == 0:
        return
    buf = np.empty(2 * n, dtype=np.float32)
    for prop in ("co", "handle_left", "handle_right"):
        kp.foreach_get(prop, buf)
        buf[1::2] *= np.float32(factor)
        kp.foreach_set(prop, buf)


def _take_slot(action, create_for=None):
    """The action's slot for a Key (created for ``create_for`` if missing), or None."""
    slot = next((sl for sl in action.slots if sl.target_id_type in ("KEY", "UNSPECIFIED")), None)
    if slot is None and create_for is not None:
        slot = action.slots.new(id_type="KEY", name=create_for.name)
    return slot


def _take_channelbag(action):
    if action is None:
        return None
    slot = _take_slot(action)
    return anim_utils.action_get_channelbag_for_slot(action, slot) if slot is not None else None


def _keys_used(key, bags) -> set:
    """Names of the add-on's shape keys that have a curve in any of the channelbags."""
    paths = {_key_path(kb.name): kb.name for kb in key.key_blocks if kb.name.startswith(KEY_PREFIX)}
    return {paths[fc.data_path] for bag in bags for fc in bag.fcurves if fc.data_path in paths}


def _is_take_action(action) -> bool:
    return action is not None and action.get(ROLE) == ROLE_KEY_ACTION


def find_take(ob, take):
    """Index of the take named ``take`` in ob.facelbs.takes, or -1."""
    for i, t in enumerate(ob.facelbs.takes):
        if t.name == take:
            return i
    return -1


def active_take(ob) -> str:
    """The take whose action the face's Key plays now ('' if none)."""
    key = ob.data.shape_keys if ob.type == "MESH" else None
    adt = key.animation_data if key is not None else None
    act = adt.action if adt is not None else None
    if act is None:
        return ""
    return next((t.name for t in ob.facelbs.takes if t.action == act), "")


def _ensure_take(ob, key, take):
    """The takes item for ``take`` with a live action (created, tagged, with a slot for the Key)."""
    s = ob.facelbs
    i = find_take(ob, take)
    item = s.takes[i] if i >= 0 else None
    if item is None:
        item = s.takes.add()
        item.name = take
    act = item.action
    if act is None:
        adt = key.animation_data
        cur = adt.action if adt is not None else None
        if _is_take_action(cur) and TAKE_PROP not in cur and not any(t.action == cur for t in s.takes):
            act = cur  # a file baked before takes existed: its action becomes this take's
        else:
            act = bpy.data.actions.new(f"FaceLBS.{take}")
        act[ROLE] = ROLE_KEY_ACTION
        act[TAKE_PROP] = take
        item.action = act
    _take_slot(act, create_for=key)
    return item


def _assign_take(key, action):
    adt = key.animation_data or key.animation_data_create()
    if adt.action != action:
        adt.action = action
    adt.action_slot = _take_slot(action, create_for=key)
    # The take's channels are its own: it replaces nothing the user's strip animates.
    adt.action_blend_type = "REPLACE"
    adt.action_influence = 1.0
    # A key this take has no curve for would keep the value the previous take left on it.
    bag = _take_channelbag(action)
    used = _keys_used(key, [bag]) if bag is not None else set()
    for kb in key.key_blocks:
        if kb.name.startswith(KEY_PREFIX) and kb != key.reference_key and kb.name not in used:
            kb.value = 0.0


def _push_user_action(ob, key) -> str:
    """Move the user's own assigned shape-key action into an NLA track (it keeps playing)."""
    adt = key.animation_data
    ua = adt.action if adt is not None else None
    if ua is None or _is_take_action(ua):
        return ""
    # A file baked before takes existed has the add-on's curves in the user's action: take them out.
    anim.remove_fcurves(key, _is_own_fcurve)
    s = ob.facelbs
    us = adt.action_slot
    track = adt.nla_tracks.new()
    track.name = USER_TRACK
    start, _end = ua.frame_range
    strip = track.strips.new(ua.name, int(math.floor(start)), ua)
    if strip.frame_start != strip.action_frame_start:
        strip.frame_start_ui = strip.action_frame_start  # keep the action on its own frames
    if us is not None:
        strip.action_slot = us
    strip.blend_type = adt.action_blend_type
    s.user_action = ua
    s.user_slot = us.identifier if us is not None else ""
    s.user_track = track.name
    s.user_blend = adt.action_blend_type
    adt.action = None
    return f"your shape-key action {ua.name!r} now plays from the NLA track {track.name!r}"


def _restore_user_action(ob, key):
    """Undo _push_user_action: the user's action active again, our NLA track gone."""
    s = ob.facelbs
    ua = s.user_action
    adt = key.animation_data
    if ua is None or adt is None:
        return
    if adt.action is not None and not _is_take_action(adt.action):
        return  # the user assigned an action of their own since: both stay as they are
    track = adt.nla_tracks.get(s.user_track)
    if track is not None and len(track.strips) and all(st.action == ua for st in track.strips):
        adt.nla_tracks.remove(track)
    adt.action = ua
    slot = next((sl for sl in ua.slots if sl.identifier == s.user_slot), None)
    if slot is not None:
        adt.action_slot = slot
    if s.user_blend:
        adt.action_blend_type = s.user_blend
    s.user_action = None


def set_take(ob, take) -> Result:
    """Make ``take`` the Key's active action: the face plays that take."""
    _check_face(ob)
    s = ob.facelbs
    i = find_take(ob, take)
    if i < 0:
        known = ", ".join(t.name for t in s.takes) or "none baked yet"
        raise FaceLBSError(f"{ob.name!r} has no take {take!r} (takes: {known})")
    item = s.takes[i]
    key = ob.data.shape_keys
    if item.action is None or key is None:
        raise FaceLBSError(f"take {take!r} of {ob.name!r} has lost its action: re-import and bake it")
    pushed = _push_user_action(ob, key)
    _assign_take(key, item.action)
    s.take_index = i
    s.n_keys = item.n_keys
    s.bake_frame_start, s.bake_frame_end = item.frame_start, item.frame_end
    ob.data.update()
    msg = f"Take {take!r} active (action {item.action.name!r}, frames {item.frame_start:g}-{item.frame_end:g})"
    return Result(msg + (f"; {pushed}" if pushed else ""))


def _remove_take_action(key, act) -> int:
    """Remove a take's action and any NLA strip on the Key playing it; its curve count."""
    bag = _take_channelbag(act)
    n = len(bag.fcurves) if bag is not None else 0
    adt = key.animation_data if key is not None else None
    if adt is not None:
        if adt.action == act:
            adt.action = None
        for track in adt.nla_tracks:
            for st in [st for st in track.strips if st.action == act]:
                track.strips.remove(st)
    bpy.data.actions.remove(act)
    return n


def remove_take(ob, take) -> Result:
    """Remove one take's action (and its NLA strips); the other takes keep playing as they did."""
    _check_face(ob)
    s = ob.facelbs
    i = find_take(ob, take)
    if i < 0:
        raise FaceLBSError(f"{ob.name!r} has no take {take!r}")
    key = ob.data.shape_keys
    act = s.takes[i].action
    was_active = active_take(ob) == take
    n = _remove_take_action(key, act) if act is not None else 0
    s.takes.remove(i)
    msg = f"Removed take {take!r} ({n} curves)"
    if key is not None:
        # Keys no remaining take animates.
        bags = [b for b in (_take_channelbag(t.action) for t in s.takes) if b is not None]
        used = _keys_used(key, bags)
        scales = dict(key[SCALES_PROP].to_dict()) if SCALES_PROP in key else {}
        ref = key.reference_key
        doomed = [kb for kb in key.key_blocks if kb.name.startswith(KEY_PREFIX) and kb != ref and kb.name not in used]
        for kb in doomed:
            scales.pop(kb.name, None)
            ob.shape_key_remove(kb)
        if SCALES_PROP in key:
            key[SCALES_PROP] = scales
        if doomed:
            msg += f", {len(doomed)} shape keys no other take uses"
        if was_active:
            live = [t for t in s.takes if t.action is not None]
            if live:
                j = min(i, len(live) - 1)
                set_take(ob, live[j].name)
                msg += f"; take {live[j].name!r} active"
            else:
                _restore_user_action(ob, key)
                s.n_keys = 0
    s.take_index = min(s.take_index, max(len(s.takes) - 1, 0))
    ob.data.update()
    return Result(msg)


# ---------------------------------------------------------------- clear


def clear(ob, *, scene=None) -> Result:
    """Remove what FaceLBS made on ``ob``; the user's keys, groups, modifiers and animation stay."""
    _check_face(ob)
    scene = scene if scene is not None else bpy.context.scene
    s = ob.facelbs
    names = marker_names(ob)
    n_keys = n_curves = 0
    key = ob.data.shape_keys
    if key is not None:
        for t in s.takes:
            if t.action is not None:
                n_curves += _remove_take_action(key, t.action)
        _restore_user_action(ob, key)
        # Curves of a bake made before takes existed (in the user's action or a lone FaceLBS one).
        n_curves += anim.remove_fcurves(key, _is_own_fcurve)
        adt = key.animation_data
        act = adt.action if adt is not None else None
        if act is not None and act.get(ROLE) == ROLE_KEY_ACTION and _action_is_empty(act) and _only_user_is(act, key):
            adt.action = None
            bpy.data.actions.remove(act)
        if adt is not None and adt.action is None and not adt.drivers and not adt.nla_tracks:
            key.animation_data_clear()
        if SCALES_PROP in key:
            del key[SCALES_PROP]
        ref = key.reference_key
        for kb in [kb for kb in key.key_blocks if kb.name.startswith(KEY_PREFIX) and kb != ref]:
            ob.shape_key_remove(kb)
            n_keys += 1
        if s.made_basis and len(key.key_blocks) == 1:
            ob.shape_key_remove(key.key_blocks[0])
    n_groups = vgroups.remove_groups(ob, _all_group_names(names))
    objs = list(marker_empties(ob).values()) + list(feature_points(ob).values())
    n_empties = len(objs)
    _remove_empties(objs)
    n_head = remove_head_motion(ob)
    coll = s.collection
    if coll is not None and len(coll.all_objects) == 0 and len(coll.children) == 0:
        bpy.data.collections.remove(coll)
    if s.snap_applied:
        set_snapping(scene, s, False)
    ob.property_unset("facelbs")
    ob.data.update()
    head = ", the head motion" if n_head else ""
    return Result(
        f"Cleared FaceLBS from {ob.name!r}: {n_keys} shape keys, {n_curves} curves, "
        f"{n_groups} vertex groups, {n_empties} empties{head}"
    )
