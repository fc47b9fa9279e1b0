"""Vertex groups written and read in bulk.

Blender has no foreach_set/foreach_get for vertex-group weights, and a Python
loop over vertices is far too slow on real meshes. Writing goes through a float
point attribute converted by Blender's own ``geometry.attribute_convert``;
reading through float attributes that Geometry Nodes store from the groups on a
throw-away copy of the mesh. Both are exact in float32.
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


# Groups read per evaluation of the reader: more per pass costs more per group (measured at 100k vertices).
_READ_CHUNK = 8


def _reader_tree(n):
    """A Geometry Nodes tree that stores n named float attributes (fl0..) from n Named Attribute nodes,
    whose names the caller sets; returns (tree, the Named Attribute nodes)."""
    nt = bpy.data.node_groups.new(_TMP_PREFIX + "reader", "GeometryNodeTree")
    nt.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    nt.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    last = nt.nodes.new("NodeGroupInput").outputs[0]
    sources = []
    for i in range(n):
        src = nt.nodes.new("GeometryNodeInputNamedAttribute")
        src.data_type = "FLOAT"
        store = nt.nodes.new("GeometryNodeStoreNamedAttribute")
        store.data_type, store.domain = "FLOAT", "POINT"
        store.inputs["Name"].default_value = f"fl{i}"
        nt.links.new(last, store.inputs["Geometry"])
        nt.links.new(src.outputs["Attribute"], store.inputs["Value"])
        last = store.outputs[0]
        sources.append(src)
    nt.links.new(last, nt.nodes.new("NodeGroupOutput").inputs[0])
    return nt, sources


def read_groups(ob, names) -> np.ndarray:
    """(n_verts, len(names)) float32 weights, exact; a missing group reads as zeros.

    Geometry Nodes turn the groups into float attributes on a copy of the mesh without its shape keys
    (new_from_object shares the arrays, so the copy is free), evaluated in a scratch scene of its own:
    neither the face's keys nor the rest of the user's scene are evaluated for it. Reading one group
    of a baked 100k-vertex face costs milliseconds; a copy with the keys cost a tenth of a second.
    """
    names = list(names)
    nv = len(ob.data.vertices)
    out = np.zeros((nv, len(names)), dtype=np.float32)
    present = [(i, n) for i, n in enumerate(names) if n in ob.vertex_groups]
    if not present or nv == 0:
        return out
    k = min(_READ_CHUNK, len(present))
    nt, sources = _reader_tree(k)
    scene = bpy.data.scenes.new(_TMP_PREFIX + "reader")
    me = bpy.data.meshes.new_from_object(ob, preserve_all_data_layers=True)
    tmp = bpy.data.objects.new(_TMP_PREFIX + "reader", me)
    try:
        tmp.modifiers.new("read", "NODES").node_group = nt
        scene.collection.objects.link(tmp)
        buf = np.empty(nv, dtype=np.float32)
        for s in range(0, len(present), k):
            part = present[s : s + k]
            for a, src in enumerate(sources):
                src.inputs["Name"].default_value = part[a][1] if a < len(part) else ""
            with bpy.context.temp_override(scene=scene, view_layer=scene.view_layers[0]):
                depsgraph = bpy.context.evaluated_depsgraph_get()
            attrs = tmp.evaluated_get(depsgraph).data.attributes
            for a, (i, _n) in enumerate(part):
                attrs[f"fl{a}"].data.foreach_get("value", buf)
                out[:, i] = buf
    finally:
        bpy.data.objects.remove(tmp)
        bpy.data.meshes.remove(me)
        bpy.data.node_groups.remove(nt)
        bpy.data.scenes.remove(scene)
    return out
