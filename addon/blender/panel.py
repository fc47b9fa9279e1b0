"""The FaceLBS sidebar panel: the four steps in order, each with its state."""

from __future__ import annotations

import bpy

from . import pipeline


class FACELBS_UL_markers(bpy.types.UIList):
    """The take's markers: unfilled gaps (held at rest by the bake) flagged, what gap filling did,
    the alignment's fit residual, stable-set membership and the marker's bake gain (editable)."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0, flt_flag=0):
        row = layout.row(align=True)
        held = len(item.gaps) > 0
        row.label(text=item.name, icon="ERROR" if held else ("PINNED" if item.stable else "EMPTY_AXIS"))
        if held:
            pct = 100 * item.gap_fraction
            row.label(text=f"{pct:.0f}% gaps" if pct >= 0.5 else "<1% gaps")  # any gap shows
        if item.filled:
            row.label(text=f"filled {item.filled}")
        if data.aligned and data.align_face_size > 0:
            row.label(text=f"fit {100 * item.residual / data.align_face_size:.1f}%")
        row.prop(item, "gain", text="")


class FACELBS_UL_takes(bpy.types.UIList):
    """The baked takes: the one playing is marked; switch to or remove any of them."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0, flt_flag=0):
        ob = data.id_data
        playing = pipeline.active_take(ob) == item.name
        row = layout.row(align=True)
        row.label(text=item.name, icon="PLAY" if playing else ("ACTION" if item.action else "ERROR"))
        row.label(text=f"{item.frame_start:g}-{item.frame_end:g}, {item.n_markers} markers")
        if not playing:
            row.operator("facelbs.set_take", text="", icon="RESTRICT_VIEW_OFF").take = item.name
        row.operator("facelbs.remove_take", text="", icon="X").take = item.name


class FACELBS_UL_parts(bpy.types.UIList):
    """The face's mesh islands: skin, on the skin, rigid with the head or the jaw; change a kind and build the
    clusters again."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0, flt_flag=0):
        row = layout.row(align=True)
        row.label(text=f"{item.name} ({item.n_vertices:,} v)", icon="MESH_DATA")
        row.prop(item, "kind", text="")


def _wrapped(text, width=42) -> list:
    """The summary in lines of about ``width`` characters, broken after its commas."""
    lines, cur = [], ""
    for part in text.split(", "):
        if cur and len(cur) + 2 + len(part) > width:
            lines.append(cur + ",")
            cur = part
        else:
            cur = f"{cur}, {part}" if cur else part
    if cur:
        lines.append(cur)
    return lines


def _step(layout, number, title):
    box = layout.box()
    box.label(text=f"{number}  {title}")
    return box


class FACELBS_PT_main(bpy.types.Panel):
    bl_idname = "FACELBS_PT_main"
    bl_label = "FaceLBS"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "FaceLBS"

    def draw(self, context):
        layout = self.layout
        ob = getattr(context, "active_object", None)
        if ob is None or ob.type != "MESH":
            layout.label(text="Select the face mesh", icon="INFO")
            return
        s = ob.facelbs
        if ob.mode == "EDIT":
            layout.label(text="Switch to Object Mode to use FaceLBS", icon="ERROR")

        box = _step(layout, 1, "Track")
        box.operator("facelbs.import_track", icon="IMPORT")
        box.operator("facelbs.extract_video", icon="FILE_MOVIE")
        if s.has_track:
            box.label(text=f"{s.take}: {len(s.markers)} markers, {s.n_frames} frames, {s.rate:g} Hz, {s.units}")
            if s.summary:
                col = box.column(align=True)
                for line in _wrapped(s.summary):
                    col.label(text=line)
            if not s.rate_from_file:
                box.label(text="No rate in the file: scene fps used", icon="INFO")
            n_held = sum(1 for m in s.markers if len(m.gaps))
            if n_held:
                box.label(text=f"{n_held} markers with unfilled gaps: held at rest there", icon="ERROR")
            if s.n_warnings:
                box.label(text=f"{s.n_warnings} import warnings (see the Info log)", icon="INFO")
            row = box.row(align=True)
            row.prop(s, "neutral_frame", text="Neutral")
            row.prop(s, "neutral_frame_end", text="to")
            if s.stabilized:
                col = box.column(align=True)
                col.label(text=f"Stable: {s.stable_markers}", icon="PINNED")
                for line in _wrapped(s.stabilize_summary):
                    col.label(text=line)
            if s.aligned:
                col = box.column(align=True)
                col.label(text=f"Aligned {s.align_orientation}, scale {s.align_scale:.4g}", icon="ORIENTATION_GLOBAL")
                col.label(
                    text=f"Fit residual median {s.align_residual_median:.2f}%, "
                    f"worst {s.align_residual_max:.2f}% of the face"
                )
            if s.head_object is not None:
                box.label(text=f"Head motion on {s.head_object.name}", icon="CON_CHILDOF")
            box.prop(s, "gain")
            box.template_list("FACELBS_UL_markers", "", s, "markers", s, "marker_index", rows=4)
        else:
            box.label(text="No track imported")

        box = _step(layout, 2, "Feature points")
        box.enabled = s.has_track
        n_fp = len(pipeline.feature_points(ob)) if s.has_track else 0
        box.label(text=f"{n_fp} feature points")
        row = box.row(align=True)
        row.prop(s, "snap", text="Snap", toggle=True, icon="SNAP_ON" if s.snap else "SNAP_OFF")
        row.operator("facelbs.snap_feature_points", text="To Vertices", icon="VERTEXSEL")

        box = _step(layout, 3, "Clusters")
        box.enabled = s.has_track
        box.prop(s, "cluster_method")
        box.prop(s, "cluster_falloff")
        box.prop_search(s, "cluster_mask_group", ob, "vertex_groups", text="Mask")
        op = box.operator("facelbs.build_clusters", icon="GROUP_VERTEX")
        op.method = s.cluster_method
        op.falloff = s.cluster_falloff
        op.mask_group = s.cluster_mask_group
        if s.n_groups:
            mask = f", mask {s.built_mask_group}" if s.built_mask_group else ""
            box.label(text=f"{s.built_falloff or s.cluster_falloff}, {s.n_groups} groups{mask}")
            row = box.row(align=True)
            row.operator("facelbs.smooth_weights", text="Smooth Active", icon="MOD_SMOOTH").which = "ACTIVE"
            row.operator("facelbs.smooth_weights", text="All", icon="MOD_SMOOTH").which = "ALL"
            if len(s.parts):
                box.label(text=f"{len(s.parts)} parts: change a kind, then Build Clusters again")
                box.template_list("FACELBS_UL_parts", "", s, "parts", s, "part_index", rows=3)
                if any(p.kind == "JAW" for p in s.parts):
                    box.prop(s, "jaw_markers", text="Jaw")
        else:
            box.label(text="No clusters built")

        box = _step(layout, 4, "Bake")
        box.enabled = s.has_track
        row = box.row(align=True)
        row.operator("facelbs.bake", icon="SHAPEKEY_DATA")
        row.prop(s, "live", text="Live", toggle=True, icon="REC" if s.live else "RADIOBUT_OFF")
        if s.live and s.live_status:
            box.label(text=s.live_status, icon="INFO")
        seen, unseen = pipeline.visible_keys(ob) if s.has_track else ([], [])
        if seen:
            row = box.row(align=True)
            row.operator("facelbs.solve_shapes", text=f"Solve onto {len(seen)} Shape Keys", icon="SHAPEKEY_DATA")
            col = box.column(align=True)
            col.scale_y = 0.8
            for line in _wrapped(", ".join(seen)):
                col.label(text=line)
            if unseen:
                for i, line in enumerate(_wrapped("Markers cannot see: " + ", ".join(unseen))):
                    col.label(text=line, icon="BLANK1" if i else "INFO")
        row = box.row(align=True)
        row.prop(s, "reduce_keys")
        sub = row.row(align=True)
        sub.active = s.reduce_keys
        sub.prop(s, "key_tolerance", text="Tolerance %")
        if s.n_keys:
            box.label(text=f"{s.n_keys} keys, frames {s.bake_frame_start:g}-{s.bake_frame_end:g}")
        else:
            box.label(text="Not baked")

        box = _step(layout, 5, "Takes")
        if len(s.takes):
            cur = pipeline.active_take(ob)
            box.label(text=f"Playing: {cur}" if cur else "No take playing", icon="PLAY" if cur else "INFO")
            box.template_list("FACELBS_UL_takes", "", s, "takes", s, "take_index", rows=3)
            if s.user_action is not None:
                box.label(text=f"Your action {s.user_action.name} plays from the NLA", icon="NLA")
        else:
            box.label(text="No takes baked")

        layout.separator()
        layout.operator("facelbs.clear", icon="TRASH")


CLASSES = (FACELBS_UL_markers, FACELBS_UL_takes, FACELBS_UL_parts, FACELBS_PT_main)
