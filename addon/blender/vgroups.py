"""Vertex groups written and read in bulk.

Blender has no foreach_set/foreach_get for vertex-group weights, and a Python
loop over vertices is far too slow on real meshes. Writing goes through a float
point attribute converted by Blender's own ``geometry.attribute_convert``;
reading lets Blender's shape-key mixer multiply unit offsets by the groups'
weights on a throw-away copy of the mesh. Both are exact in float32.
"""

from __future__ import annotations

import bpy
import numpy as np

_TMP_PREFIX = ".facelbs_tmp_"


def _attribute_convert_to_group():
    # bpy.ops.* wraps every call in two view_layer.update()s, and each re-evaluates
    # the face (all its shape keys and modifiers): seconds on a baked 100k-vertex
    # face. The conversion touches original data only, so call the operator
    # directly, with bpy.ops as the fallback should the internal module move.
    try:
        from _bpy import ops as _ops

        call = _ops.call
    except (ImportError, AttributeError):
        bpy.ops.geometry.attribute_convert(mode="VERTEX_GROUP")
        return
    call("geometry.attribute_convert", {"mode": "VERTEX_GROUP"})


def group_names(ob) -> list:
    return [g.name for g in ob.vertex_groups]


def remove_groups(ob, names) -> int:
    n = 0
    for name in names:
        g = ob.vertex_groups.get(name)
        if g is not None:
            ob.vertex_groups.remove(g)
            n += 1
    return n


def write_groups(ob, weights: dict) -> None:
    """Create or replace the named groups; weight 0 means not a member."""
    me = ob.data
    nv = len(me.vertices)
    remove_groups(ob, weights.keys())
    # By name: adding attributes reallocates them, so a reference taken now would go stale
    # (on 4.5 its name then reads as garbage bytes).
    prev_active = me.attributes.active.name if me.attributes.active is not None else None
    with bpy.context.temp_override(object=ob, active_object=ob):
        for i, (name, w) in enumerate(weights.items()):
            w = np.ascontiguousarray(w, dtype=np.float32).ravel()
            if w.shape[0] != nv:
                raise ValueError(f"group {name!r}: {w.shape[0]} weights for {nv} vertices")
            tmp = f"{_TMP_PREFIX}{i}"
            old = me.attributes.get(tmp)
            if old is not None:
                me.attributes.remove(old)
            attr = me.attributes.new(tmp, "FLOAT", "POINT")
            attr.data.foreach_set("value", np.clip(w, 0.0, 1.0))
            me.attributes.active = attr
            _attribute_convert_to_group()
            ob.vertex_groups[tmp].name = name
    if prev_active is not None and prev_active in me.attributes:
        me.attributes.active = me.attributes[prev_active]


def read_groups(ob, names) -> np.ndarray:
    """(n_verts, len(names)) float32 weights; a missing group reads as zeros."""
    names = list(names)
    me = ob.data
    nv = len(me.vertices)
    out = np.zeros((nv, len(names)), dtype=np.float32)
    present = [(i, n) for i, n in enumerate(names) if n in ob.vertex_groups]
    if not present or nv == 0:
        return out
    m2 = me.copy()
    tmp = bpy.data.objects.new(_TMP_PREFIX + "reader", m2)
    try:
        if m2.shape_keys is not None:
            # shape_key_clear would leave the copied Key behind without an owner
            # (saving the .blend then fails with "invalid 'from' pointer").
            bpy.data.batch_remove([m2.shape_keys])
        # With every vertex at the origin the mix is exactly sum_a w_a * e_a.
        m2.vertices.foreach_set("co", np.zeros(3 * nv, dtype=np.float32))
        tmp.shape_key_add(name="basis", from_mix=False)
        keys = []
        for a in range(3):
            k = tmp.shape_key_add(name=f"axis{a}", from_mix=False)
            unit = np.zeros((nv, 3), dtype=np.float32)
            unit[:, a] = 1.0
            k.points.foreach_set("co", unit.ravel())
            k.value = 1.0
            keys.append(k)
        buf = np.empty(3 * nv, dtype=np.float32)
        for s in range(0, len(present), 3):
            chunk = present[s : s + 3]
            for a, k in enumerate(keys):
                k.vertex_group = chunk[a][1] if a < len(chunk) else ""
                k.mute = a >= len(chunk)
            mix = tmp.shape_key_add(name="mix", from_mix=True)
            mix.points.foreach_get("co", buf)
            tmp.shape_key_remove(mix)
            b = buf.reshape(nv, 3)
            for a, (i, _n) in enumerate(chunk):
                out[:, i] = b[:, a]
    finally:
        bpy.data.objects.remove(tmp)
        bpy.data.meshes.remove(m2)
    return out
