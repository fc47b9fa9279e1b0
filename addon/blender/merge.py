"""A take baked on the same face in another .blend (a batch's worker process, a farm task), brought into
this face as if it had been baked here: its action becomes one of the face's takes, its shape keys join
the face's Key at their shared scale (the largest motion any take gives a key; the curves of the takes
on the smaller one re-normalised, so each plays what it did), its key points as its bake wrote them."""

from __future__ import annotations

import os

import bpy
import numpy as np

from ..core.errors import FaceLBSError
from .bake import shared_scale
from .faceobjects import KEY_PREFIX, ROLE, ROLE_KEY_ACTION, SCALES_PROP, TAKE_PROP, Result, check_face, key_path
from .takes import assign_take, find_take, remove_take, scale_fcurve, take_channelbag

_BROUGHT = ("actions", "materials", "images", "node_groups")  # what a mesh's copy may bring along


def _load_face_data(path, mesh_name):
    """(the other file's copy of the face's mesh, {collection: the datablocks the load brought})."""
    before = {c: set(getattr(bpy.data, c)) for c in _BROUGHT}
    with bpy.data.libraries.load(os.fspath(path), link=False) as (src, dst):
        if mesh_name not in src.meshes:
            raise FaceLBSError(f"{os.fspath(path)}: no mesh {mesh_name!r} (the face) to merge a take from")
        dst.meshes = [mesh_name]
    return dst.meshes[0], {c: [d for d in getattr(bpy.data, c) if d not in before[c]] for c in _BROUGHT}


def _points(kb, n) -> np.ndarray:
    co = np.empty(3 * n, dtype=np.float32)
    kb.points.foreach_get("co", co)
    return co.reshape(n, 3)


def _join_keys(ob, key, other, bag, others) -> int:
    """The other Key's FaceLBS keys into ``key`` at the shared scales; ``bag``: the merged take's curves,
    ``others``: the face's other takes' channelbags. The number of curves re-normalised."""
    n = len(ob.data.vertices)
    scales = dict(key[SCALES_PROP].to_dict()) if SCALES_PROP in key else {}
    theirs = dict(other[SCALES_PROP].to_dict()) if SCALES_PROP in other else {}
    basis = _points(key.reference_key, n).astype(np.float64)
    renormed = 0
    for kb in other.key_blocks:
        name = kb.name
        fc = bag.fcurves.find(key_path(name), index=0)
        if not name.startswith(KEY_PREFIX) or fc is None or name not in theirs:
            continue
        s1 = float(theirs[name])
        sc, n_renormed = shared_scale(name, s1, scales, others)  # as a bake of this take here
        renormed += n_renormed
        if sc != s1:
            scale_fcurve(fc, s1 / sc)
        # The points as this take's bake wrote them, at the shared scale (a later bake writes its own).
        pts = basis + (_points(kb, n) - basis) * (sc / s1 if s1 else 0.0)
        mine = key.key_blocks.get(name) or ob.shape_key_add(name=name, from_mix=False)
        mine.points.foreach_set("co", pts.astype(np.float32).ravel())
        # Its range too: a new key's slider stops at 0, and the bake's values go below it.
        mine.slider_min, mine.slider_max = kb.slider_min, kb.slider_max
        mine.interpolation, mine.mute, mine.vertex_group = kb.interpolation, kb.mute, kb.vertex_group
        scales[name] = sc
    key[SCALES_PROP] = scales
    return renormed


def merge_take(ob, path, take) -> Result:
    """Bring take ``take`` of the same face baked in the .blend at ``path`` into ``ob`` (a take of that name
    here is replaced); it becomes the take that plays, as a bake of it here would."""
    check_face(ob)
    key = ob.data.shape_keys
    if key is None or SCALES_PROP not in key:
        raise FaceLBSError(f"{ob.name!r} has no baked take to merge {take!r} beside: bake one here first")
    mesh, loaded = _load_face_data(path, ob.data.name)
    try:
        other = mesh.shape_keys
        act = other.animation_data.action if other is not None and other.animation_data is not None else None
        if act is None or act.get(TAKE_PROP) != take:
            raise FaceLBSError(f"{os.fspath(path)}: take {take!r} is not the one its face plays")
        if find_take(ob, take) >= 0:
            remove_take(ob, take)
        s = ob.facelbs
        others = [b for b in (take_channelbag(t.action) for t in s.takes) if b is not None]
        bag = take_channelbag(act)
        renormed = _join_keys(ob, key, other, bag, others)
        other.animation_data.action = None  # the action is the face's now
        act.name = f"FaceLBS.{take}"
        act[ROLE], act[TAKE_PROP] = ROLE_KEY_ACTION, take
        item = s.takes.add()
        item.name, item.action = take, act
        names = [fc.data_path.split('"')[1] for fc in bag.fcurves if fc.data_path.startswith('key_blocks["')]
        item.frame_start, item.frame_end = (float(f) for f in act.frame_range)
        item.n_keys = len(names)
        item.n_markers = len({n[len(KEY_PREFIX) :].rsplit(".", 1)[0] for n in names})
        assign_take(key, act)
        s.take_index = len(s.takes) - 1
        s.n_keys = item.n_keys
        s.bake_frame_start, s.bake_frame_end = item.frame_start, item.frame_end
    finally:
        bpy.data.meshes.remove(mesh)
        for c, blocks in loaded.items():  # what else the copy brought (materials, the user's actions) goes
            for d in blocks:
                if not (c == "actions" and d.get(TAKE_PROP) == take and d.users):
                    getattr(bpy.data, c).remove(d)
    ob.data.update()
    msg = f"Merged take {take!r} from {os.path.basename(os.fspath(path))}: {item.n_keys} keys"
    if renormed:
        msg += f", {renormed} curves of other takes re-normalised to the shared key scales"
    return Result(msg, info={"take": take, "renormalised": renormed})
