"""Takes: every baked take is its own action FaceLBS.<take> on the face's Key; switching, removing
and re-baking takes never changes what another take plays; the user's own shape-key animation keeps
playing from the NLA throughout; clear leaves nothing of the add-on's."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blhelpers import (  # noqa: E402
    activate,
    dense_weights_from_groups,
    evaluated_coords,
    fcurve_keys,
    make_face,
    mesh_coords,
    synthetic_track,
    write_wide_csv,
)
from bpy_extras import anim_utils  # noqa: E402

from addon.blender import anim, pipeline  # noqa: E402
from addon.core.deform import lbs  # noqa: E402
from addon.core.errors import FaceLBSError  # noqa: E402

N_A, N_B = 12, 9


def _takes(rest):
    """Two takes of the same five markers (same neutral pose), different motion and key sets:
    A never moves M03 on X, B never moves M04 on Z; B moves up to ~2x as far as A."""
    names, a = synthetic_track(rest, n_markers=5, n_frames=N_A, seed=0)
    a[:, 3, 0] = a[0, 3, 0]
    k = (np.arange(N_B) * 5) % N_A
    b = a[0][None] + 2.0 * (a[k] - a[0][None])
    _, extra = synthetic_track(rest, n_markers=5, n_frames=N_B, seed=3)
    b[:, 3, 0] = a[0, 3, 0] + 1.5 * (extra[:, 3, 0] - extra[0, 3, 0])  # B alone moves M03 on X
    b[:, 4, 2] = a[0, 4, 2]
    return names, a, b


def _import(tmp_path, ob, names, pos, stem, **options):
    csv = write_wide_csv(tmp_path / f"{stem}.csv", names, pos)
    activate(ob)
    assert bpy.ops.facelbs.import_track(
        filepath=str(csv), align="NONE", stabilize=False, **options, reduce_keys=False
    ) == {"FINISHED"}
    return csv


def _user_smile(ob, rest):
    """The user's own work: Basis + an animated 'Smile' key (their action on the Key)."""
    ob.shape_key_add(name="Basis", from_mix=False)
    smile = ob.shape_key_add(name="Smile", from_mix=False)
    off = np.zeros_like(rest)
    off[:, 1] = 0.04 * np.cos(4 * rest[:, 2])
    smile.points.foreach_set("co", (rest + off).astype(np.float32).ravel())
    for f, v in ((1, 0.0), (6, 1.0), (14, 0.3)):
        smile.value = v
        smile.keyframe_insert("value", frame=f)
    key = ob.data.shape_keys
    fc = anim.find_fcurve(key, 'key_blocks["Smile"].value', 0)
    return key.animation_data.action, off, {f: fc.evaluate(f) for f in range(1, 16)}


def _expected(ob, rest, names, pos, k):
    dF = pos[min(k, len(pos) - 1)] - pos[0]
    return rest + lbs.offsets(dense_weights_from_groups(ob, names), dF)


def _check_take(ob, rest, names, pos, smile=None, frames=(1, 4, 8, 9, 12, 15)):
    """The evaluated face at scene frames = this take's numpy reference (+ the user's Smile)."""
    for f in frames:
        ref = _expected(ob, rest, names, pos, f - 1)
        if smile is not None:
            off, values = smile
            ref = ref + values[f] * off
            got = evaluated_coords(ob, f)
            assert ob.data.shape_keys.key_blocks["Smile"].value == pytest.approx(values[f], abs=1e-6)
        else:
            got = evaluated_coords(ob, f)
        np.testing.assert_allclose(got, ref, atol=1e-5, err_msg=f"frame {f}")


def _bag(action):
    return anim_utils.action_get_channelbag_for_slot(action, action.slots[0])


def _curves(action) -> dict:
    return {fc.data_path: fcurve_keys(fc) for fc in _bag(action).fcurves}


def _own_actions():
    return sorted(a.name for a in bpy.data.actions if a.get("facelbs_role") == "KEY_ACTION")


def test_takes_switch_remove_and_clear_with_user_animation(scene, tmp_path):
    ob = make_face(scene)
    rest = mesh_coords(ob)
    user_action, smile_off, smile_values = _user_smile(ob, rest)
    smile = (smile_off, smile_values)
    names, pos_a, pos_b = _takes(rest)
    key = ob.data.shape_keys

    # ---- take A
    _import(tmp_path, ob, names, pos_a, "A")
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    act_a = bpy.data.actions["FaceLBS.A"]
    adt = key.animation_data
    assert adt.action == act_a and adt.action_slot == act_a.slots[0]
    assert act_a["facelbs_take"] == "A" and act_a["facelbs_role"] == "KEY_ACTION"
    assert len(act_a.slots) == 1 and act_a.slots[0].target_id_type == "KEY"
    assert all(p.startswith('key_blocks["FaceLBS.') for p in _curves(act_a))  # only the add-on's curves
    assert 'key_blocks["FaceLBS.M03.X"].value' not in _curves(act_a)
    # The user's action plays, untouched, from an NLA track under the take.
    track = adt.nla_tracks[pipeline.USER_TRACK]
    assert [st.action for st in track.strips] == [user_action] and not track.mute
    assert [fc.data_path for fc in _bag(user_action).fcurves] == ['key_blocks["Smile"].value']
    assert pipeline.active_take(ob) == "A"
    _check_take(ob, rest, names, pos_a, smile)
    ev_a = {f: evaluated_coords(ob, f) for f in (4, 8, 12)}
    assert max(np.abs(ev_a[f] - rest).max() for f in ev_a) > 1e-2  # the face really moves
    curves_a = _curves(act_a)

    # ---- take B, named by the import's take_name
    _import(tmp_path, ob, names, pos_b, "b_file", take_name="B")
    assert ob.facelbs.take == "B"
    res = pipeline.bake(ob)
    assert "re-normalised" in res.message  # B moves farther: the shared scales grew
    act_b = bpy.data.actions["FaceLBS.B"]
    assert _own_actions() == ["FaceLBS.A", "FaceLBS.B"]
    assert adt.action == act_b and pipeline.active_take(ob) == "B"
    assert [t.name for t in ob.facelbs.takes] == ["A", "B"]
    assert [(t.n_markers, t.frame_start, t.frame_end) for t in ob.facelbs.takes] == [(5, 1, 12), (5, 1, 9)]
    assert 'key_blocks["FaceLBS.M04.Z"].value' not in _curves(act_b)
    assert 'key_blocks["FaceLBS.M03.X"].value' in _curves(act_b)
    assert len(adt.nla_tracks) == 1  # pushed once
    _check_take(ob, rest, names, pos_b, smile)
    # A's curves were re-normalised (values divided), their frames untouched ...
    changed = [p for p, k in _curves(act_a).items() if not np.array_equal(k[:, 1], curves_a[p][:, 1])]
    assert changed and _curves(act_a).keys() == curves_a.keys()
    for p, k in _curves(act_a).items():
        np.testing.assert_array_equal(k[:, 0], curves_a[p][:, 0])
        assert np.abs(k[:, 1]).max() <= 1.0 + 1e-6
    # ... so switching back plays exactly what A played before B was baked.
    assert bpy.ops.facelbs.set_take(take="A") == {"FINISHED"}
    assert adt.action == act_a and pipeline.active_take(ob) == "A"
    _check_take(ob, rest, names, pos_a, smile)
    for f, ev in ev_a.items():
        np.testing.assert_allclose(evaluated_coords(ob, f), ev, atol=1e-5)
    assert bpy.ops.facelbs.set_take(take="B") == {"FINISHED"}
    _check_take(ob, rest, names, pos_b, smile)

    # ---- re-import and re-bake A (its action is reused): B plays as before
    _import(tmp_path, ob, names, pos_a, "A")
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    assert _own_actions() == ["FaceLBS.A", "FaceLBS.B"] and adt.action == act_a
    _check_take(ob, rest, names, pos_a, smile)
    assert bpy.ops.facelbs.set_take(take="B") == {"FINISHED"}
    _check_take(ob, rest, names, pos_b, smile)

    # ---- remove the playing take B: A plays, B's action and the key only B used are gone
    assert bpy.ops.facelbs.remove_take(take="B") == {"FINISHED"}
    assert "FaceLBS.B" not in bpy.data.actions and _own_actions() == ["FaceLBS.A"]
    assert [t.name for t in ob.facelbs.takes] == ["A"]
    assert adt.action == act_a and pipeline.active_take(ob) == "A"
    assert "FaceLBS.M03.X" not in key.key_blocks
    _check_take(ob, rest, names, pos_a, smile)

    # ---- clear: nothing of the add-on's; the user's action is the active one again
    assert bpy.ops.facelbs.clear() == {"FINISHED"}
    assert not _own_actions() and "FaceLBS.A" not in bpy.data.actions
    assert key.animation_data.action == user_action
    assert len(key.animation_data.nla_tracks) == 0
    assert [kb.name for kb in key.key_blocks] == ["Basis", "Smile"]
    assert [fc.data_path for fc in anim.fcurves(key)] == ['key_blocks["Smile"].value']
    assert "facelbs_scales" not in key
    assert len(ob.facelbs.takes) == 0 and ob.facelbs.user_action is None
    for f in (1, 6, 10, 15):
        np.testing.assert_allclose(evaluated_coords(ob, f), rest + smile_values[f] * smile_off, atol=1e-6)


def test_takes_without_user_animation_and_errors(scene, tmp_path):
    ob = make_face(scene)
    rest = mesh_coords(ob)
    names, pos_a, pos_b = _takes(rest)
    _import(tmp_path, ob, names, pos_a, "A")
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    csv_b = write_wide_csv(tmp_path / "second.csv", names, pos_b)
    pipeline.import_track(ob, csv_b, align="NONE", stabilize=False, take_name="B", reduce_keys=False)
    pipeline.bake(ob)
    key = ob.data.shape_keys
    adt = key.animation_data
    assert len(adt.nla_tracks) == 0 and ob.facelbs.user_action is None  # nothing of the user's to move
    _check_take(ob, rest, names, pos_b)
    pipeline.set_take(ob, "A")
    _check_take(ob, rest, names, pos_a)

    # Unknown takes are clear errors, no traceback, nothing changed.
    with pytest.raises(RuntimeError, match="no take 'C'") as err:
        bpy.ops.facelbs.set_take(take="C")
    assert "Traceback" not in str(err.value)
    with pytest.raises(FaceLBSError, match="'C'"):
        pipeline.remove_take(ob, "C")
    assert pipeline.active_take(ob) == "A"

    # NLA-friendly: the user puts take B into a strip of their own; the take's own action plays on top.
    track = adt.nla_tracks.new()
    strip = track.strips.new("B", 1, bpy.data.actions["FaceLBS.B"])
    strip.action_slot = bpy.data.actions["FaceLBS.B"].slots[0]
    assert pipeline.active_take(ob) == "A"
    # Removing the playing take A makes B play; removing B takes the user's strip of it too.
    pipeline.remove_take(ob, "A")
    assert pipeline.active_take(ob) == "B"
    _check_take(ob, rest, names, pos_b, frames=(1, 5, 9))
    pipeline.remove_take(ob, "B")
    assert adt.action is None and pipeline.active_take(ob) == ""
    assert len(track.strips) == 0 and not _own_actions()
    assert not [kb for kb in key.key_blocks if kb.name.startswith("FaceLBS.")]
    np.testing.assert_allclose(evaluated_coords(ob, 5), rest, atol=1e-6)

    assert bpy.ops.facelbs.clear() == {"FINISHED"}
    assert ob.data.shape_keys is None and not _own_actions()


def test_takes_survive_save_and_reload(scene, tmp_path):
    ob = make_face(scene)
    rest = mesh_coords(ob)
    names, pos_a, pos_b = _takes(rest)
    _import(tmp_path, ob, names, pos_a, "A")
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    _import(tmp_path, ob, names, pos_b, "B")
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    path = tmp_path / "takes.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), check_existing=False)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    ob = activate(bpy.data.objects["Face"])
    assert [(t.name, t.action.name) for t in ob.facelbs.takes] == [("A", "FaceLBS.A"), ("B", "FaceLBS.B")]
    _check_take(ob, rest, names, pos_b)
    assert bpy.ops.facelbs.set_take(take="A") == {"FINISHED"}
    _check_take(ob, rest, names, pos_a)


class _Row:
    def __init__(self, log):
        self.log = log

    def row(self, **kwargs):
        return self

    def label(self, text="", icon="NONE", **kwargs):
        self.log.append((text, icon))

    def operator(self, idname, **kwargs):
        mod, name = idname.split(".")
        rna = getattr(getattr(bpy.ops, mod), name).get_rna_type()
        self.log.append((idname, kwargs.get("icon")))
        return SimpleNamespace(rna=rna)


def test_takes_list_draws_and_marks_the_playing_take(scene, tmp_path):
    ob = make_face(scene)
    rest = mesh_coords(ob)
    names, pos_a, pos_b = _takes(rest)
    for stem, pos in (("A", pos_a), ("B", pos_b)):
        _import(tmp_path, ob, names, pos, stem)
        assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
        assert bpy.ops.facelbs.bake() == {"FINISHED"}
    ul = bpy.types.FACELBS_UL_takes
    s = ob.facelbs
    drawn = {}
    for t in s.takes:
        log = []
        ul.draw_item(None, None, _Row(log), s, t, "NONE", s, "take_index")
        drawn[t.name] = log
    assert ("A", "ACTION") in drawn["A"] and ("facelbs.set_take", "RESTRICT_VIEW_OFF") in drawn["A"]
    assert ("B", "PLAY") in drawn["B"] and ("facelbs.set_take", "RESTRICT_VIEW_OFF") not in drawn["B"]
    assert ("1-9, 5 markers", "NONE") in drawn["B"]
    assert all(("facelbs.remove_take", "X") in log for log in drawn.values())
