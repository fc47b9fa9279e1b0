"""Helpers for the headless-bpy tests: faces, wide-CSV tracks, evaluated meshes."""

from __future__ import annotations

import bpy
import numpy as np

from addon.blender import vgroups

AXES = "XYZ"


def activate(ob):
    vl = bpy.context.view_layer
    for o in vl.objects:
        o.select_set(False)
    vl.objects.active = ob
    ob.select_set(True)
    return ob


def grid_verts(n=12, size=1.0):
    """Front-facing (XZ) grid with a bump in Y, like a face's front."""
    u = np.linspace(-size / 2, size / 2, n)
    x, z = np.meshgrid(u, u, indexing="xy")
    y = 0.15 * np.cos(2.0 * x) * np.cos(2.0 * z)
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)


def make_face(scene, name="Face", n=12, faces=True, verts=None, location=(0.0, 0.0, 0.0)):
    """A mesh object linked to the scene and made active; point cloud if faces=False."""
    v = grid_verts(n) if verts is None else np.asarray(verts, dtype=np.float64)
    f = []
    if faces and verts is None:
        f = [
            (r * n + c, r * n + c + 1, (r + 1) * n + c + 1, (r + 1) * n + c) for r in range(n - 1) for c in range(n - 1)
        ]
    me = bpy.data.meshes.new(name)
    me.from_pydata([tuple(p) for p in v], [], f)
    me.update()
    ob = bpy.data.objects.new(name, me)
    ob.location = location
    scene.collection.objects.link(ob)
    return activate(ob)


def make_suzanne(scene=None, name="Face"):
    """Suzanne subdivided once (2,012 vertices), active."""
    bpy.ops.mesh.primitive_monkey_add(size=2.0)
    ob = bpy.context.active_object
    ob.name = ob.data.name = name
    mod = ob.modifiers.new("Subdivision", "SUBSURF")
    mod.levels = 1
    with bpy.context.temp_override(object=ob, active_object=ob):
        bpy.ops.object.modifier_apply(modifier=mod.name)
    return activate(ob)


def write_wide_csv(path, names, positions, rate=30.0, first_frame=0):
    """Wide track CSV: Frame,Time,NAME_X,NAME_Y[,NAME_Z]; NaN becomes an empty cell."""
    p = np.asarray(positions, dtype=np.float64)
    dims = p.shape[2]
    head = ["Frame", "Time"] + [f"{m}_{AXES[a]}" for m in names for a in range(dims)]
    lines = [",".join(head)]
    for k in range(p.shape[0]):
        row = [str(first_frame + k), repr(k / rate)]
        row += ["" if np.isnan(val) else repr(float(val)) for val in p[k].ravel()]
        lines.append(",".join(row))
    path.write_text("\n".join(lines) + "\n")
    return path


def synthetic_track(rest, n_markers=5, n_frames=12, amplitude=0.05, seed=0):
    """Markers starting on chosen mesh points and moving smoothly: (names, (F, M, 3))."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(rest), size=n_markers, replace=False)
    base = rest[idx] + rng.normal(scale=0.01, size=(n_markers, 3))
    t = np.arange(n_frames)[:, None, None]
    phase = rng.uniform(0, 2 * np.pi, size=(1, n_markers, 3))
    speed = rng.uniform(0.3, 0.9, size=(1, n_markers, 3))
    pos = base[None] + amplitude * (np.sin(speed * t + phase) - np.sin(phase))
    names = [f"M{j:02d}" for j in range(n_markers)]
    return names, pos


def mesh_coords(ob) -> np.ndarray:
    me = ob.data
    buf = np.empty(3 * len(me.vertices), dtype=np.float32)
    me.vertices.foreach_get("co", buf)
    return buf.reshape(-1, 3).astype(np.float64)


def evaluated_coords(ob, frame) -> np.ndarray:
    """Vertex positions of the evaluated mesh (shape keys, modifiers) at a scene frame."""
    sc = bpy.context.scene
    whole = int(np.floor(frame))
    sc.frame_set(whole, subframe=float(frame - whole))
    dg = bpy.context.evaluated_depsgraph_get()
    me = ob.evaluated_get(dg).data
    buf = np.empty(3 * len(me.vertices), dtype=np.float32)
    me.vertices.foreach_get("co", buf)
    return buf.reshape(-1, 3).astype(np.float64)


def dense_weights_from_groups(ob, names) -> np.ndarray:
    """(n, M, 3) weights as bake must read them: FP.<m>.X/.Y/.Z per axis, else FP.<m> on all."""
    n = len(ob.data.vertices)
    out = np.zeros((n, len(names), 3))
    for j, m in enumerate(names):
        per_axis = [f"FP.{m}.{a}" for a in AXES]
        if any(g in ob.vertex_groups for g in per_axis):
            out[:, j, :] = vgroups.read_groups(ob, per_axis)
        elif f"FP.{m}" in ob.vertex_groups:
            out[:, j, :] = vgroups.read_groups(ob, [f"FP.{m}"])
    return out


def fcurve_keys(fc):
    n = len(fc.keyframe_points)
    co = np.empty(2 * n, dtype=np.float32)
    fc.keyframe_points.foreach_get("co", co)
    return co.reshape(-1, 2).astype(np.float64)


class _Layout:
    """Records what the panel draws and checks every property and operator it names."""

    def __init__(self, log):
        self._log = log

    def _child(self, *args, **kwargs):
        return _Layout(self._log)

    row = column = box = split = _child

    def label(self, text="", **kwargs):
        self._log.append(text)

    def separator(self, **kwargs):
        pass

    def prop(self, data, name, **kwargs):
        assert name in data.bl_rna.properties, name

    def prop_search(self, data, name, search_data, search_name, **kwargs):
        assert name in data.bl_rna.properties and search_name in search_data.bl_rna.properties

    def template_list(self, list_type, list_id, data, name, active_data, active_name, **kwargs):
        assert hasattr(bpy.types, list_type) and name in data.bl_rna.properties
        assert active_name in active_data.bl_rna.properties

    def operator(self, idname, **kwargs):
        mod, name = idname.split(".")
        rna = getattr(getattr(bpy.ops, mod), name).get_rna_type()
        return _OpProps(rna)


class _OpProps:
    def __init__(self, rna):
        object.__setattr__(self, "_rna", rna)

    def __setattr__(self, name, value):
        assert name in self._rna.properties, name


def draw_panel() -> list:
    """The labels FaceLBS's main panel draws for the active object (each property and operator it
    names is checked to exist)."""
    from types import SimpleNamespace

    log = []
    bpy.types.FACELBS_PT_main.draw(SimpleNamespace(layout=_Layout(log)), bpy.context)
    return log
