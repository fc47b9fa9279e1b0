"""Movie-clip tracks: Blender's 2D tracks (Movie Clip Editor) as a FaceLBS Track, and back.

Coordinates. Blender stores a marker as ``co`` normalised to the frame
(0..1, origin at the bottom-left corner, y up) plus the track's ``offset``
(the tracked point relative to the pattern, also normalised). A Track from a
clip is in pixels of the clip, y up as Blender shows it:
``x = (co.x + offset.x) * width``, ``y = (co.y + offset.y) * height``, so the
bottom-left corner of the frame is (0, 0), pixel (col, row) spans
[col, col + 1) and the top-down image row of a point is ``height - y``.
``units='px'``, ``up_axis='Y'``; y up is also what the pipeline's 2D mapping
(x -> X, y -> Z) needs for the face to stand upright.

Frames. Markers live on clip frames (1 = the footage's first frame); scene
frame = clip frame + clip.frame_start - 1. A Track's index i is scene frame
``first_frame + i``; it spans every frame on which one of the read tracks has a
marker, muted or not. Only stored markers are samples: a frame with no marker
(Blender would show the previous marker there) or with a muted marker is a gap
(NaN). Nothing is interpolated or invented.

Rate. ``clip.fps`` for movie files (``rate_from_file`` True); image sequences
have none, so the scene's fps is used (``rate_from_file`` False, with a
warning). Blender plays one clip frame per scene frame whatever the rates.
"""

from __future__ import annotations

import bpy
import numpy as np
from bpy.props import BoolProperty, StringProperty

from ..core.capture.video.tracking import DOUBTFUL
from ..core.errors import FaceLBSError
from ..core.track import Track
from . import options_ui, pipeline
from .operators import FaceOperator

FORMAT = "movieclip"

# Blender's marker frame range (MAXFRAME); insert_frame clamps outside it.
_MIN_CLIP_FRAME = 0
_MAX_CLIP_FRAME = 1048574
# Blender truncates track names past 63 bytes (MAX_NAME 64).
_MAX_NAME_BYTES = 63


# ---------------------------------------------------------------- helpers


def _where(clip, obj=None) -> str:
    s = f"movie clip {clip.name!r}"
    return s if obj is None else f"{s}, tracking object {obj.name!r}"


def _camera_object(clip):
    for obj in clip.tracking.objects:
        if obj.is_camera:
            return obj
    raise FaceLBSError(f"{_where(clip)} has no camera tracking object")


def _tracking_object(clip, name, *, create=False):
    """The named tracking object, the camera for None/''; ``create`` adds a missing one."""
    if not name:
        return _camera_object(clip)
    obj = clip.tracking.objects.get(name)
    if obj is not None:
        return obj
    if create:
        obj = clip.tracking.objects.new(name)
        if obj.name != name:  # Blender renamed it (too long): the caller could not find it again
            clip.tracking.objects.remove(obj)
            raise FaceLBSError(
                f"{_where(clip)}: {name!r} cannot be a tracking object name (longer than {_MAX_NAME_BYTES} bytes)"
            )
        return obj
    have = ", ".join(repr(o.name) for o in clip.tracking.objects)
    raise FaceLBSError(f"{_where(clip)} has no tracking object {name!r} (it has {have})")


def _clip_size(clip):
    w, h = (int(v) for v in clip.size)
    if w <= 0 or h <= 0:
        raise FaceLBSError(f"{_where(clip)}: the footage has no frame size (is the file {clip.filepath!r} missing?)")
    return w, h


def _read_markers(t):
    """(clip frames int64, co float64 (n, 2), muted bool) of one track's stored markers."""
    n = len(t.markers)
    fr = np.empty(n, dtype=np.int32)
    co = np.empty(2 * n, dtype=np.float32)
    mute = np.empty(n, dtype=bool)
    t.markers.foreach_get("frame", fr)
    t.markers.foreach_get("co", co)
    t.markers.foreach_get("mute", mute)
    return fr.astype(np.int64), co.reshape(n, 2).astype(np.float64), mute


# ---------------------------------------------------------------- clip -> Track


def track_from_clip(clip, tracking_object=None, *, selected_only=False, scene=None) -> Track:
    """The 2D tracks of a movie clip as a Track in pixels, y up (see the module notes).

    tracking_object: the name of one of ``clip.tracking.objects``; None or ''
    is the camera (the tracks of the Movie Clip Editor's camera solve).
    selected_only: only the tracks selected in the editor. scene: whose fps
    stands in when the clip has none (image sequences); the context scene if None.
    Raises FaceLBSError when there is nothing to read.
    """
    obj = _tracking_object(clip, tracking_object)
    tracks = [t for t in obj.tracks if t.select or not selected_only]
    if not tracks:
        what = "no selected tracks" if selected_only and len(obj.tracks) else "no tracks"
        raise FaceLBSError(f"{_where(clip, obj)} has {what}")
    w, h = _clip_size(clip)
    size = np.array([w, h], dtype=np.float64)

    data = [_read_markers(t) for t in tracks]
    frames = [fr for fr, _co, _m in data if len(fr)]
    if not frames:
        raise FaceLBSError(f"{_where(clip, obj)}: the tracks have no markers")
    c_first = int(min(fr.min() for fr in frames))
    c_last = int(max(fr.max() for fr in frames))
    pos = np.full((c_last - c_first + 1, len(tracks), 2), np.nan)
    for j, (t, (fr, co, mute)) in enumerate(zip(tracks, data)):
        keep = ~mute
        # offset in float64 too: the point Blender solves with is co + offset.
        off = np.array(t.offset[:], dtype=np.float32).astype(np.float64)
        pos[fr[keep] - c_first, j] = (co[keep] + off) * size

    scene = scene if scene is not None else bpy.context.scene
    scene_rate = pipeline.scene_fps(scene)
    warnings = [
        f"{_where(clip, obj)}: positions are pixels of the {w}x{h} frame, "
        f"y up from the bottom edge (Blender's convention)"
    ]
    clip_rate = float(clip.fps)
    if clip_rate > 0:
        rate, from_file = clip_rate, True
        if abs(clip_rate - scene_rate) > 1e-6 * scene_rate:
            warnings.append(
                f"{_where(clip)} runs at {clip_rate:g} fps, the scene at {scene_rate:g} fps: "
                f"the take keeps the clip's real-time rate, so its keys drift from the clip's "
                f"frames; set the scene to {clip_rate:g} fps to line them up"
            )
    else:
        rate, from_file = scene_rate, False
        warnings.append(f"{_where(clip)} has no frame rate (image sequence): the scene's {scene_rate:g} fps used")
    aspect = float(clip.tracking.camera.pixel_aspect)
    if abs(aspect - 1.0) > 1e-6:
        warnings.append(
            f"{_where(clip)} has a pixel aspect of {aspect:g}: x and y are raw pixels, "
            f"so the image is {aspect:g} times wider than they say"
        )

    return Track(
        names=[t.name for t in tracks],
        positions=pos,
        rate=rate,
        first_frame=c_first + int(clip.frame_start) - 1,
        units="px",
        up_axis="Y",
        source=bpy.path.abspath(clip.filepath, library=clip.library),
        rate_from_file=from_file,
        warnings=warnings,
        format=FORMAT,
    )


# ---------------------------------------------------------------- Track -> clip


def _check_names(clip, names):
    seen = set()
    for m in names:
        if not m:
            raise FaceLBSError(f"{_where(clip)}: a marker has an empty name")
        if m in seen:
            raise FaceLBSError(f"{_where(clip)}: the marker name appears twice in the track", marker=m)
        if len(m.encode()) > _MAX_NAME_BYTES:
            raise FaceLBSError(
                f"{_where(clip)}: the marker name is longer than {_MAX_NAME_BYTES} bytes, Blender would cut it",
                marker=m,
            )
        seen.add(m)


def _marker_rows(ok):
    """Rows to store for one marker: every sample, plus a muted marker at the start of
    each gap and on a trailing gap's last row.

    Blender shows a track's previous marker on frames without one (the first
    before it), so a gap only shows as a gap from a muted marker; the last row's
    muted marker keeps the take's length when every marker ends early.
    """
    gap = ~ok
    gap_start = gap & np.r_[True, ok[:-1]]
    last = np.zeros_like(ok)
    last[-1] = gap[-1]
    rows = np.flatnonzero(ok | gap_start | last)
    return rows, ok[rows]


def _filled(p, ok, fallback):
    """p with each gap row set to the previous sample (the next one before the first)."""
    n = len(ok)
    idx = np.where(ok, np.arange(n), -1)
    prev = np.maximum.accumulate(idx)
    nxt = np.where(ok, np.arange(n), n)
    nxt = np.minimum.accumulate(nxt[::-1])[::-1]
    src = np.where(prev >= 0, prev, nxt)
    out = np.empty_like(p)
    have = src < n
    out[have] = p[src[have]]
    out[~have] = fallback
    return out


def _check_clip_track(clip, track) -> list:
    """The track's marker names, once it is known to fit a movie clip (2D pixels, y up, the clip's rate)."""
    if track.dims != 2:
        raise FaceLBSError(
            f"{_where(clip)}: only 2D tracks go into a movie clip, this one is {track.dims}D", path=track.source or None
        )
    if track.units not in ("px", "unknown"):
        raise FaceLBSError(
            f"{_where(clip)}: the track is in {track.units!r}, a movie clip needs pixels", path=track.source or None
        )
    if track.up_axis == "Z":
        raise FaceLBSError(
            f"{_where(clip)}: a 2D track cannot have Z up; pixels with y up are expected", path=track.source or None
        )
    if track.n_frames == 0 or track.n_markers == 0:
        raise FaceLBSError(f"{_where(clip)}: the track has no samples", path=track.source or None)
    names = [str(m) for m in track.names]
    _check_names(clip, names)
    clip_rate = float(clip.fps)
    if clip_rate > 0 and abs(track.rate - clip_rate) > 1e-6 * clip_rate:
        # One marker per clip frame: another rate would slide them off the footage.
        raise FaceLBSError(
            f"{_where(clip)} runs at {clip_rate:g} fps but the track at {track.rate:g} Hz: "
            f"resample the track to {clip_rate:g} Hz first",
            path=track.source or None,
        )
    return names


def _write_markers(clip, obj, t, m, pj, ok, clip_frames, size, span, doubtful=None):
    """One track's markers from a marker's pixels pj (F, 2): a sample each, a muted one opening each gap;
    a doubtful sample (low confidence) is a muted marker at its place, for the user to review."""
    rows, keep = _marker_rows(ok)
    if doubtful is not None:
        keep = keep & ~doubtful[rows]
    want = clip_frames[rows]
    co = (_filled(pj, ok, 0.5 * size)[rows] / size).astype(np.float32)
    if t is None:
        t = obj.tracks.new(name=m, frame=int(want[0]))
        if t.name != m:
            raise FaceLBSError(f"{_where(clip, obj)}: Blender named the new track {t.name!r}", marker=m)
        old = np.array([int(want[0])])
    else:
        old = _read_markers(t)[0]
    # insert_frame leaves the search area empty; the first marker's is the track's own.
    s_min = tuple(t.markers[0].search_min)
    s_max = tuple(t.markers[0].search_max)
    for f in np.setdiff1d(want, old):
        t.markers.insert_frame(int(f))
    for f in np.setdiff1d(old, want):
        t.markers.delete_frame(int(f))
    got = _read_markers(t)[0]
    if not np.array_equal(got, want):  # Blender keeps markers sorted by frame
        raise FaceLBSError(
            f"{_where(clip, obj)}: Blender did not store the markers of {m!r} on frames {span[0]}-{span[1]}", marker=m
        )
    n = len(want)
    t.markers.foreach_set("co", co.ravel())
    t.markers.foreach_set("mute", ~keep)
    t.markers.foreach_set("search_min", np.tile(np.array(s_min, dtype=np.float32), n))
    t.markers.foreach_set("search_max", np.tile(np.array(s_max, dtype=np.float32), n))
    t.offset = (0.0, 0.0)


def write_clip_tracks(clip, track, tracking_object=None, *, frame_start=None, replace=False) -> list:
    """Write a 2D pixel Track (y up) into a movie clip as one Blender track per marker.

    Row i lands on scene frame ``frame_start + i`` (default ``track.first_frame``,
    track_from_clip's convention), i.e. clip frame ``frame_start + i - clip.frame_start + 1``.
    Each sample becomes a marker (offset 0); each gap starts with a muted marker
    so Blender shows it as a gap; a sample whose ``track.confidence`` is below the
    extractor's DOUBTFUL is written muted (disabled, to review). tracking_object: a name (made if missing) or
    None/'' for the camera. A track of the same name already there is an error
    unless ``replace``, which rewrites its markers. Returns the track names.
    track_from_clip reads the result back exactly (to float32, Blender's storage).
    """
    names = _check_clip_track(clip, track)
    w, h = _clip_size(clip)
    size = np.array([w, h], dtype=np.float64)

    f0 = int(track.first_frame if frame_start is None else frame_start)
    c0 = f0 - int(clip.frame_start) + 1
    c_end = c0 + track.n_frames - 1
    if c0 < _MIN_CLIP_FRAME or c_end > _MAX_CLIP_FRAME:
        raise FaceLBSError(
            f"{_where(clip)}: the track's scene frames {f0}-{f0 + track.n_frames - 1} are clip "
            f"frames {c0}-{c_end}, outside Blender's {_MIN_CLIP_FRAME}-{_MAX_CLIP_FRAME}",
            path=track.source or None,
        )

    obj = _tracking_object(clip, tracking_object, create=True)
    existing = {t.name: t for t in obj.tracks}
    clashes = [m for m in names if m in existing]
    if clashes and not replace:
        raise FaceLBSError(
            f"{_where(clip, obj)} already has tracks "
            f"{', '.join(repr(m) for m in clashes)}: remove them, write into another "
            f"tracking object, or replace them"
        )

    p = np.asarray(track.positions, dtype=np.float64)
    valid = np.isfinite(p).all(axis=2)
    clip_frames = c0 + np.arange(track.n_frames, dtype=np.int64)
    conf = getattr(track, "confidence", None)
    doubtful = valid & (np.asarray(conf) < DOUBTFUL) if conf is not None else None
    for j, m in enumerate(names):
        dj = doubtful[:, j] if doubtful is not None else None
        _write_markers(clip, obj, existing.get(m), m, p[:, j], valid[:, j], clip_frames, size, (c0, c_end), dj)
    clip.update_tag()
    return names


# ---------------------------------------------------------------- operator


class FACELBS_OT_import_clip(FaceOperator, bpy.types.Operator):
    """Import the 2D tracks of a movie clip (Movie Clip Editor) onto the active face, like a track file"""

    bl_idname = "facelbs.import_clip"
    bl_label = "Import Clip Tracks"

    clip: StringProperty(name="Movie Clip", description="The movie clip whose tracks are imported")
    tracking_object: StringProperty(
        name="Tracking Object", description="Tracking object of the clip whose tracks are read (empty: the camera)"
    )
    selected_only: BoolProperty(
        name="Selected Tracks Only", default=False, description="Only the tracks selected in the Movie Clip Editor"
    )
    # align and neutral_frame: the import's own options (added below, options_ui).

    @classmethod
    def poll(cls, context):
        if not super().poll(context):
            return False
        if len(bpy.data.movieclips) == 0:
            cls.poll_message_set("Open a movie clip first (Movie Clip Editor)")
            return False
        return True

    def invoke(self, context, event):
        if not self.clip:
            space = context.space_data
            shown = getattr(space, "clip", None) if space is not None and space.type == "CLIP_EDITOR" else None
            if shown is not None:
                self.clip = shown.name
            elif len(bpy.data.movieclips):
                self.clip = bpy.data.movieclips[0].name
        return context.window_manager.invoke_props_dialog(self)

    def draw(self, context):
        layout = self.layout
        layout.prop_search(self, "clip", bpy.data, "movieclips")
        clip = bpy.data.movieclips.get(self.clip)
        if clip is not None:
            layout.prop_search(self, "tracking_object", clip.tracking, "objects")
        else:
            layout.prop(self, "tracking_object")
        layout.prop(self, "selected_only")
        layout.prop(self, "align")
        layout.prop(self, "neutral_frame")
        row = layout.row(align=True)
        row.prop(self, "reduce_keys")
        sub = row.row(align=True)
        sub.active = self.reduce_keys
        sub.prop(self, "key_tolerance")

    def run(self, context, ob):
        if not self.clip:
            raise FaceLBSError("no movie clip given")
        clip = bpy.data.movieclips.get(self.clip)
        if clip is None:
            raise FaceLBSError(f"there is no movie clip {self.clip!r}")
        tr = track_from_clip(clip, self.tracking_object, selected_only=self.selected_only, scene=context.scene)
        take = clip.name if not self.tracking_object else f"{clip.name}.{self.tracking_object}"
        # Keyed from the clip's own scene frames, so the empties line up with the footage.
        return pipeline.import_track_data(
            ob,
            tr,
            align=self.align,
            neutral_frame=self.neutral_frame,
            reduce_keys=self.reduce_keys,
            key_tolerance=self.key_tolerance,
            scene=context.scene,
            context=context,
            take_name=take,
            frame_start=tr.first_frame,
        )


options_ui.add_properties(
    FACELBS_OT_import_clip,
    options_ui.import_properties(
        ("align", "neutral_frame", "reduce_keys", "key_tolerance"),
        neutral_frame={"description": "Index (from 0) of the track sample where the face is at rest"},
    ),
)

CLASSES = (FACELBS_OT_import_clip,)
