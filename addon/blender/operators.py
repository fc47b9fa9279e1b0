"""Operators: thin wrappers over pipeline.py on the active mesh object."""

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty

from ..core.capture import readers
from ..core.deform.shapes import CURVATURE_FIXED, SMOOTHING, SPARSITY
from ..core.errors import FaceLBSError
from . import options_ui, pipeline
from .clusters import FALLOFF, METHOD
from .props import FALLOFF_ITEMS, METHOD_ITEMS
from .smoothing import RINGS, marker_groups


def _track_glob() -> str:
    # Every extension a registered reader claims; the reader is still picked by content.
    exts = dict.fromkeys(e.lower() for r in readers.readers() for e in r.extensions)
    return ";".join(f"*{e}" for e in exts) or "*.csv"


def active_mesh(context) -> object:
    ob = context.active_object
    return ob if ob is not None and ob.type == "MESH" else None


class FaceOperator:
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if active_mesh(context) is None:
            cls.poll_message_set("Select a mesh object (the face)")
            return False
        return True

    def execute(self, context):
        ob = active_mesh(context)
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


class FACELBS_OT_import_track(FaceOperator, bpy.types.Operator):
    """Import a marker track (C3D, TRC, Motive or plain CSV) onto the active face as animated empties"""

    bl_idname = "facelbs.import_track"
    bl_label = "Import Track"

    # SKIP_SAVE: a remembered path would make the next menu call skip the file browser (see invoke).
    filepath: StringProperty(name="File Path", subtype="FILE_PATH", options={"SKIP_SAVE"})
    filter_glob: StringProperty(default=_track_glob(), options={"HIDDEN"})
    # The import options themselves are added below from their one declaration (options_ui).

    def invoke(self, context, event):
        if self.filepath:
            # Dropped on the 3D View (FACELBS_FH_marker_track): the file is known, ask for the options.
            return context.window_manager.invoke_props_dialog(
                self, width=360, title="Import Facial Marker Track", confirm_text="Import"
            )
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def draw(self, context):
        options_ui.draw_import_options(self, self.layout)

    def run(self, context, ob):
        if not self.filepath:
            raise FaceLBSError("no track file given")
        return pipeline.import_track(ob, self.filepath, options_ui.options_of(self), scene=context.scene,
                                     context=context)  # fmt: skip


options_ui.add_properties(FACELBS_OT_import_track, options_ui.import_properties())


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
        return area is not None and area.type == "VIEW_3D" and active_mesh(context) is not None


def _menu_text() -> str:
    # Each reader's main extension (first listed), from the registry; the video reader reads images too.
    exts = dict.fromkeys(r.extensions[0] for r in readers.readers() if r.extensions)
    return f"Facial Marker Track ({', '.join(sorted(exts))}, ...)"


IMPORT_MENU_TEXT = _menu_text()
VIDEO_MENU_TEXT = "Facial Markers from Video (.mp4, .mov, images, ...)"


def menu_func_import(self, context) -> None:
    """File > Import entries (appended to TOPBAR_MT_file_import on register)."""
    self.layout.operator(FACELBS_OT_import_track.bl_idname, text=IMPORT_MENU_TEXT)
    # Videos also import through the entry above; this one shows progress and can be cancelled.
    self.layout.operator("facelbs.extract_video", text=VIDEO_MENU_TEXT)


class FACELBS_OT_snap_feature_points(FaceOperator, bpy.types.Operator):
    """Move every feature point onto the face vertex nearest to it"""

    bl_idname = "facelbs.snap_feature_points"
    bl_label = "Snap Feature Points"

    def run(self, context, ob):
        return pipeline.snap_feature_points(ob)


class FACELBS_OT_build_clusters(FaceOperator, bpy.types.Operator):
    """Cluster the face around the feature points and write the weights as vertex groups FP.*"""

    bl_idname = "facelbs.build_clusters"
    bl_label = "Build Clusters"

    method: EnumProperty(name="Method", items=METHOD_ITEMS, default=METHOD)
    falloff: EnumProperty(name="Falloff", items=FALLOFF_ITEMS, default=FALLOFF)
    mask_group: StringProperty(
        name="Mask Group", description="Only vertices in this vertex group are clustered (empty: all)"
    )
    replace_painted: BoolProperty(
        name="Replace Painted",
        default=False,
        description="Rebuild the groups you painted too (off: a group you painted since it was built stays)",
    )

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "method")
        layout.prop(self, "falloff")
        ob = active_mesh(context)
        if ob is not None:
            layout.prop_search(self, "mask_group", ob, "vertex_groups")
        else:
            layout.prop(self, "mask_group")
        layout.prop(self, "replace_painted")

    def run(self, context, ob):
        return pipeline.build_clusters(ob, method=self.method, falloff=self.falloff, mask_group=self.mask_group,
                                       replace_painted=self.replace_painted, context=context)  # fmt: skip


class FACELBS_OT_smooth_weights(FaceOperator, bpy.types.Operator):
    """Smooth the FP groups you painted as Build Clusters smooths its own: the feature points kept, weights in
    [0, 1] summing to at most 1, nothing across the lip gap or onto another part; the take re-baked"""

    bl_idname = "facelbs.smooth_weights"
    bl_label = "Smooth Weights"

    which: EnumProperty(
        name="Groups",
        items=(
            ("ACTIVE", "Active Group", "The active vertex group (a marker's FP group)"),
            ("ALL", "All Groups", "Every FP group of the track's markers"),
        ),
        default="ACTIVE",
    )
    rings: FloatProperty(
        name="Reach", default=RINGS, min=0.25, soft_max=8.0, description="How far the smoothing reaches, in edge rings"
    )

    def run(self, context, ob):
        groups = None
        if self.which == "ACTIVE":
            g = ob.vertex_groups.active
            if g is None or g.name not in marker_groups(ob):
                raise FaceLBSError(
                    "the active vertex group is not a marker's FP group: pick one (Object Data > Vertex Groups) "
                    "or smooth all groups"
                )
            groups = [g.name]
        return pipeline.smooth_weights(ob, groups=groups, rings=self.rings)


class FACELBS_OT_bake(FaceOperator, bpy.types.Operator):
    """Bake the track into shape keys FaceLBS.* and their animation, from the vertex groups as they are now"""

    bl_idname = "facelbs.bake"
    bl_label = "Bake"

    def run(self, context, ob):
        return pipeline.bake(ob, scene=context.scene, context=context)


class FACELBS_OT_solve_shapes(FaceOperator, bpy.types.Operator):
    """Key the face's own shape keys (ARKit, FACS, sculpted expressions) to follow the take, optionally with
    the rest baked on top by LBS"""

    bl_idname = "facelbs.solve_shapes"
    bl_label = "Solve Shape Keys"

    keys: StringProperty(
        name="Keys",
        description="Comma-separated shape keys to solve for (empty: every key the markers can see; "
        "ARKIT: ARKit's 52 in any spelling)",
    )
    residual: EnumProperty(
        name="Residual",
        items=(
            ("NONE", "None", "The shape keys alone"),
            ("LBS", "LBS", "What the shape keys cannot explain is baked on top with the clusters (FaceLBS keys)"),
        ),
        default="NONE",
    )
    smoothing: FloatProperty(
        name="Smoothing", default=SMOOTHING, min=0.0, soft_max=10.0, description="Penalty on the weights' change"
    )
    auto_curvature: BoolProperty(
        name="Curvature from Noise",
        default=True,
        description="Choose the penalty on the weights' bending from the take's own marker noise (cross-validation)",
    )
    curvature: FloatProperty(
        name="Curvature",
        default=CURVATURE_FIXED,
        min=0.0,
        soft_max=200.0,
        description="Penalty on the weights' bending, when not chosen from the noise",
    )
    sparsity: FloatProperty(
        name="Sparsity", default=SPARSITY, min=0.0, soft_max=0.1, description="Penalty on the weights' sum (fewer keys)"
    )

    def run(self, context, ob):
        return pipeline.solve_shapes(
            ob, keys=self.keys, residual=self.residual, smoothing=self.smoothing, sparsity=self.sparsity,
            curvature=None if self.auto_curvature else self.curvature,
            scene=context.scene, context=context,
        )  # fmt: skip


class FACELBS_OT_clear(FaceOperator, bpy.types.Operator):
    """Remove everything FaceLBS made on the active face (your own keys, groups and animation stay)"""

    bl_idname = "facelbs.clear"
    bl_label = "Clear FaceLBS"

    def run(self, context, ob):
        return pipeline.clear(ob, scene=context.scene)


class FACELBS_OT_set_take(FaceOperator, bpy.types.Operator):
    """Play this baked take on the face: its action becomes the shape keys' active action"""

    bl_idname = "facelbs.set_take"
    bl_label = "Switch Take"

    take: StringProperty(name="Take", description="Name of the baked take")

    def run(self, context, ob):
        return pipeline.set_take(ob, self.take)


class FACELBS_OT_remove_take(FaceOperator, bpy.types.Operator):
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
    FACELBS_OT_smooth_weights,
    FACELBS_OT_bake,
    FACELBS_OT_solve_shapes,
    FACELBS_OT_set_take,
    FACELBS_OT_remove_take,
    FACELBS_OT_clear,
)

FILE_HANDLERS = (FACELBS_FH_marker_track,)
