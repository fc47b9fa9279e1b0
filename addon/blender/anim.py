"""F-curves through the slotted-action API, identical on Blender 4.5 and 5.0.

Blender 5.0 removed ``Action.fcurves``; curves live in a channelbag per slot.
``Action.fcurve_ensure_for_datablock`` (4.4+) creates layer, strip, slot and
channelbag as needed, so it is the one way in for writing.
"""

from __future__ import annotations

import bpy
import numpy as np
from bpy_extras import anim_utils

# Keyframe.interpolation enum values, for foreach_set (bulk writes take ints).
_INTERP = {"CONSTANT": 0, "LINEAR": 1, "BEZIER": 2}


def ensure_action(id_block, default_name: str) -> tuple:
    """The id's assigned action and slot; creates and assigns an action if there is none.

    An existing action is reused, never replaced: the user's animation on this
    datablock (shape-key values, object transforms) stays where it is.
    """
    adt = id_block.animation_data or id_block.animation_data_create()
    action = adt.action
    if action is None:
        action = bpy.data.actions.new(default_name)
        adt.action = action
    if adt.action_slot is None:
        # (bpy_extras' action_get_first_suitable_slot is 5.0 only.)
        slot = next((s for s in action.slots if s.target_id_type in (id_block.id_type, "UNSPECIFIED")), None)
        if slot is None:
            slot = action.slots.new(id_type=id_block.id_type, name=id_block.name)
        adt.action_slot = slot
    return action, adt.action_slot


def channelbag(id_block) -> object:
    """Channelbag of the id's assigned action slot, or None."""
    adt = id_block.animation_data
    if adt is None or adt.action is None or adt.action_slot is None:
        return None
    return anim_utils.action_get_channelbag_for_slot(adt.action, adt.action_slot)


def fcurves(id_block) -> list:
    bag = channelbag(id_block)
    return list(bag.fcurves) if bag is not None else []


def find_fcurve(id_block, data_path: str, index: int = 0) -> object:
    bag = channelbag(id_block)
    return bag.fcurves.find(data_path, index=index) if bag is not None else None


def write_fcurve(
    id_block,
    data_path: str,
    index: int,
    frames,
    values,
    *,
    group=None,
    default_action_name="FaceLBS",
    interpolation="LINEAR",
) -> object:
    """Replace the keys of one curve with (frames, values), in bulk."""
    action, _slot = ensure_action(id_block, default_action_name)
    fc = action.fcurve_ensure_for_datablock(id_block, data_path, index=index)
    if group and (fc.group is None or fc.group.name != group):
        # group_name= on fcurve_ensure_for_datablock is 5.0 only; groups live in the channelbag.
        bag = channelbag(id_block)
        grp = bag.groups.get(group) or bag.groups.new(group)
        fc.group = grp
    frames = np.asarray(frames, dtype=np.float32)
    values = np.asarray(values, dtype=np.float32)
    kp = fc.keyframe_points
    kp.clear()
    n = len(frames)
    if n:
        kp.add(n)
        co = np.empty(2 * n, dtype=np.float32)
        co[0::2] = frames
        co[1::2] = values
        kp.foreach_set("co", co)
        kp.foreach_set("interpolation", np.full(n, _INTERP[interpolation], dtype=np.int32))
        # Frames arrive sorted, so fc.update() (sort + handle recalculation, the
        # costliest step here) is not needed; handles on the keys keep a later
        # switch to Bezier from flinging the curve.
        if n > 1 and not np.all(np.diff(frames) > 0):
            raise ValueError("write_fcurve needs strictly increasing frames")
        kp.foreach_set("handle_left", co)
        kp.foreach_set("handle_right", co)
    return fc


def read_fcurve(id_block, data_path: str, index: int = 0) -> tuple | None:
    """(frames, values) float64 of one curve's keys, or None if it does not exist."""
    fc = find_fcurve(id_block, data_path, index)
    if fc is None:
        return None
    n = len(fc.keyframe_points)
    co = np.empty(2 * n, dtype=np.float32)
    fc.keyframe_points.foreach_get("co", co)
    return co[0::2].astype(np.float64), co[1::2].astype(np.float64)


def remove_fcurves(id_block, predicate) -> int:
    """Remove the curves of the id's assigned slot for which predicate(fcurve) holds.

    Channel groups that this emptied are removed too; groups that were already
    empty (the user's) are left alone.
    """
    bag = channelbag(id_block)
    if bag is None:
        return 0
    doomed = [fc for fc in bag.fcurves if predicate(fc)]
    touched = {fc.group.name for fc in doomed if fc.group is not None}
    for fc in doomed:
        bag.fcurves.remove(fc)
    for grp in [g for g in bag.groups if g.name in touched and len(g.channels) == 0]:
        bag.groups.remove(grp)
    return len(doomed)
