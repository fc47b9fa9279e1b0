"""Takes: each bake is its own action FaceLBS.<take> on the face's Key (tagged, one slot); the active take IS
the Key's active action. A shape-key action the user had is moved once into an NLA track below it and
keeps playing; clear puts it back. The shape keys are shared by all takes, with common per-key scales
(SCALES_PROP on the Key): when a bake raises one, the other takes' curves are divided by the same factor,
so switching takes needs no re-bake."""

from __future__ import annotations

import math

import bpy
import numpy as np
from bpy_extras import anim_utils

from ..core.errors import FaceLBSError
from . import anim
from .faceobjects import (
    KEY_PREFIX,
    ROLE,
    ROLE_KEY_ACTION,
    SCALES_PROP,
    SHAPES_GROUP,
    TAKE_PROP,
    USER_TRACK,
    Result,
    check_face,
    is_own_fcurve,
    key_path,
)


def fcurve_abs_max(fc) -> float:
    n = len(fc.keyframe_points)
    if n == 0:
        return 0.0
    co = np.empty(2 * n, dtype=np.float32)
    fc.keyframe_points.foreach_get("co", co)
    return float(np.abs(co[1::2]).max())


def scale_fcurve(fc, factor) -> None:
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


def take_slot(action, create_for=None) -> object:
    """The action's slot for a Key (created for ``create_for`` if missing), or None."""
    slot = next((sl for sl in action.slots if sl.target_id_type in ("KEY", "UNSPECIFIED")), None)
    if slot is None and create_for is not None:
        slot = action.slots.new(id_type="KEY", name=create_for.name)
    return slot


def take_channelbag(action) -> object:
    if action is None:
        return None
    slot = take_slot(action)
    return anim_utils.action_get_channelbag_for_slot(action, slot) if slot is not None else None


def is_solved_curve(fc) -> bool:
    """A curve solve_shapes keyed on one of the user's own keys."""
    return fc.group is not None and fc.group.name == SHAPES_GROUP


def solved_keys(bags) -> set:
    """Names of the user's keys that solve_shapes keys in any of the channelbags."""
    head, tail = len('key_blocks["'), len('"].value')
    return {fc.data_path[head:-tail] for b in bags for fc in b.fcurves if is_solved_curve(fc)}


def rest_unkeyed(key, names) -> None:
    """Put the named keys that no curve of the playing action drives back at 0: a key with no curve keeps
    the value the last frame left on it (another take's, or a curve just removed)."""
    bag = anim.channelbag(key)
    driven = {fc.data_path for fc in bag.fcurves} if bag is not None else set()
    for name in names:
        kb = key.key_blocks.get(name)
        if kb is not None and kb != key.reference_key and key_path(name) not in driven:
            kb.value = 0.0


def keys_used(key, bags) -> set:
    """Names of the add-on's shape keys that have a curve in any of the channelbags."""
    paths = {key_path(kb.name): kb.name for kb in key.key_blocks if kb.name.startswith(KEY_PREFIX)}
    return {paths[fc.data_path] for bag in bags for fc in bag.fcurves if fc.data_path in paths}


def is_take_action(action) -> bool:
    return action is not None and action.get(ROLE) == ROLE_KEY_ACTION


def find_take(ob, take) -> int:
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


def ensure_take(ob, key, take) -> object:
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
        if is_take_action(cur) and TAKE_PROP not in cur and not any(t.action == cur for t in s.takes):
            act = cur  # a file baked before takes existed: its action becomes this take's
        else:
            act = bpy.data.actions.new(f"FaceLBS.{take}")
        act[ROLE] = ROLE_KEY_ACTION
        act[TAKE_PROP] = take
        item.action = act
    take_slot(act, create_for=key)
    return item


def assign_take(key, action) -> None:
    adt = key.animation_data or key.animation_data_create()
    if adt.action != action:
        adt.action = action
    adt.action_slot = take_slot(action, create_for=key)
    # The take's channels are its own: it replaces nothing the user's strip animates.
    adt.action_blend_type = "REPLACE"
    adt.action_influence = 1.0
    # A key this take has no curve for would keep the value the previous take left on it: FaceLBS's, and
    # the user's keys another take solved onto.
    others = [take_channelbag(a) for a in bpy.data.actions if is_take_action(a) and a != action]
    names = [kb.name for kb in key.key_blocks if kb.name.startswith(KEY_PREFIX)]
    rest_unkeyed(key, names + sorted(solved_keys([b for b in others if b is not None])))


def push_user_action(ob, key) -> str:
    """Move the user's own assigned shape-key action into an NLA track (it keeps playing)."""
    adt = key.animation_data
    ua = adt.action if adt is not None else None
    if ua is None or is_take_action(ua):
        return ""
    # A file baked before takes existed has the add-on's curves in the user's action: take them out.
    anim.remove_fcurves(key, is_own_fcurve)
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


def restore_user_action(ob, key) -> None:
    """Undo push_user_action: the user's action active again, our NLA track gone."""
    s = ob.facelbs
    ua = s.user_action
    adt = key.animation_data
    if ua is None or adt is None:
        return
    if adt.action is not None and not is_take_action(adt.action):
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
    check_face(ob)
    s = ob.facelbs
    i = find_take(ob, take)
    if i < 0:
        known = ", ".join(t.name for t in s.takes) or "none baked yet"
        raise FaceLBSError(f"{ob.name!r} has no take {take!r} (takes: {known})")
    item = s.takes[i]
    key = ob.data.shape_keys
    if item.action is None or key is None:
        raise FaceLBSError(f"take {take!r} of {ob.name!r} has lost its action: re-import and bake it")
    pushed = push_user_action(ob, key)
    assign_take(key, item.action)
    s.take_index = i
    s.n_keys = item.n_keys
    s.bake_frame_start, s.bake_frame_end = item.frame_start, item.frame_end
    ob.data.update()
    msg = f"Take {take!r} active (action {item.action.name!r}, frames {item.frame_start:g}-{item.frame_end:g})"
    return Result(msg + (f"; {pushed}" if pushed else ""))


def remove_take_action(key, act) -> int:
    """Remove a take's action and any NLA strip on the Key playing it; its curve count."""
    bag = take_channelbag(act)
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
    check_face(ob)
    s = ob.facelbs
    i = find_take(ob, take)
    if i < 0:
        raise FaceLBSError(f"{ob.name!r} has no take {take!r}")
    key = ob.data.shape_keys
    act = s.takes[i].action
    was_active = active_take(ob) == take
    n = remove_take_action(key, act) if act is not None else 0
    s.takes.remove(i)
    msg = f"Removed take {take!r} ({n} curves)"
    if key is not None:
        # Keys no remaining take animates.
        bags = [b for b in (take_channelbag(t.action) for t in s.takes) if b is not None]
        used = keys_used(key, bags)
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
                restore_user_action(ob, key)
                s.n_keys = 0
    s.take_index = min(s.take_index, max(len(s.takes) - 1, 0))
    ob.data.update()
    return Result(msg)
