"""Extract from Video: face markers found in a video or image sequence (addon.core.video), written
into a movie clip for inspection and imported onto the active face through the 2D path.

The operator is modal in the UI (a window-manager timer runs MarkerExtraction.step for about
50 ms per TIMER event, progress in the status bar and the header, Esc or right-click
cancels) and synchronous in background mode (tests, the command line). Both use the helpers
below: open_extraction -> run_steps (or step by step) -> apply_track.
"""

from __future__ import annotations

import os

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from ..core.capture import mapping as core_mapping
from ..core.capture import video
from ..core.capture.media import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS
from ..core.capture.readers.common import OptionError
from ..core.errors import FaceLBSError
from ..core.track import Track
from . import clip as clipmod
from . import pipeline
from .operators import FaceOperator, active_mesh
from .progress import Progress

VIDEO_GLOB = ";".join(f"*{e}" for e in dict.fromkeys(VIDEO_EXTENSIONS + IMAGE_EXTENSIONS))

COLOR_ITEMS = (
    ("AUTO", "Auto", "Bright or coloured dots (whichever stands out from the skin)"),
    ("BRIGHT", "Bright", "Dots brighter than the skin (white paint, retro-reflective markers)"),
    ("DARK", "Dark", "Dots darker than the skin"),
) + tuple((c.upper(), c.capitalize(), f"{c.capitalize()} face paint") for c in video.COLORS)

LAYOUT_NONE = "NONE"
LAYOUT_ITEMS = ((LAYOUT_NONE, "None", "Name the markers M01, M02, ... in reading order"),) + tuple(
    (p, p, f"Name the markers by the shipped preset {p!r} (its 33-marker face layout)")
    for p in core_mapping.list_presets()
)

# Seconds of work per TIMER event: short enough that the UI stays responsive.
STEP_SECONDS = 0.05
CLIP_OBJECT = ""  # the clip's camera tracking object (what the Movie Clip Editor shows first)


def extraction_options(
    *, color="AUTO", min_radius=2.0, max_radius=0.0, threshold=0.0, neutral_frame=0, layout=LAYOUT_NONE
) -> dict:
    """Operator values -> MarkerExtraction options (0 = automatic for max_radius and threshold)."""
    return dict(
        color=color.lower(),
        min_radius=float(min_radius),
        max_radius=float(max_radius) if max_radius > 0 else None,
        threshold=float(threshold) if threshold > 0 else None,
        neutral_frame=int(neutral_frame),
        layout=None if layout == LAYOUT_NONE else layout,
    )


def open_extraction(path, *, default_rate=None, **options) -> video.MarkerExtraction:
    """A MarkerExtraction on ``path``; every problem (no file, codec, bad option) is a FaceLBSError."""
    if not path:
        raise FaceLBSError("no video file given")
    path = bpy.path.abspath(path)
    if not os.path.exists(path):
        raise FaceLBSError("the file does not exist", path=path)
    try:
        return video.MarkerExtraction(path, default_rate=default_rate, **extraction_options(**options))
    except OptionError as e:
        raise FaceLBSError(str(e), path=path) from None


def run_steps(ex, progress=None, max_seconds=STEP_SECONDS) -> Track:
    """Run an extraction to its Track. progress(fraction) after each step; returning False cancels:
    the extraction is closed and ExtractionCancelled raised."""
    try:
        while ex.step(max_seconds=max_seconds):
            if progress is not None and progress(ex.fraction) is False:
                raise video.ExtractionCancelled("Extraction cancelled", path=ex.path)
        return ex.result()
    finally:
        ex.close()


def apply_track(context, ob, track, *, write_clip=True, neutral_frame=0, set_scene_rate=False) -> pipeline.Result:
    """The extracted Track onto ``ob`` (pipeline.import_track_data, align AUTO: the 2D path), keyed
    from the scene's start frame; with write_clip the footage is loaded as a movie clip starting
    on that frame too, its tracks one per marker (clip.write_clip_tracks)."""
    scene = context.scene
    result = pipeline.import_track_data(
        ob,
        track,
        align="AUTO",
        neutral_frame=neutral_frame,
        scene=scene,
        context=context,
        set_scene_rate=set_scene_rate,
        frame_start=scene.frame_start,
    )
    if not write_clip:
        return result
    try:
        mc = bpy.data.movieclips.load(track.source, check_existing=False)
    except RuntimeError as e:
        # The markers are on the face already; only the inspection copy is missing.
        result.warnings.append(f"the markers are imported, but Blender cannot open {track.source} as a movie clip: {e}")
        return result
    mc.frame_start = scene.frame_start
    clipmod.write_clip_tracks(mc, track, CLIP_OBJECT, frame_start=scene.frame_start)
    result.message += (
        f"; movie clip {mc.name!r} holds the {track.n_markers} tracks (fix them in the "
        f"Movie Clip Editor, then Import Clip Tracks)"
    )
    return result


class FACELBS_OT_extract_video(FaceOperator, bpy.types.Operator):
    """Find the face's marker dots in a video or image sequence, track them and import them onto the active
    face (Esc cancels)"""

    bl_idname = "facelbs.extract_video"
    bl_label = "Extract from Video"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(
        name="File Path",
        subtype="FILE_PATH",
        options={"SKIP_SAVE"},
        description="A video, or one image of a numbered image sequence",
    )
    filter_glob: StringProperty(default=VIDEO_GLOB, options={"HIDDEN"})
    color: EnumProperty(name="Dot Colour", items=COLOR_ITEMS, default="AUTO")
    min_radius: FloatProperty(
        name="Min Radius",
        default=2.0,
        min=0.5,
        soft_max=50.0,
        subtype="PIXEL",
        description="Smallest dot radius, in pixels of the video",
    )
    max_radius: FloatProperty(
        name="Max Radius",
        default=0.0,
        min=0.0,
        soft_max=200.0,
        subtype="PIXEL",
        description="Largest dot radius in pixels (0: 2% of the frame's shorter side)",
    )
    threshold: FloatProperty(
        name="Threshold",
        default=0.0,
        min=0.0,
        max=255.0,
        description="How much a dot must stand out from the skin, 0-255 (0: from the first frame's noise)",
    )
    neutral_frame: IntProperty(
        name="Neutral Frame",
        default=0,
        min=0,
        description="Index (from 0) of the video frame where the face is at rest; its dots are the markers",
    )
    layout: EnumProperty(
        name="Layout", items=LAYOUT_ITEMS, default=LAYOUT_NONE, description="Name the markers after a marker layout"
    )
    write_clip: BoolProperty(
        name="Write Movie Clip",
        default=True,
        description="Also load the video as a movie clip with one track per marker, to "
        "inspect and fix them in the Movie Clip Editor (then Import Clip "
        "Tracks)",
    )
    set_scene_rate: BoolProperty(
        name="Set Scene Rate",
        default=False,
        description="Set the scene's frame rate to the video's, so each video frame "
        "is one scene frame (as the movie clip plays)",
    )

    def invoke(self, context, event):
        if self.filepath:
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        for name in (
            "color",
            "min_radius",
            "max_radius",
            "threshold",
            "neutral_frame",
            "layout",
            "write_clip",
            "set_scene_rate",
        ):
            layout.prop(self, name)

    def _options(self):
        return dict(
            color=self.color,
            min_radius=self.min_radius,
            max_radius=self.max_radius,
            threshold=self.threshold,
            neutral_frame=self.neutral_frame,
            layout=self.layout,
        )

    def _finish(self, context, ob_name, track):
        ob = bpy.data.objects.get(ob_name)
        if ob is None or ob.type != "MESH":
            raise FaceLBSError(f"the face {ob_name!r} is gone")
        result = apply_track(
            context,
            ob,
            track,
            write_clip=self.write_clip,
            neutral_frame=self.neutral_frame,
            set_scene_rate=self.set_scene_rate,
        )
        for w in result.warnings:
            self.report({"WARNING"}, w)
        self.report({"INFO"}, result.message)
        return {"FINISHED"}

    def execute(self, context):
        ob = active_mesh(context)
        try:
            ex = open_extraction(self.filepath, default_rate=pipeline.scene_fps(context.scene), **self._options())
        except FaceLBSError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        if bpy.app.background or context.window is None:
            try:
                with Progress(1000, context) as p:
                    track = run_steps(ex, progress=lambda f: p.update(int(f * 1000)))
                return self._finish(context, ob.name, track)
            except FaceLBSError as err:
                self.report({"ERROR"}, str(err))
                return {"CANCELLED"}
        self._ex, self._ob_name = ex, ob.name
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.01, window=context.window)
        wm.progress_begin(0, 1000)
        wm.modal_handler_add(self)
        self._status(context, 0.0)
        return {"RUNNING_MODAL"}

    def _status(self, context, fraction):
        text = (
            None
            if fraction is None
            else (
                f"Extracting markers from {os.path.basename(self._ex.path)}: "
                f"{100 * fraction:.0f}%  (frame {self._ex.frames_read})   Esc: cancel"
            )
        )
        if context.area is not None:
            context.area.header_text_set(text)
        if context.workspace is not None:
            context.workspace.status_text_set(text)

    def _stop(self, context):
        self._ex.close()
        if self._timer is None:  # stopped already
            return
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        self._timer = None
        wm.progress_end()
        self._status(context, None)

    def modal(self, context, event):
        if event.type in {"ESC", "RIGHTMOUSE"} and event.value == "PRESS":
            self._stop(context)
            self.report({"WARNING"}, "Extraction cancelled")
            return {"CANCELLED"}
        if event.type != "TIMER" or event.timer is not self._timer:
            return {"PASS_THROUGH"}
        try:
            if self._ex.step(max_seconds=STEP_SECONDS):
                context.window_manager.progress_update(int(self._ex.fraction * 1000))
                self._status(context, self._ex.fraction)
                return {"RUNNING_MODAL"}
            track = self._ex.result()
            self._stop(context)
            return self._finish(context, self._ob_name, track)
        except FaceLBSError as err:
            self._stop(context)
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}

    def cancel(self, context):
        # Blender ends the operator (window closed, file loaded): free the decoder.
        self._stop(context)


CLASSES = (FACELBS_OT_extract_video,)
