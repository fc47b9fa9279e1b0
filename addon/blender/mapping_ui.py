"""Marker -> feature point mappings in Blender, and the 2D import options: ``Object.facelbs_mapping``.

The mapping is a list of (marker, feature point) pairs on the face, filled by
hand, guessed (facelbs.mapping_auto), or loaded from a JSON file / a shipped
preset (facelbs.mapping_load; core.mapping checks the file), and saved back
(facelbs.mapping_save).

Where it acts:
- At a 2D import (retarget2d): a marker's feature point is looked up by its
  mapped name first, so a video's 'LBrowIn' finds the face's 'Brow_L_In'.
- facelbs.mapping_apply renames the imported take to the feature-point names,
  after the import: the markers of ``ob.facelbs.markers``, the marker and
  feature-point empties (names and their ``facelbs_marker``), the marker
  actions, the vertex groups FP.<m>[.X/.Y/.Z] and the shape keys FaceLBS.<m>.<axis>
  (Blender moves their F-curves with the key). A later build/bake then uses the
  new names. The import itself keeps the file's names, so a re-import brings
  them back: apply again (the pairs are kept).
"""

from __future__ import annotations

import os

import bpy
from bpy.props import BoolProperty, CollectionProperty, EnumProperty, IntProperty, PointerProperty, StringProperty

from ..core import track as core_track
from ..core.capture import mapping as core_mapping
from ..core.errors import FaceLBSError
from . import faceobjects, pipeline
from .operators import FaceOperator, active_mesh

DEPTH_ITEMS = (
    (
        "SURFACE",
        "Surface",
        "A marker's depth follows the face's neutral surface along the view axis at its moved position "
        "(a marker sliding over the cheek follows the cheek)",
    ),
    ("ZERO", "Zero", "Markers move in the front plane only and keep their feature point's depth"),
)
VIEW_AXIS_ITEMS = (
    ("-Y", "-Y (Front)", "The face looks along -Y, top +Z (Blender's front view)"),
    ("+Y", "+Y (Back)", "The face looks along +Y, top +Z"),
    ("-X", "-X", "The face looks along -X, top +Z"),
    ("+X", "+X", "The face looks along +X, top +Z"),
    ("+Z", "+Z (Y up)", "The face looks along +Z, top +Y (meshes from Y-up tools)"),
    ("-Z", "-Z (Y up)", "The face looks along -Z, top +Y"),
)
_FILE = "FILE"
_FEATURE_POINTS = "FEATURE_POINTS"
# Shipped presets are files in the package: listed once, so the enum's strings live as long as the module.
_PRESETS = tuple(core_mapping.list_presets())
LOAD_ITEMS = ((_FILE, "From File...", "Read a FaceLBS mapping (.json) chosen in the file browser"),) + tuple(
    (p, p, f"The shipped preset {p!r}") for p in _PRESETS
)
AUTO_ITEMS = (
    (_FEATURE_POINTS, "Face's Feature Points", "Match the markers to the names of the face's feature points"),
) + tuple(
    (p, f"Preset {p}", f"Match the markers to the layout of the shipped preset {p!r} (its own pairs first)")
    for p in _PRESETS
)


# ---------------------------------------------------------------- properties


class FACELBS_PG_mapping_pair(bpy.types.PropertyGroup):
    marker: StringProperty(name="Marker", description="Marker name as the track file or clip has it")
    feature_point: StringProperty(
        name="Feature Point", description="The face's feature point this marker drives (empty: its own name)"
    )


class FACELBS_PG_mapping(bpy.types.PropertyGroup):
    """2D import options and the marker -> feature point mapping of one face."""

    depth_2d: EnumProperty(
        name="2D Depth",
        items=DEPTH_ITEMS,
        default="SURFACE",
        description="Depth of 2D (video, movie clip) markers on the face",
    )
    view_axis: EnumProperty(
        name="View Axis",
        items=VIEW_AXIS_ITEMS,
        default="-Y",
        description="Direction the face looks along: 2D tracks are its front view",
    )
    y_down: BoolProperty(
        name="Y Down",
        default=False,
        description="The 2D track's y runs down the image (video tools, OpenCV); Blender's movie clips are y up",
    )
    pairs: CollectionProperty(type=FACELBS_PG_mapping_pair, name="Pairs")
    pair_index: IntProperty(name="Active Pair", default=0)
    stable: StringProperty(
        name="Stable Markers",
        description="Comma-separated marker or feature-point names that move only with the "
        "head (forehead, nose bridge): 2D head motion is removed on them "
        "(empty: no stabilization)",
    )
    preset: StringProperty(name="Mapping", description="Name of the mapping loaded or guessed")
    layout: StringProperty(
        options={"HIDDEN"}, description="Comma-separated feature-point names of the loaded mapping's layout"
    )


# ---------------------------------------------------------------- helpers


def pairs_dict(pg) -> dict:
    """marker -> feature point of the pairs with both names."""
    return {p.marker: p.feature_point for p in pg.pairs if p.marker.strip() and p.feature_point.strip()}


def set_pairs(pg, items) -> None:
    """Replace the pairs by ``items`` [(marker, feature point)], in that order."""
    pg.pairs.clear()
    for marker, fp in items:
        p = pg.pairs.add()
        p.marker = marker
        p.feature_point = fp or ""
    pg.pair_index = 0


def _names(text) -> list:
    return pipeline.parse_marker_list(text) or []


def load_into(pg, doc, label) -> None:
    """A checked mapping document (core.mapping.load_mapping) into the pairs, stable markers and layout."""
    set_pairs(pg, list(doc["mapping"].items()))
    pg.stable = ", ".join(doc.get("stable", ()))
    pg.layout = ", ".join(doc.get("layout", ()))
    pg.preset = doc.get("name") or label


def document(pg, name=None) -> dict:
    """The pairs as a mapping document for core.mapping.save_mapping (layout and stable kept where they fit)."""
    m = pairs_dict(pg)
    if not m:
        raise FaceLBSError("the mapping is empty: add pairs, guess them (Auto) or load a mapping first")
    targets = list(m.values())
    doc = {
        "format": core_mapping.FORMAT,
        "version": core_mapping.VERSION,
        "name": pg.preset if name is None else name,
        "mapping": m,
    }
    layout = _names(pg.layout)
    if layout and set(targets) <= set(layout):
        doc["layout"] = layout
    pool = set(doc.get("layout", targets))
    stable = []
    for s in _names(pg.stable):
        t = m.get(s, s)  # a marker name stands for its feature point
        if t in pool and t not in stable:
            stable.append(t)
    if stable:
        doc["stable"] = stable
    return doc


def _take_names(ob, filepath=""):
    if filepath:
        path = bpy.path.abspath(filepath)
        try:
            return list(core_track.load_track(path).names)
        except OSError as err:
            raise FaceLBSError(f"cannot read the track: {err.strerror or err}", path=path) from None
    if not ob.facelbs.has_track or not len(ob.facelbs.markers):
        raise FaceLBSError(f"{ob.name!r} has no FaceLBS track: import one first, or give a track file")
    return pipeline.marker_names(ob)


def auto_pairs(ob, source, filepath="") -> tuple:
    """Guess pairs for the take's markers (or a track file's): (items [(marker, fp or '')], doc or None).

    source: 'FEATURE_POINTS' (the face's feature-point names; the current pairs
    first) or a shipped preset name (its pairs first, then its layout's names).
    """
    pg = ob.facelbs_mapping
    names = _take_names(ob, filepath)
    doc = None
    if source == _FEATURE_POINTS:
        targets = list(pipeline.feature_points(ob))
        if not targets:
            raise FaceLBSError(f"{ob.name!r} has no feature points to match the markers to")
        base = pairs_dict(pg) or None
    else:
        doc = core_mapping.load_preset(source)
        targets = list(doc.get("layout") or doc["mapping"].values())
        base = doc
    guess = core_mapping.auto_mapping(names, targets, base=base)
    return [(n, guess.get(n, "")) for n in names], doc


def _unique_temp(existing, i):
    k = 0
    while True:
        name = f"~facelbs.tmp{i}.{k}"
        if name not in existing:
            return name
        k += 1


def _check_renames(ob, names, todo, kb_names):
    """Unique, valid final names, and no vertex group or shape key of another take or the user's in the way."""
    final = [todo.get(m, m) for m in names]
    seen = {}
    for old, new in zip(names, final):
        if new in seen:
            raise FaceLBSError(f"markers {seen[new]!r} and {old!r} would both be called {new!r}", marker=old)
        seen[new] = old
    faceobjects.check_marker_names(final, None)
    own_groups = set(faceobjects.all_group_names(names))
    own_keys = {faceobjects.key_name(m, a) for m in names for a in range(3)}
    for old, new in todo.items():
        for g in faceobjects.all_group_names([new]):
            if g in ob.vertex_groups and g not in own_groups:
                raise FaceLBSError(
                    f"{ob.name!r} already has a vertex group {g!r} that is not this take's: rename or remove it first",
                    marker=old,
                )
        for a in range(3):
            k = faceobjects.key_name(new, a)
            if k in kb_names and k not in own_keys:
                raise FaceLBSError(
                    f"{ob.name!r} already has a shape key {k!r} that is not this take's: rename or remove it first",
                    marker=old,
                )


def _rename_plan(ob, todo, kb_names, empties) -> list:
    """(kind, current name or ID, final name) of everything named after a renamed marker."""
    tag = {faceobjects.ROLE_MARKER: "MK", faceobjects.ROLE_FEATURE: "FP"}
    plan = []
    for old, new in todo.items():
        for g_old, g_new in zip(faceobjects.all_group_names([old]), faceobjects.all_group_names([new])):
            if g_old in ob.vertex_groups:
                plan.append(("GROUP", g_old, g_new))
        for a in range(3):
            if faceobjects.key_name(old, a) in kb_names:
                plan.append(("KEY", faceobjects.key_name(old, a), faceobjects.key_name(new, a)))
        for role, objs in empties.items():
            e = objs.get(old)
            if e is None:
                continue
            plan.append(("OBJECT", e, f"{ob.name}.{tag[role]}.{new}"))
            act = e.animation_data.action if e.animation_data is not None else None
            if act is not None and act.get(faceobjects.ROLE) == faceobjects.ROLE_MARKER_ACTION and act.name == e.name:
                plan.append(("ACTION", act, f"{ob.name}.{tag[role]}.{new}"))
    return plan


def _apply_plan(ob, plan, kb_names):
    """Rename through temporary names first, so swaps and chains (A -> B, B -> A) work."""
    key = ob.data.shape_keys

    def rename(kind, item, name):
        if kind == "GROUP":
            ob.vertex_groups[item].name = name
        elif kind == "KEY":
            # Blender moves the key's F-curves (key_blocks["..."].value) with the name.
            key.key_blocks[item].name = name
        else:
            item.name = name

    temp = []
    taken = set(bpy.data.objects.keys()) | set(bpy.data.actions.keys()) | set(ob.vertex_groups.keys()) | kb_names
    for i, (kind, item, name) in enumerate(plan):
        t = _unique_temp(taken, i)
        taken.add(t)
        rename(kind, item, t)
        temp.append((kind, t if kind in ("GROUP", "KEY") else item, name))
    for kind, item, name in temp:
        rename(kind, item, name)


def rename_markers(ob, renames: dict) -> pipeline.Result:
    """Rename the take's markers old -> new everywhere FaceLBS keeps a marker's name (see the module notes).

    Checks everything first (unique, valid names; no vertex group or shape key of
    another take or of the user's in the way), then renames through temporary
    names so swaps and chains (A -> B, B -> A) work.
    """
    faceobjects.check_face(ob)
    s = faceobjects.check_track(ob)
    names = pipeline.marker_names(ob)
    todo = {o: n for o, n in renames.items() if o in names and n and n != o}
    if not todo:
        return pipeline.Result("Nothing to rename: no marker of the take has another feature-point name")
    key = ob.data.shape_keys
    kb_names = set(key.key_blocks.keys()) if key is not None else set()
    _check_renames(ob, names, todo, kb_names)
    empties = {
        faceobjects.ROLE_MARKER: pipeline.marker_empties(ob),
        faceobjects.ROLE_FEATURE: pipeline.feature_points(ob),
    }
    _apply_plan(ob, _rename_plan(ob, todo, kb_names, empties), kb_names)
    for objs in empties.values():
        for old, new in todo.items():
            if old in objs:
                objs[old][faceobjects.MARKER_PROP] = new
    for item in s.markers:
        if item.name in todo:
            item.name = todo[item.name]
    ob.data.update()
    shown = ", ".join(f"{o} -> {n}" for o, n in list(todo.items())[:5]) + (" ..." if len(todo) > 5 else "")
    return pipeline.Result(
        f"Renamed {len(todo)} markers to their feature points: {shown}", info={"renamed": dict(todo)}
    )


def apply_pairs(ob) -> pipeline.Result:
    """rename_markers with the face's pairs (core.mapping.apply_mapping: exact names, then without 'Subject:')."""
    m = pairs_dict(ob.facelbs_mapping)
    if not m:
        raise FaceLBSError("the mapping is empty: add pairs, guess them (Auto) or load a mapping first")
    faceobjects.check_track(ob)
    names = pipeline.marker_names(ob)
    targets = core_mapping.apply_mapping(names, m)
    return rename_markers(ob, {n: t for n, t in zip(names, targets) if t})


# ---------------------------------------------------------------- UI list and operators


class FACELBS_UL_mapping(bpy.types.UIList):
    """marker -> feature point pairs; markers not in the imported take are dimmed."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0, flt_flag=0):
        ob = getattr(context, "active_object", None)
        in_take = ob is not None and ob.type == "MESH" and item.marker in ob.facelbs.markers
        row = layout.row(align=True)
        sub = row.row(align=True)
        sub.active = in_take
        sub.label(text=item.marker or "(no marker)", icon="EMPTY_AXIS")
        row.label(text="", icon="FORWARD")
        row.prop(item, "feature_point", text="", emboss=True)


class _MappingOperator(FaceOperator):
    """The face operators' execute and reports; poll also wants the mapping settings."""

    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        ob = active_mesh(context)
        if ob is None or not hasattr(ob, "facelbs_mapping"):
            cls.poll_message_set("Select a mesh object (the face)")
            return False
        return True


class FACELBS_OT_mapping_auto(_MappingOperator, bpy.types.Operator):
    """Guess which feature point each marker drives, from their names"""

    bl_idname = "facelbs.mapping_auto"
    bl_label = "Auto Mapping"

    source: EnumProperty(name="Match To", items=AUTO_ITEMS, description="Names to match the markers to")
    filepath: StringProperty(
        name="Track File",
        subtype="FILE_PATH",
        description="Read the marker names from this track file (empty: the imported take)",
    )

    def run(self, context, ob):
        items, doc = auto_pairs(ob, self.source, self.filepath)
        pg = ob.facelbs_mapping
        set_pairs(pg, items)
        if doc is not None:
            pg.stable = ", ".join(doc.get("stable", ()))
            pg.layout = ", ".join(doc.get("layout", ()))
            pg.preset = f"Auto ({self.source})"
        else:
            pg.preset = "Auto (feature points)"
        missing = [n for n, t in items if not t]
        warnings = []
        if missing:
            warnings.append(
                f"{len(missing)} markers matched no feature point: "
                + ", ".join(missing[:8])
                + (" ..." if len(missing) > 8 else "")
            )
        return pipeline.Result(f"Mapped {len(items) - len(missing)} of {len(items)} markers", warnings)


class FACELBS_OT_mapping_load(_MappingOperator, bpy.types.Operator):
    """Load a marker -> feature point mapping from a FaceLBS .json file or a shipped preset"""

    bl_idname = "facelbs.mapping_load"
    bl_label = "Load Mapping"

    preset: EnumProperty(name="Preset", items=LOAD_ITEMS, default=_FILE)
    filepath: StringProperty(name="File Path", subtype="FILE_PATH", options={"SKIP_SAVE"})
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    def invoke(self, context, event):
        if self.preset != _FILE or self.filepath:
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def run(self, context, ob):
        if self.preset != _FILE:
            doc, label = core_mapping.load_preset(self.preset), self.preset
        else:
            if not self.filepath:
                raise FaceLBSError("no mapping file given")
            path = bpy.path.abspath(self.filepath)
            doc, label = core_mapping.load_mapping(path), os.path.splitext(os.path.basename(path))[0]
        pg = ob.facelbs_mapping
        load_into(pg, doc, label)
        warnings = []
        if ob.facelbs.has_track:
            names = pipeline.marker_names(ob)
            hit = sum(1 for t in core_mapping.apply_mapping(names, doc) if t)
            if hit == 0:
                warnings.append(f"none of the take's {len(names)} markers is in the mapping {pg.preset!r}")
        return pipeline.Result(f"Loaded mapping {pg.preset!r}: {len(pg.pairs)} pairs", warnings)


class FACELBS_OT_mapping_save(_MappingOperator, bpy.types.Operator):
    """Save the marker -> feature point mapping as a FaceLBS .json file"""

    bl_idname = "facelbs.mapping_save"
    bl_label = "Save Mapping"

    filepath: StringProperty(name="File Path", subtype="FILE_PATH", options={"SKIP_SAVE"})
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})
    check_existing: BoolProperty(default=True, options={"HIDDEN"})
    mapping_name: StringProperty(name="Name", description="Name stored in the file (empty: the mapping's current name)")

    def invoke(self, context, event):
        if not self.filepath:
            ob = active_mesh(context)
            stem = bpy.path.clean_name(ob.facelbs_mapping.preset or ob.name) if ob is not None else "mapping"
            self.filepath = f"{stem}.json"
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def run(self, context, ob):
        if not self.filepath:
            raise FaceLBSError("no mapping file given")
        path = bpy.path.abspath(self.filepath)
        if not path.lower().endswith(".json"):
            path += ".json"
        pg = ob.facelbs_mapping
        doc = document(pg, self.mapping_name or None)
        core_mapping.save_mapping(doc, path)
        return pipeline.Result(f"Saved mapping {doc['name']!r} ({len(doc['mapping'])} pairs) to {path}")


class FACELBS_OT_mapping_apply(_MappingOperator, bpy.types.Operator):
    """Rename the imported take's markers (empties, vertex groups, shape keys) to their mapped feature points"""

    bl_idname = "facelbs.mapping_apply"
    bl_label = "Apply Mapping"

    def run(self, context, ob):
        return apply_pairs(ob)


class FACELBS_PT_mapping(bpy.types.Panel):
    bl_idname = "FACELBS_PT_mapping"
    bl_label = "2D Tracks & Mapping"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "FaceLBS"
    bl_parent_id = "FACELBS_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    @classmethod
    def poll(cls, context):
        ob = active_mesh(context)
        return ob is not None and hasattr(ob, "facelbs_mapping")

    def draw(self, context):
        layout = self.layout
        ob = active_mesh(context)
        pg = ob.facelbs_mapping
        col = layout.column()
        col.use_property_split = True
        col.use_property_decorate = False
        col.label(text="2D import (video, movie clip)")
        col.prop(pg, "depth_2d")
        col.prop(pg, "view_axis")
        col.prop(pg, "y_down")
        col.prop(pg, "stable")

        layout.separator()
        layout.label(text=f"Mapping: {pg.preset}" if pg.preset else "Mapping: none", icon="LINKED")
        layout.template_list("FACELBS_UL_mapping", "", pg, "pairs", pg, "pair_index", rows=4)
        row = layout.row(align=True)
        row.operator_menu_enum("facelbs.mapping_auto", "source", text="Auto", icon="AUTO")
        row.operator_menu_enum("facelbs.mapping_load", "preset", text="Load", icon="FILEBROWSER")
        row.operator("facelbs.mapping_save", text="Save", icon="FILE_TICK")
        sub = layout.row()
        sub.enabled = ob.facelbs.has_track
        sub.operator("facelbs.mapping_apply", icon="SORTALPHA")


CLASSES = (
    FACELBS_PG_mapping_pair,
    FACELBS_PG_mapping,
    FACELBS_UL_mapping,
    FACELBS_OT_mapping_auto,
    FACELBS_OT_mapping_load,
    FACELBS_OT_mapping_save,
    FACELBS_OT_mapping_apply,
    FACELBS_PT_mapping,
)


def register_properties() -> None:
    """Object.facelbs_mapping (after CLASSES are registered)."""
    bpy.types.Object.facelbs_mapping = PointerProperty(type=FACELBS_PG_mapping)


def unregister_properties() -> None:
    """Remove Object.facelbs_mapping (before CLASSES are unregistered)."""
    if hasattr(bpy.types.Object, "facelbs_mapping"):
        del bpy.types.Object.facelbs_mapping
