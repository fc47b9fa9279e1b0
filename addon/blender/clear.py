"""Clear: remove exactly what FaceLBS made on a face; the user's keys, groups, modifiers and animation stay."""

from __future__ import annotations

import bpy

from . import anim, vgroups
from .clusters import set_snapping
from .faceobjects import (
    KEY_PREFIX,
    ROLE,
    ROLE_KEY_ACTION,
    SCALES_PROP,
    Result,
    action_is_empty,
    all_group_names,
    check_face,
    feature_points,
    is_own_fcurve,
    marker_empties,
    marker_names,
    only_user_is,
    remove_empties,
)
from .head import remove_head_motion
from .jaw import JAW_GROUP
from .takes import remove_take_action, restore_user_action


def clear(ob, *, scene=None) -> Result:
    """Remove what FaceLBS made on ``ob``; the user's keys, groups, modifiers and animation stay."""
    check_face(ob)
    scene = scene if scene is not None else bpy.context.scene
    s = ob.facelbs
    names = marker_names(ob)
    n_keys = n_curves = 0
    key = ob.data.shape_keys
    if key is not None:
        for t in s.takes:
            if t.action is not None:
                n_curves += remove_take_action(key, t.action)
        restore_user_action(ob, key)
        # Curves of a bake made before takes existed (in the user's action or a lone FaceLBS one).
        n_curves += anim.remove_fcurves(key, is_own_fcurve)
        adt = key.animation_data
        act = adt.action if adt is not None else None
        if act is not None and act.get(ROLE) == ROLE_KEY_ACTION and action_is_empty(act) and only_user_is(act, key):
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
    n_groups = vgroups.remove_groups(ob, all_group_names(names) + [JAW_GROUP])
    objs = list(marker_empties(ob).values()) + list(feature_points(ob).values())
    n_empties = len(objs)
    remove_empties(objs)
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
