"""The scene's FaceLBS objects of one face and its mesh arrays: the names and tags FaceLBS gives what it
makes (empties, groups, keys, actions), the marker and feature-point empties, and the rest mesh read in
bulk. Every other room of the Blender side finds the face's things through here."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import bpy
import numpy as np
from mathutils import Matrix, Vector

from ..core.deform import weights
from ..core.errors import FaceLBSError
from ..core.retarget import chain
from ..core.retarget.orient import axis_frame

ROLE = "facelbs_role"  # custom prop on objects/actions the add-on made
MARKER_PROP = "facelbs_marker"  # custom prop on empties: the marker name
ROLE_MARKER = "MARKER"
ROLE_FEATURE = "FEATURE"
ROLE_MARKER_ACTION = "MARKER_ACTION"
ROLE_KEY_ACTION = "KEY_ACTION"
ROLE_HEAD = "HEAD"
ROLE_HEAD_ACTION = "HEAD_ACTION"
TAKE_PROP = "facelbs_take"  # custom prop on a take's action: the take name
SCALES_PROP = "facelbs_scales"  # custom prop on the Key: shape-key name -> its scale s_ja
USER_TRACK = "FaceLBS: your action"  # the NLA track that holds the user's own shape-key action
HEAD_CONSTRAINT = "FaceLBS Head"

KEY_PREFIX = "FaceLBS."
FC_PREFIX = f'key_blocks["{KEY_PREFIX}'
AXES = "XYZ"
FCURVE_GROUP = "FaceLBS"
SHAPES_GROUP = "FaceLBS shapes"  # the channel group of the curves solve_shapes keys on the user's own keys
MARKER_FCURVE_GROUP = "Object Transforms"  # Blender's own group for transforms
SNAP_ELEMENTS = {"VERTEX", "FACE_NEAREST"}

# Display sizes of the empties as a fraction of the mesh's bounding-box diagonal.
MARKER_SIZE = 0.012
FEATURE_SIZE = 0.008
# Blender truncates shape-key and vertex-group names past 63 bytes; two markers
# could then share a key, so such names are refused up front.
MAX_NAME_BYTES = 63


@dataclass
class Result:
    """What an operation did: ``message`` for the report, ``warnings`` to flag."""

    message: str
    warnings: list = field(default_factory=list)
    info: dict = field(default_factory=dict)


def check_face(ob) -> None:
    if ob is None:
        raise FaceLBSError("no active object: select the face mesh")
    if ob.type != "MESH":
        raise FaceLBSError(f"{ob.name!r} is a {ob.type.lower()} object, not a mesh")
    if ob.mode == "EDIT":
        # Leaving Edit Mode writes the edit-mesh back over shape keys and groups.
        raise FaceLBSError(f"{ob.name!r} is in Edit Mode: switch to Object Mode first")


def check_track(ob) -> object:
    s = ob.facelbs
    if not s.has_track or len(s.markers) == 0:
        raise FaceLBSError(f"{ob.name!r} has no FaceLBS track: import a track first (FaceLBS panel, step 1)")
    return s


def scene_fps(scene) -> float:
    return scene.render.fps / scene.render.fps_base


def marker_names(ob) -> list:
    return [m.name for m in ob.facelbs.markers]


def mesh_connectivity(ob) -> tuple:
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


def mesh_triangles(ob) -> np.ndarray | None:
    """(T, 3) int vertex indices of the mesh's loop triangles, or None for a point cloud."""
    me = ob.data
    me.calc_loop_triangles()
    nt = len(me.loop_triangles)
    if nt == 0:
        return None
    buf = np.empty(3 * nt, dtype=np.int32)
    me.loop_triangles.foreach_get("vertices", buf)
    return buf.reshape(nt, 3).astype(np.int64)


def empties_of_role(ob, role) -> dict:
    """marker name -> the add-on's empty of that role parented to ``ob``."""
    return {c[MARKER_PROP]: c for c in ob.children if c.get(ROLE) == role and MARKER_PROP in c}


def marker_empties(ob) -> dict:
    return empties_of_role(ob, ROLE_MARKER)


def feature_points(ob) -> dict:
    return empties_of_role(ob, ROLE_FEATURE)


def remove_empties(objs) -> None:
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


def new_empty(ob, coll, name, role, marker, display, size) -> object:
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


def face_collection(ob, scene) -> object:
    s = ob.facelbs
    coll = s.collection
    if coll is None:
        coll = bpy.data.collections.new(f"FaceLBS {ob.name}")
        coll[ROLE] = "COLLECTION"
        s.collection = coll
    if coll != scene.collection and coll not in scene.collection.children_recursive:
        scene.collection.children.link(coll)
    return coll


def local_positions(ob, objs) -> np.ndarray:
    """Face-local positions of objects, from their current world matrices."""
    # A just-moved empty's matrix_world is stale until the depsgraph runs.
    bpy.context.view_layer.update()
    inv = ob.matrix_world.inverted_safe()
    out = np.array([tuple(inv @ o.matrix_world.translation) for o in objs], dtype=np.float64)
    return out.reshape(-1, 3)


def place(ob, o, local) -> None:
    mw = o.matrix_world.copy()
    mw.translation = ob.matrix_world @ Vector(tuple(local))
    o.matrix_world = mw


def cover_frames(scene, last_frame) -> str:
    """Extend the scene's end frame to the take; never shrink the user's range."""
    end = int(math.ceil(last_frame - 1e-6))
    if scene.frame_end < end:
        old = scene.frame_end
        scene.frame_end = end
        return f"scene end frame extended from {old} to {end} to cover the take"
    return ""


def bbox_diagonal(verts) -> float:
    if len(verts) == 0:
        return 1.0
    d = float(np.linalg.norm(np.ptp(verts, axis=0)))
    return d if d > 0 else 1.0


def all_group_names(markers) -> list:
    out = []
    for m in markers:
        out += weights.group_names(m, "PAPER_AXIS") + weights.group_names(m, "LINEAR")
    return out


def key_name(marker, axis) -> str:
    return f"{KEY_PREFIX}{marker}.{AXES[axis]}"


def key_path(name) -> str:
    return f'key_blocks["{bpy.utils.escape_identifier(name)}"].value'


def is_own_fcurve(fc) -> bool:
    return fc.data_path.startswith(FC_PREFIX)


def only_user_is(id_data, owner) -> bool:
    # ID.users is not a reliable "who else" count (undo and the depsgraph can
    # hold extra references); the user map says which IDs really use it.
    users = bpy.data.user_map(subset=[id_data]).get(id_data, set())
    return all(u == owner for u in users)


def action_is_empty(action) -> bool:
    return all(len(bag.fcurves) == 0 for layer in action.layers for strip in layer.strips for bag in strip.channelbags)


def check_marker_names(names, path) -> None:
    seen = set()
    for m in names:
        if not str(m).strip():
            raise FaceLBSError("a marker has an empty name", path=path)
        if m in seen:
            raise FaceLBSError("the marker name appears twice in the track", path=path, marker=m)
        seen.add(m)
        longest = max(key_name(m, 0), weights.group_names(m, "PAPER_AXIS")[0], key=lambda s: len(s.encode()))
        if len(longest.encode()) > MAX_NAME_BYTES:
            raise FaceLBSError(
                f"the marker name is too long for Blender: {longest!r} would exceed {MAX_NAME_BYTES} bytes",
                path=path,
                marker=m,
            )


def mesh_frames(ob, mesh_up="AUTO") -> list:
    """The (up, front) axes of the face in its mesh coordinates to try, most likely first (chain.mesh_frames
    with the object's world rotation)."""
    rot = np.array(ob.matrix_world.to_quaternion().to_matrix(), dtype=np.float64)
    return chain.mesh_frames(rot, mesh_up)


def face_up(ob) -> np.ndarray:
    """(3,) the face's up direction in its mesh coordinates: as the alignment found it, else the first
    guess of mesh_frames (the frame that shows it upright in Blender's front view)."""
    return axis_frame(ob.facelbs.face_up or mesh_frames(ob)[0][0])[:, 1]
