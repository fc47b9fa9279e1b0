"""Head motion: the rigid motion the stabilization took out of a take, keyed onto an empty '<face>.HEAD'
that the face follows through a Child Of constraint (removed by clear and by the next import)."""

from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

from . import anim
from .faceobjects import HEAD_CONSTRAINT, MARKER_FCURVE_GROUP, ROLE, ROLE_HEAD, ROLE_HEAD_ACTION, remove_empties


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
        remove_empties([head])
        n += 1
    return n


def key_head_motion(ob, coll, frames, head, diag) -> object:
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
            e, "location", a, frames, mats[:, a, 3], group=MARKER_FCURVE_GROUP, default_action_name=e.name
        )
    for a in range(4):
        anim.write_fcurve(
            e, "rotation_quaternion", a, frames, q[:, a], group=MARKER_FCURVE_GROUP, default_action_name=e.name
        )
    e.animation_data.action[ROLE] = ROLE_HEAD_ACTION
    e.matrix_world = Matrix(pm.tolist())
    con = ob.constraints.new("CHILD_OF")
    con.name = HEAD_CONSTRAINT
    con.target = e
    con.inverse_matrix = Matrix(np.linalg.inv(pm).tolist())
    ob.facelbs.head_object = e
    return e
