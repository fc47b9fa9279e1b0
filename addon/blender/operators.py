"""Operators: thin wrappers over pipeline.py on the active mesh object."""

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from ..core.capture import readers
from ..core.errors import FaceLBSError
from . import pipeline
from .props import (
    ALIGN_ITEMS,
    FALLOFF_ITEMS,
    FILL_METHOD_ITEMS,
    FILTER_METHOD_ITEMS,
    HEAD_MOTION_ITEMS,
    MESH_UP_ITEMS,
    METHOD_ITEMS,
    ORIENTATION_ITEMS,
    RATE_MODE_ITEMS,
    UNITS_ITEMS,
    UP_AXIS_ITEMS,
)


def _track_glob() -> str:
    # Every extension a registered reader claims; the reader is still picked by content.
    exts = dict.fromkeys(e.lower() for r in readers.readers() for e in r.extensions)
    return ";".join(f"*{e}" for e in exts) or "*.csv"


def _active_mesh(context):
    ob = context.active_object
    return ob if ob is not None and ob.type == "MESH" else None


class _FaceOperator:
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if _active_mesh(context) is None:
            cls.poll_message_set("Select a mesh object (the face)")
            return False
        return True

    def execute(self, context):
        ob = _active_mesh(context)
        try:
            # Subclasses define run(context, ob) -> pipeline.Result.
            result = self.run(context, ob)
        except FaceLBSError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        for w in result.warnings:
            self.report({"WARNING"}, w)
        self.report({"INFO"}, result.message)
        return {"FINISHED"}


def _draw_alignment(op, col):
    col.prop(op, "align")
    col.prop(op, "neutral_frame")
    col.prop(op, "neutral_frame_end")
    sub = col.column()
    sub.active = op.align == "AUTO"
    sub.prop(op, "up_axis")
    sub.prop(op, "orientation")
    sub.prop(op, "mesh_up")


def _draw_retarget(op, col):
    col.prop(op, "stabilize")
    sub = col.column()
    sub.active = op.stabilize
    sub.prop(op, "stable_markers")
    sub.prop(op, "head_motion")
    col.prop(op, "gain")
    col.prop(op, "local_scale")


def _draw_gaps(op, col):
    col.prop(op, "fill_gaps")
    sub = col.column()
    sub.active = op.fill_gaps
    sub.prop(op, "max_gap")
    sub.prop(op, "fill_method")
    col.prop(op, "filter_jitter")
    sub = col.column()
    sub.active = op.filter_jitter
    sub.prop(op, "cutoff_hz")
    sub.prop(op, "filter_method")


def _draw_timing(op, col):
    col.prop(op, "rate_mode")
    sub = col.column(align=True)
    sub.prop(op, "frame_range_start", text="Frames Start")
    sub.prop(op, "frame_range_end", text="End")
    col.prop(op, "frame_offset")


def _draw_markers(op, col):
    col.prop(op, "take_name")
    col.prop(op, "markers")
    col.prop(op, "strip_prefixes")
    col.prop(op, "include_unlabeled")
    col.prop(op, "units")


# The import dialog's sections (also shown in the file browser's side bar).
_IMPORT_SECTIONS = (
    ("align", "Alignment", _draw_alignment),
    ("retarget", "Retargeting", _draw_retarget),
    ("gaps", "Gaps & Jitter", _draw_gaps),
    ("timing", "Timing", _draw_timing),
    ("markers", "Markers", _draw_markers),
)


class FACELBS_OT_import_track(_FaceOperator, bpy.types.Operator):
    """Import a marker track (C3D, TRC, Motive or plain CSV) onto the active face as animated empties"""

    bl_idname = "facelbs.import_track"
    bl_label = "Import Track"

    # SKIP_SAVE: a remembered path would make the next menu call skip the file browser (see invoke).
    filepath: StringProperty(name="File Path", subtype="FILE_PATH", options={"SKIP_SAVE"})
    filter_glob: StringProperty(default=_track_glob(), options={"HIDDEN"})

    # Alignment
    align: EnumProperty(name="Align", items=ALIGN_ITEMS, default="AUTO")
    neutral_frame: IntProperty(
        name="Neutral Frame",
        default=0,
        min=0,
        description="Index (from 0) of the imported sample where the face is at rest, "
        "counted after the frame range and resampling",
    )
    neutral_frame_end: IntProperty(
        name="Neutral End",
        default=-1,
        min=-1,
        description="-1: the neutral pose is the Neutral Frame alone; else it is "
        "averaged over the samples Neutral Frame..Neutral End",
    )
    up_axis: EnumProperty(
        name="Capture Up",
        items=UP_AXIS_ITEMS,
        default="FILE",
        description="The capture's up axis (a preference for the automatic fit)",
    )
    orientation: EnumProperty(
        name="Orientation",
        items=ORIENTATION_ITEMS,
        default="AUTO",
        description="The capture's axes (up and the direction its face looks along), instead of searching for them",
    )
    mesh_up: EnumProperty(
        name="Mesh Up",
        items=MESH_UP_ITEMS,
        default="AUTO",
        description="The face mesh's up axis (it decides which way is left and up)",
    )
    # Retargeting (3D tracks)
    stabilize: BoolProperty(
        name="Stabilize Head",
        default=True,
        description="3D tracks: take the rigid head motion out of the markers (fitted per "
        "frame on the stable markers), so only the face's own motion deforms it",
    )
    stable_markers: StringProperty(
        name="Stable Markers",
        default="",
        description="Comma-separated markers that move rigidly with the skull "
        "(forehead, temples, nose bridge); empty: the most rigid set "
        "of the take is chosen",
    )
    head_motion: EnumProperty(name="Head Motion", items=HEAD_MOTION_ITEMS, default="NONE")
    gain: FloatProperty(
        name="Gain",
        default=1.0,
        min=0.0,
        soft_max=3.0,
        description="All marker motion is multiplied by this when baking (editable in the "
        "panel afterwards, as are per-marker gains)",
    )
    local_scale: BoolProperty(
        name="Local Proportions",
        default=False,
        description="Scale each marker's motion by how much bigger the character is around it than the actor",
    )
    # Gaps & jitter
    fill_gaps: BoolProperty(
        name="Fill Gaps",
        default=True,
        description="Interpolate short gaps inside the take; longer gaps and gaps at its "
        "ends stay gaps, where the bake holds the marker at rest",
    )
    max_gap: IntProperty(
        name="Max Gap", default=10, min=0, soft_max=120, description="Longest gap to fill, in frames of the capture"
    )
    fill_method: EnumProperty(name="Method", items=FILL_METHOD_ITEMS, default="PCHIP")
    filter_jitter: BoolProperty(
        name="Filter Jitter", default=False, description="Smooth high-frequency jitter without lag (after gap filling)"
    )
    cutoff_hz: FloatProperty(
        name="Cutoff",
        default=10.0,
        min=0.01,
        soft_max=30.0,
        description="Filter cutoff in Hz; must be below half the capture rate",
    )
    filter_method: EnumProperty(name="Filter", items=FILTER_METHOD_ITEMS, default="BUTTERWORTH")
    # Timing
    rate_mode: EnumProperty(
        name="Rate",
        items=RATE_MODE_ITEMS,
        default="RESAMPLE",
        description="How the capture's rate maps onto the scene's frames",
    )
    frame_range_start: IntProperty(
        name="Start", default=0, description="First frame to import, in the file's frame numbers (0: the take's first)"
    )
    frame_range_end: IntProperty(
        name="End", default=0, description="Last frame to import, in the file's frame numbers (0: the take's last)"
    )
    frame_offset: IntProperty(
        name="Frame Offset", default=0, description="Scene frames added to the scene's start frame for the first sample"
    )
    # Markers
    markers: StringProperty(
        name="Markers", default="", description="Comma-separated names of the markers to import (empty: all)"
    )
    strip_prefixes: BoolProperty(
        name="Strip Prefixes",
        default=True,
        description="'Subject:Marker' becomes 'Marker' (as long as names stay unique)",
    )
    include_unlabeled: BoolProperty(
        name="Include Unlabeled",
        default=False,
        description="OptiTrack Motive CSV and TRC: also import the unlabelled markers "
        "(Motive's 'Unlabeled', TRC's columns past the named markers)",
    )
    units: EnumProperty(
        name="Units",
        items=UNITS_ITEMS,
        default="FILE",
        description="Units of the coordinates (a label; the values are not scaled)",
    )
    take_name: StringProperty(
        name="Take Name",
        default="",
        description="Names the take and its baked action FaceLBS.<take> (empty: the file name without extension)",
    )

    def invoke(self, context, event):
        if self.filepath:
            # Dropped on the 3D View (FACELBS_FH_marker_track): the file is known, ask for the options.
            return context.window_manager.invoke_props_dialog(
                self, width=360, title="Import Facial Marker Track", confirm_text="Import"
            )
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        for idname, title, draw in _IMPORT_SECTIONS:
            header, body = layout.panel(f"FACELBS_import_{idname}", default_closed=False)
            header.label(text=title)
            if body is not None:
                draw(self, body)

    def run(self, context, ob):
        if not self.filepath:
            raise FaceLBSError("no track file given")
        # 0 leaves that end of the range open (the file's own numbering may start at 0 or 1).
        frame_range = (self.frame_range_start or None, self.frame_range_end or None)
        return pipeline.import_track(
            ob,
            self.filepath,
            align=self.align,
            neutral_frame=self.neutral_frame,
            scene=context.scene,
            context=context,
            fill_gaps=self.fill_gaps,
            max_gap=self.max_gap,
            fill_method=self.fill_method,
            filter_jitter=self.filter_jitter,
            cutoff_hz=self.cutoff_hz,
            filter_method=self.filter_method,
            rate_mode=self.rate_mode,
            frame_range=frame_range,
            frame_offset=self.frame_offset,
            markers=self.markers,
            strip_prefixes=self.strip_prefixes,
            include_unlabeled=self.include_unlabeled,
            units=self.units,
            stabilize=self.stabilize,
            stable_markers=self.stable_markers,
            neutral_frame_end=self.neutral_frame_end,
            head_motion=self.head_motion,
            up_axis=self.up_axis,
            orientation=self.orientation,
            mesh_up=self.mesh_up,
            gain=self.gain,
            local_scale=self.local_scale,
            take_name=self.take_name,
        )


class FACELBS_FH_marker_track(bpy.types.FileHandler):
    """Drop a marker-track file on the 3D View to import it onto the active face."""

    bl_idname = "FACELBS_FH_marker_track"
    bl_label = "Facial Marker Track"
    bl_import_operator = FACELBS_OT_import_track.bl_idname
    # Every reader's extensions (videos and image sequences too), as the file browser's filter.
    bl_file_extensions = _track_glob().replace("*", "")

    @classmethod
    def poll_drop(cls, context):
        area = context.area
        return area is not None and area.type == "VIEW_3D" and _active_mesh(context) is not None


def _menu_text() -> str:
    # Each reader's main extension (first listed), from the registry; the video reader reads images too.
    exts = dict.fromkeys(r.extensions[0] for r in readers.readers() if r.extensions)
    return f"Facial Marker Track ({', '.join(sorted(exts))}, ...)"


IMPORT_MENU_TEXT = _menu_text()
VIDEO_MENU_TEXT = "Facial Markers from Video (.mp4, .mov, images, ...)"


def menu_func_import(self, context):
    """File > Import entries (appended to TOPBAR_MT_file_import on register)."""
    self.layout.operator(FACELBS_OT_import_track.bl_idname, text=IMPORT_MENU_TEXT)
    # Videos also import through the entry above; this one shows progress and can be cancelled.
    self.layout.operator("facelbs.extract_video", text=VIDEO_MENU_TEXT)


class FACELBS_OT_snap_feature_points(_FaceOperator, bpy.types.Operator):
    """Move every feature point onto the face vertex nearest to it"""

    bl_idname = "facelbs.snap_feature_points"
    bl_label = "Snap Feature Points"

    def run(self, context, ob):
        return pipeline.snap_feature_points(ob)


class FACELBS_OT_build_clusters(_FaceOperator, bpy.types.Operator):
    """Cluster the face around the feature points and write the weights as vertex groups FP.*"""

    bl_idname = "facelbs.build_clusters"
    bl_label = "Build Clusters"

    method: EnumProperty(name="Method", items=METHOD_ITEMS, default="EUCLIDEAN")
    falloff: EnumProperty(name="Falloff", items=FALLOFF_ITEMS, default="PAPER_AXIS")
    mask_group: StringProperty(
        name="Mask Group", description="Only vertices in this vertex group are clustered (empty: all)"
    )

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "method")
        layout.prop(self, "falloff")
        ob = _active_mesh(context)
        if ob is not None:
            layout.prop_search(self, "mask_group", ob, "vertex_groups")
        else:
            layout.prop(self, "mask_group")

    def run(self, context, ob):
        return pipeline.build_clusters(
            ob, method=self.method, falloff=self.falloff, mask_group=self.mask_group, context=context
        )


class FACELBS_OT_bake(_FaceOperator, bpy.types.Operator):
    """Bake the track into shape keys FaceLBS.* and their animation, from the vertex groups as they are now"""

    bl_idname = "facelbs.bake"
    bl_label = "Bake"

    def run(self, context, ob):
        return pipeline.bake(ob, scene=context.scene, context=context)


class FACELBS_OT_clear(_FaceOperator, bpy.types.Operator):
    """Remove everything FaceLBS made on the active face (your own keys, groups and animation stay)"""

    bl_idname = "facelbs.clear"
    bl_label = "Clear FaceLBS"

    def run(self, context, ob):
        return pipeline.clear(ob, scene=context.scene)


class FACELBS_OT_set_take(_FaceOperator, bpy.types.Operator):
    """Play this baked take on the face: its action becomes the shape keys' active action"""

    bl_idname = "facelbs.set_take"
    bl_label = "Switch Take"

    take: StringProperty(name="Take", description="Name of the baked take")

    def run(self, context, ob):
        return pipeline.set_take(ob, self.take)


class FACELBS_OT_remove_take(_FaceOperator, bpy.types.Operator):
    """Remove this take's action (and its NLA strips); the other takes stay as they are"""

    bl_idname = "facelbs.remove_take"
    bl_label = "Remove Take"

    take: StringProperty(name="Take", description="Name of the baked take")

    def run(self, context, ob):
        return pipeline.remove_take(ob, self.take)


# Operators only (tests walk them as operators); the file handler registers after them.
CLASSES = (
    FACELBS_OT_import_track,
    FACELBS_OT_snap_feature_points,
    FACELBS_OT_build_clusters,
    FACELBS_OT_bake,
    FACELBS_OT_set_take,
    FACELBS_OT_remove_take,
    FACELBS_OT_clear,
)

FILE_HANDLERS = (FACELBS_FH_marker_track,)
