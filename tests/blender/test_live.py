"""Live mode: with Object.facelbs.live on, a weight change or an edited marker curve re-bakes exactly
the keys it changed, once; undo restores weights and keys together; a reloaded file comes back live
in a session with a UI, and a background process that opens it re-bakes nothing."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blhelpers import evaluated_coords  # noqa: E402
from test_pipeline import FRAMES, reference  # noqa: E402
from test_rebake import baked, changed, own_keys  # noqa: E402, F401

from addon.blender import anim, live, pipeline  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def settle():
    """What the UI does after an edit: evaluate the depsgraph (the live handler runs after it)."""
    bpy.context.view_layer.update()


def pipeline_weights(ob, group):
    from addon.blender import vgroups

    return vgroups.read_groups(ob, [group])[:, 0]


def follows_groups(ob, rest, names, dF):
    for k in FRAMES:
        np.testing.assert_allclose(evaluated_coords(ob, 1 + k), reference(ob, rest, names, dF[k]), atol=1e-5)


@pytest.fixture
def live_face(baked):
    baked[0].facelbs.live = True
    yield baked
    for ob in bpy.data.objects:  # (the test may have renamed, removed or reloaded the face)
        if ob.type == "MESH" and ob.facelbs.live:
            ob.facelbs.live = False
    assert live.arm_loaded() == 0
    live.history.clear()


def test_a_weight_change_rebakes_its_key_once(live_face):
    ob, rest, names, pos = live_face
    before, n = own_keys(ob), len(live.history)
    g = ob.vertex_groups[f"FP.{names[0]}.X"]
    ob.vertex_groups.active_index = g.index
    g.add([0, 1, 2, 3], 0.8, "REPLACE")
    settle()
    assert [h[1] for h in live.history[n:]] == [[f"FaceLBS.{names[0]}.X"]]
    assert changed(own_keys(ob), before) == {f"FaceLBS.{names[0]}.X"}
    assert "Re-baked 1 of" in ob.facelbs.live_status
    settle()  # its own write is no change of weights: nothing more
    assert len(live.history) == n + 1
    follows_groups(ob, rest, names, pos - pos[0])


def test_weight_paint_operators_rebake(live_face):
    ob, rest, names, pos = live_face
    g = ob.vertex_groups[f"FP.{names[2]}.Z"]
    ob.vertex_groups.active_index = g.index
    n = len(live.history)
    bpy.ops.object.mode_set(mode="WEIGHT_PAINT")
    try:
        assert bpy.ops.object.vertex_group_smooth(group_select_mode="ACTIVE", factor=1.0, repeat=3) == {"FINISHED"}
        settle()
        assert [h[1] for h in live.history[n:]] == [[f"FaceLBS.{names[2]}.Z"]]
        follows_groups(ob, rest, names, pos - pos[0])
        # Fill the active group with the brush's weight (every vertex: no selection mask).
        assert bpy.ops.paint.weight_set() == {"FINISHED"}
        settle()
        assert [h[1] for h in live.history[n:]] == [[f"FaceLBS.{names[2]}.Z"]] * 2
        assert np.ptp(pipeline_weights(ob, g.name)) == 0.0
        follows_groups(ob, rest, names, pos - pos[0])
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")


def test_an_edited_marker_curve_rebakes_its_keys(live_face):
    ob, rest, names, pos = live_face
    n = len(live.history)
    e = pipeline.marker_empties(ob)[names[3]]
    edited = pos.copy()
    edited[:, 3, 1] = pos[0, 3, 1] + 1.5 * (pos[:, 3, 1] - pos[0, 3, 1])
    anim.write_fcurve(e, "location", 1, 1 + np.arange(len(pos)), edited[:, 3, 1])
    settle()
    assert [h[1] for h in live.history[n:]] == [[f"FaceLBS.{names[3]}.Y"]]
    follows_groups(ob, rest, names, edited - edited[0])


def test_undo_restores_weights_and_keys(live_face):
    ob, rest, names, pos = live_face
    name = ob.name
    g = ob.vertex_groups[f"FP.{names[1]}.Y"]
    ob.vertex_groups.active_index = g.index
    bpy.ops.ed.undo_push(message="before")
    keys0 = own_keys(ob)
    g.add(list(range(20)), 0.05, "REPLACE")
    settle()
    assert live.history[-1][1] == [f"FaceLBS.{names[1]}.Y"]
    bpy.ops.ed.undo_push(message="painted")
    bpy.ops.ed.undo()
    ob = bpy.data.objects[name]
    assert not changed(own_keys(ob), keys0)
    follows_groups(ob, rest, names, pos - pos[0])
    bpy.ops.ed.redo()
    ob = bpy.data.objects[name]
    assert changed(own_keys(ob), keys0) == {f"FaceLBS.{names[1]}.Y"}
    follows_groups(ob, rest, names, pos - pos[0])
    # Still live after undo and redo.
    n = len(live.history)
    ob.vertex_groups[f"FP.{names[1]}.Y"].add([30], 0.9, "REPLACE")
    settle()
    assert [h[1] for h in live.history[n:]] == [[f"FaceLBS.{names[1]}.Y"]]


def test_renamed_face_stays_live_and_a_deleted_one_stops(live_face):
    ob, rest, names, pos = live_face
    ob.name = "Renamed"
    g = ob.vertex_groups[f"FP.{names[0]}.Y"]
    ob.vertex_groups.active_index = g.index
    n = len(live.history)
    g.add([5], 0.9, "REPLACE")
    settle()
    assert [h[1] for h in live.history[n:]] == [[f"FaceLBS.{names[0]}.Y"]]
    assert [f.name for f in live.armed_faces()] == ["Renamed"]
    # Out of the scene: nothing happens to it; back in, it is live again.
    scene = bpy.context.scene
    scene.collection.objects.unlink(ob)
    g.add([6], 0.9, "REPLACE")
    settle()
    assert len(live.history) == n + 1
    scene.collection.objects.link(ob)
    g.add([6], 0.8, "REPLACE")
    settle()
    assert [h[1] for h in live.history[n:]] == [[f"FaceLBS.{names[0]}.Y"]] * 2
    bpy.data.objects.remove(ob)
    settle()
    assert live.armed_faces() == []


def test_reload_keeps_live_in_the_ui_and_background_rebakes_nothing(live_face, tmp_path):
    ob, rest, names, pos = live_face
    path = tmp_path / "live.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    assert live.on_depsgraph_update in bpy.app.handlers.depsgraph_update_post  # persistent
    ob = bpy.data.objects["Face"]
    assert ob.facelbs.live and live.armed_faces() == []  # this process is a background one
    g = ob.vertex_groups[f"FP.{names[0]}.X"]
    ob.vertex_groups.active_index = g.index
    before, n = own_keys(ob), len(live.history)
    g.add([7], 0.9, "REPLACE")
    settle()
    assert len(live.history) == n and not changed(own_keys(ob), before)
    # What load_post does in a session with a UI.
    assert live.arm_loaded() == 1
    g.add([8], 0.9, "REPLACE")
    settle()
    assert [h[1] for h in live.history[n:]] == [[f"FaceLBS.{names[0]}.X"]]
    follows_groups(ob, rest, names, pos - pos[0])


def test_a_farm_process_opening_a_live_file_rebakes_nothing(live_face, tmp_path):
    ob, rest, names, pos = live_face
    path = tmp_path / "live.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    script = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        import bpy, numpy as np, addon
        addon.register()
        bpy.ops.wm.open_mainfile(filepath={str(path)!r})
        ob = bpy.data.objects["Face"]
        kb = ob.data.shape_keys.key_blocks["FaceLBS.{names[0]}.X"]
        co0 = np.empty(3 * len(ob.data.vertices), np.float32); kb.points.foreach_get("co", co0)
        g = ob.vertex_groups["FP.{names[0]}.X"]
        ob.vertex_groups.active_index = g.index
        g.add([0, 1, 2], 1.0, "REPLACE")
        bpy.context.view_layer.update()
        co1 = np.empty_like(co0); kb.points.foreach_get("co", co1)
        print("LIVE", ob.facelbs.live, "SAME", bool(np.array_equal(co0, co1)))
        addon.unregister()
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert "LIVE True SAME True" in out.stdout, out.stdout + out.stderr
