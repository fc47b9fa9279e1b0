"""Live mode: while ``Object.facelbs.live`` is on, a finished weight-paint stroke or an edited marker
curve re-bakes only what it changed (``bake(ob, groups=..., markers=...)``). It hangs on Blender's
depsgraph notifications, so nothing runs while nothing changes.

A face is *armed* when live is switched on in this session (the panel or Python, the bpy module
included), or when a file is loaded with it on in a session with a UI (``load_post``). A background
process (a farm node) that opens a live file arms nothing, so it re-bakes nothing by itself.

What is watched: the face's active vertex group and its mirror (what Weight Paint paints), and the
curves of its marker empties. A script that writes other groups calls ``pipeline.bake(ob,
groups=[...])``. A re-bake is not an undo step of its own: after an undo or redo the keys are
compared with the groups and curves again and re-baked where they differ (the comparison is exact
and stateless, so it is right whatever the undo restored).
"""

from __future__ import annotations

import time

import bpy
from bpy.app.handlers import persistent

from ..core.deform.weights import GROUP_PREFIX
from ..core.errors import FaceLBSError
from .bake import bake, take_is_solved
from .faceobjects import marker_empties

# session_uid -> name of the armed faces (the name to find it fast, the uid to follow a rename).
_armed: dict = {}
_busy = False
# (face, keys re-baked, seconds) of this session's live re-bakes, newest last: the panel's and the tests' record.
history: list = []
_HISTORY = 200
# Modal operators still running (a stroke, a drag): the face is re-baked once they end.
_UNFINISHED = ("PAINT_OT_", "SCULPT_OT_", "TRANSFORM_OT_")


def toggled(ob) -> None:
    """The ``live`` property's update: arm the face (bringing its keys up to date) or disarm it."""
    if ob.facelbs.live:
        _armed[ob.session_uid] = ob.name
        _rebake(ob, _watched_groups(ob, every=True), [m.name for m in ob.facelbs.markers])
    else:
        _armed.pop(ob.session_uid, None)
        ob.facelbs.live_status = ""


def arm_loaded() -> int:
    """Arm every face of the file with live on (what load_post does in a session with a UI); how many."""
    _armed.clear()
    for ob in bpy.data.objects:
        if ob.type == "MESH" and ob.facelbs.live:
            _armed[ob.session_uid] = ob.name
    return len(_armed)


def armed_faces() -> list:
    """The armed faces that still exist (renamed ones followed, deleted ones disarmed)."""
    out = []
    for uid, name in list(_armed.items()):
        ob = bpy.data.objects.get(name)
        if ob is None or ob.session_uid != uid:
            ob = next((o for o in bpy.data.objects if o.session_uid == uid), None)
            if ob is None:
                del _armed[uid]
                continue
            _armed[uid] = ob.name
        if ob.facelbs.live:
            out.append(ob)
    return out


def _watched_groups(ob, every=False) -> list:
    """The face's FP groups a stroke may have changed: the active one and its mirror (every: all)."""
    vg = ob.vertex_groups
    if every:
        return [g.name for g in vg if g.name.startswith(GROUP_PREFIX)]
    act = vg.active
    if act is None:
        return []
    names = {act.name, bpy.utils.flip_name(act.name)}
    return [n for n in names if n in vg and n.startswith(GROUP_PREFIX)]


def _unfinished() -> bool:
    wm = bpy.context.window_manager
    for win in wm.windows if wm is not None else ():
        if any(op.bl_idname.startswith(_UNFINISHED) for op in win.modal_operators):
            return True
        screen = win.screen
        if screen is not None and screen.is_animation_playing:
            return True
    return False


def _rebake(ob, groups, markers) -> None:
    global _busy
    if markers and take_is_solved(ob):
        # A solved take's FaceLBS keys hold the residual: new marker motion needs the solve again.
        ob.facelbs.live_status = "Live: this take is solved onto shape keys: solve again after editing markers"
        markers = []
    if not groups and not markers:
        return
    _busy = True
    t0 = time.perf_counter()
    try:
        res = bake(ob, groups=groups, markers=markers)
    except FaceLBSError as e:
        ob.facelbs.live_status = f"Live: {e}"
        return
    finally:
        _busy = False
    keys = res.info["keys"]
    if keys or not res.info["partial"]:
        dt = time.perf_counter() - t0
        history.append((ob.name, list(keys), dt))
        del history[:-_HISTORY]
        ob.facelbs.live_status = f"Live: {res.message} ({dt * 1e3:.0f} ms)"


def _changes(faces, depsgraph) -> list:
    """[(face, geometry updated, markers whose curves were edited)] from one depsgraph update."""
    ids = {u.id.original.as_pointer(): u for u in depsgraph.updates}
    out = []
    actions = {p for p, u in ids.items() if isinstance(u.id, bpy.types.Action)}
    for ob in faces:
        geo = any((u := ids.get(idb.as_pointer())) is not None and u.is_updated_geometry for idb in (ob, ob.data))
        edited = []
        if actions:
            for m, e in marker_empties(ob).items():
                adt = e.animation_data
                if adt is not None and adt.action is not None and adt.action.as_pointer() in actions:
                    edited.append(m)
        if geo or edited:
            out.append((ob, geo, edited))
    return out


@persistent
def on_depsgraph_update(scene, depsgraph) -> None:
    if _busy or not _armed or _unfinished():
        return
    faces = [ob for ob in armed_faces() if scene.objects.get(ob.name) is not None]
    for ob, geo, edited in _changes(faces, depsgraph):
        _rebake(ob, _watched_groups(ob) if geo else [], edited)


@persistent
def on_undo(*_args) -> None:
    """After undo or redo: the keys checked against what the restored groups and curves now ask for."""
    if _busy or not _armed:
        return
    for ob in armed_faces():
        _rebake(ob, _watched_groups(ob), [m.name for m in ob.facelbs.markers])


@persistent
def on_load(*_args) -> None:
    _armed.clear()
    if not bpy.app.background:
        arm_loaded()


_HANDLERS = (
    ("depsgraph_update_post", on_depsgraph_update),
    ("undo_post", on_undo),
    ("redo_post", on_undo),
    ("load_post", on_load),
)


def register() -> None:
    for kind, fn in _HANDLERS:
        lst = getattr(bpy.app.handlers, kind)
        if fn not in lst:
            lst.append(fn)


def unregister() -> None:
    for kind, fn in reversed(_HANDLERS):
        lst = getattr(bpy.app.handlers, kind)
        while fn in lst:
            lst.remove(fn)
    _armed.clear()
