"""FaceLBS in Blender end to end: import -> clusters -> bake -> clear, through the
operators and the pipeline API, checked on evaluated meshes against the numpy
reference (addon.core.lbs) and against the seed paper's numbers."""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blhelpers import (  # noqa: E402
    activate,
    dense_weights_from_groups,
    draw_panel,
    evaluated_coords,
    fcurve_keys,
    make_face,
    mesh_coords,
    synthetic_track,
    write_wide_csv,
)
from bpy_extras import anim_utils  # noqa: E402
from mathutils import Euler, Matrix, Vector  # noqa: E402

from addon.blender import anim, operators, pipeline, vgroups  # noqa: E402
from addon.core.deform import lbs, weights  # noqa: E402
from addon.core.errors import FaceLBSError  # noqa: E402

FRAMES = (0, 3, 7, 11)  # source samples checked on the evaluated mesh


def import_take(
    scene,
    tmp_path,
    ob,
    *,
    name="take1",
    n_markers=5,
    n_frames=12,
    seed=0,
    neutral=0,
    rate=30.0,
    pos=None,
    names=None,
    **options,
):
    """Write a wide CSV and import it with the operator; ``options`` are more operator options."""
    rest = mesh_coords(ob)
    if pos is None:
        names, pos = synthetic_track(rest, n_markers=n_markers, n_frames=n_frames, seed=seed)
    csv = write_wide_csv(tmp_path / f"{name}.csv", names, pos, rate=rate)
    activate(ob)
    # Random synthetic markers have no rigid head to stabilize: they are used as they are.
    options.setdefault("stabilize", False)
    # One key per sample, so the checks against the numpy reference can be exact.
    options.setdefault("reduce_keys", False)
    assert bpy.ops.facelbs.import_track(filepath=str(csv), align="NONE", neutral_frame=neutral, **options) == {
        "FINISHED"
    }
    return rest, names, pos, csv


def reference(ob, rest, names, dF):
    """basis + sum_j w_j dF_j with the weights read back from the groups as they are now."""
    return rest + lbs.offsets(dense_weights_from_groups(ob, names), dF)


def _vec(p):
    return Vector(tuple(float(x) for x in p))


def own_fcurves(key):
    return [fc for fc in anim.fcurves(key) if fc.data_path.startswith('key_blocks["FaceLBS.')]


# ---------------------------------------------------------------- registration


def test_registered_api(scene):
    assert hasattr(bpy.types.Object, "facelbs")
    for cls in operators.CLASSES:
        assert cls.bl_idname.startswith("facelbs.")
        assert getattr(bpy.ops.facelbs, cls.bl_idname.split(".")[1]).get_rna_type() is not None
    assert hasattr(bpy.types, "FACELBS_PT_main")
    assert hasattr(bpy.types, "FACELBS_UL_markers")


@pytest.mark.parametrize("cls", operators.CLASSES, ids=lambda c: c.bl_idname)
def test_operators_are_undoable(cls):
    assert {"REGISTER", "UNDO"} <= set(cls.bl_options)


def test_operators_need_an_active_mesh(scene):
    assert not bpy.ops.facelbs.bake.poll()  # no active object
    empty = bpy.data.objects.new("NotAFace", None)
    scene.collection.objects.link(empty)
    activate(empty)
    for cls in operators.CLASSES:
        assert not getattr(bpy.ops.facelbs, cls.bl_idname.split(".")[1]).poll()
    activate(make_face(scene))
    assert bpy.ops.facelbs.import_track.poll()


# ---------------------------------------------------------------- the numbers


@pytest.mark.parametrize("faces", [True, False], ids=["mesh", "point_cloud"])
@pytest.mark.parametrize("falloff", ["PAPER_AXIS", "LINEAR"])
def test_bake_matches_numpy_reference(scene, tmp_path, falloff, faces):
    ob = make_face(scene, faces=faces, location=(0.3, -1.0, 2.0))
    # Track coordinates are face-local: the object's transform must not matter.
    ob.rotation_euler = Euler((0.3, -0.2, 0.9))
    ob.scale = (1.5, 1.5, 1.5)
    assert (len(ob.data.polygons) > 0) == faces
    rest, names, pos, _ = import_take(scene, tmp_path, ob)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff=falloff) == {"FINISHED"}

    # The groups are the core's clustering around the snapped feature points.
    cw = weights.build_clusters(rest, pos[0], falloff=falloff)
    np.testing.assert_allclose(dense_weights_from_groups(ob, names), cw.dense(), atol=1e-6)
    expected_groups = {g for m in names for g in weights.group_names(m, falloff)}
    assert expected_groups <= {g.name for g in ob.vertex_groups}
    assert ob.facelbs.n_groups == len(expected_groups)
    assert ob.facelbs.built_falloff == falloff

    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    key = ob.data.shape_keys
    own = [kb for kb in key.key_blocks if kb.name.startswith("FaceLBS.")]
    assert len(own) == ob.facelbs.n_keys == 3 * len(names)  # every marker moves on every axis
    for kb in own:
        assert kb.relative_key == key.reference_key
        assert (kb.slider_min, kb.slider_max) == (-1.0, 1.0)
    curves = own_fcurves(key)
    assert len(curves) == len(own)
    for fc in curves:
        k = fcurve_keys(fc)
        np.testing.assert_allclose(k[:, 0], 1 + np.arange(len(pos)))
        assert np.abs(k[:, 1]).max() == pytest.approx(1.0, abs=1e-6)  # value = dF / max|dF|

    dF = pos - pos[0]
    for k in FRAMES:
        ref = reference(ob, rest, names, dF[k])
        ev = evaluated_coords(ob, 1 + k)
        np.testing.assert_allclose(ev, ref, atol=1e-5, err_msg=f"source frame {k}")
        if k:
            assert np.abs(ref - rest).max() > 1e-2  # the check can fail: the face really moves
    # Between source frames the key values are linear, so is the face.
    ev = evaluated_coords(ob, 1 + 3.5)
    np.testing.assert_allclose(ev, reference(ob, rest, names, 0.5 * (dF[3] + dF[4])), atol=1e-5)


def test_published_numbers_through_blender(scene, tmp_path):
    # The paper's cluster (section 4): centroid C, members A and B, dF of the marker.
    C = np.array([-0.0150, 0.2096, 0.1195])
    A = np.array([-0.0281, 0.2096, 0.1170])
    B = np.array([-0.0146, 0.2084, 0.1192])
    dF = np.array([0.0100, 0.0060, 0.0078])
    # The paper omits the farthest member; put it where n_max gives A its printed
    # x/z weights (n_max = n / (1 - w)) and B its printed y weight 0.976.
    nmax = np.array([abs(A[0] - C[0]) / (1 - 0.507), abs(B[1] - C[1]) / (1 - 0.976), abs(A[2] - C[2]) / (1 - 0.818)])
    far = C + nmax * np.array([1.0, -1.0, 1.0])
    verts = np.array([C, A, B, far])
    ob = make_face(scene, name="PaperFace", verts=verts, location=(2.0, 0.0, -1.0))

    pos = np.array([[C], [C + dF]])  # (2 frames, 1 marker, 3)
    import_take(scene, tmp_path, ob, name="paper", names=["P"], pos=pos)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}

    # First principles: w_a(v) = 1 - |v_a - c_a| / max over members |m_a - c_a|.
    w = np.array([[1.0 - abs(v[a] - C[a]) / max(abs(m[a] - C[a]) for m in verts) for a in range(3)] for v in verts])
    np.testing.assert_allclose(w[1], [0.507, 0.999, 0.818], atol=1.5e-3)  # published for A
    np.testing.assert_allclose(w[0], 1.0)
    np.testing.assert_allclose(w[3], 0.0, atol=1e-12)  # the far member
    ev = evaluated_coords(ob, 2)
    np.testing.assert_allclose(ev, verts + w * dF, atol=1e-5)
    np.testing.assert_allclose(ev[1], [-0.0230, 0.2157, 0.1234], atol=2e-4)  # published A'
    np.testing.assert_allclose(evaluated_coords(ob, 1), verts, atol=1e-7)


# ---------------------------------------------------------------- the animator's edits


def test_rebake_honours_painted_weights(scene, tmp_path):
    ob = make_face(scene)
    rest, names, pos, _ = import_take(scene, tmp_path, ob)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    before = dense_weights_from_groups(ob, names)
    dF = pos - pos[0]

    # Paint: new weights on members, a vertex added, a vertex removed (VertexGroup API) ...
    g = ob.vertex_groups[f"FP.{names[0]}.X"]
    members = np.flatnonzero(before[:, 0, 0] > 0)
    outsider = int(np.flatnonzero(before[:, 0, 0] == 0)[0])
    g.add([int(i) for i in members[:3]], 0.25, "REPLACE")
    g.add([outsider], 0.6, "REPLACE")
    g.remove([int(members[3])])
    # ... and a whole group rewritten in bulk.
    smooth = np.clip(1.0 - np.linalg.norm(rest - rest[0], axis=1), 0.0, 1.0)
    vgroups.write_groups(ob, {f"FP.{names[1]}.Y": smooth})
    assert bpy.ops.facelbs.bake() == {"FINISHED"}

    after = dense_weights_from_groups(ob, names)
    assert after[outsider, 0, 0] == pytest.approx(0.6)
    assert after[members[3], 0, 0] == 0.0
    assert not np.allclose(after, before)
    for k in FRAMES:
        np.testing.assert_allclose(evaluated_coords(ob, 1 + k), reference(ob, rest, names, dF[k]), atol=1e-5)
    # The painted weights really are what moves the face now.
    assert np.abs(evaluated_coords(ob, 8) - (rest + lbs.offsets(before, dF[7]))).max() > 1e-4

    # Delete groups: all of marker 2, and marker 3's Z.
    n_keys = ob.facelbs.n_keys
    for a in "XYZ":
        ob.vertex_groups.remove(ob.vertex_groups[f"FP.{names[2]}.{a}"])
    ob.vertex_groups.remove(ob.vertex_groups[f"FP.{names[3]}.Z"])
    res = pipeline.bake(ob)
    assert any(names[2] in w for w in res.warnings)
    key_names = {kb.name for kb in ob.data.shape_keys.key_blocks}
    assert not {f"FaceLBS.{names[2]}.{a}" for a in "XYZ"} & key_names
    assert f"FaceLBS.{names[3]}.Z" not in key_names and f"FaceLBS.{names[3]}.X" in key_names
    assert ob.facelbs.n_keys == n_keys - 4
    assert len(own_fcurves(ob.data.shape_keys)) == n_keys - 4
    for k in FRAMES:
        np.testing.assert_allclose(evaluated_coords(ob, 1 + k), reference(ob, rest, names, dF[k]), atol=1e-5)


def test_linear_group_used_on_all_axes_when_no_axis_groups(scene, tmp_path):
    ob = make_face(scene)
    rest, names, pos, _ = import_take(scene, tmp_path, ob, n_markers=3)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="LINEAR") == {"FINISHED"}
    assert not any(g.name.endswith((".X", ".Y", ".Z")) for g in ob.vertex_groups)
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    assert ob.facelbs.n_keys == 9
    np.testing.assert_allclose(evaluated_coords(ob, 6), reference(ob, rest, names, pos[5] - pos[0]), atol=1e-5)


def test_rebake_honours_edited_marker_curves(scene, tmp_path):
    ob = make_face(scene)
    rest, names, pos, _ = import_take(scene, tmp_path, ob)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    # The animator exaggerates marker 1's X motion and flattens marker 4's Z.
    mk = pipeline.marker_empties(ob)
    frames = 1 + np.arange(len(pos))
    edited = pos.copy()
    edited[:, 1, 0] = pos[0, 1, 0] + 2.0 * (pos[:, 1, 0] - pos[0, 1, 0])
    edited[:, 4, 2] = pos[0, 4, 2]
    anim.write_fcurve(mk[names[1]], "location", 0, frames, edited[:, 1, 0])
    anim.write_fcurve(mk[names[4]], "location", 2, frames[[0, -1]], edited[[0, -1], 4, 2])
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    assert f"FaceLBS.{names[4]}.Z" not in ob.data.shape_keys.key_blocks  # no motion left on that axis
    dF = edited - edited[0]
    for k in FRAMES:
        np.testing.assert_allclose(evaluated_coords(ob, 1 + k), reference(ob, rest, names, dF[k]), atol=1e-5)


def test_unfilled_gaps_are_not_keyed_and_bake_to_rest(scene, tmp_path):
    ob = make_face(scene)
    rest = mesh_coords(ob)
    names, pos = synthetic_track(rest, n_markers=3, n_frames=12, seed=4)
    holey = pos.copy()
    holey[4:7, 1] = np.nan  # marker 1 lost for three frames
    holey[10:, 2] = np.nan  # marker 2 lost at the end
    import_take(scene, tmp_path, ob, names=names, pos=holey, fill_gaps=False)
    mk = pipeline.marker_empties(ob)
    frames = 1.0 + np.arange(12)
    for j, lost in ((0, []), (1, [4, 5, 6]), (2, [10, 11])):
        keep = np.setdiff1d(np.arange(12), lost)
        for a in range(3):
            got_f, got_v = anim.read_fcurve(mk[names[j]], "location", a)
            np.testing.assert_allclose(got_f, frames[keep])
            np.testing.assert_allclose(got_v, pos[keep, j, a], atol=1e-6)
    s = ob.facelbs
    assert s.markers[1].gap_fraction == pytest.approx(3 / 12)
    assert [(g.start, g.length) for g in s.markers[1].gaps] == [(4, 3)]
    assert [(g.start, g.length) for g in s.markers[2].gaps] == [(10, 2)]
    assert len(s.markers[0].gaps) == 0

    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    # Inside a gap the marker holds its neutral offset: dF = 0 for it, the others move.
    dF = pos - pos[0]
    dF[4:7, 1] = 0.0
    dF[10:, 2] = 0.0
    for k in (3, 5, 11):
        np.testing.assert_allclose(evaluated_coords(ob, 1 + k), reference(ob, rest, names, dF[k]), atol=1e-5)
    assert np.abs(pos[5, 1] - pos[0, 1]).max() > 1e-3  # marker 1 really moved there


# ---------------------------------------------------------------- the user's data


def _snapshot(ob):
    bpy.context.scene.frame_set(1)  # animated values (Smile, location) at a fixed frame
    me = ob.data
    key = me.shape_keys
    user_keys = {}
    for kb in key.key_blocks:
        if not kb.name.startswith("FaceLBS."):
            co = np.empty(3 * len(me.vertices), dtype=np.float32)
            kb.points.foreach_get("co", co)
            user_keys[kb.name] = (co, kb.value, kb.slider_min, kb.slider_max, kb.relative_key.name)
    # Once baked, the user's action plays from an NLA track under the active take (see pipeline "Takes").
    adt = key.animation_data
    kact = adt.action
    slot = adt.action_slot
    if kact.get("facelbs_role") == "KEY_ACTION":
        strip = adt.nla_tracks[pipeline.USER_TRACK].strips[0]
        kact, slot = strip.action, strip.action_slot
    smile_fc = anim_utils.action_get_channelbag_for_slot(kact, slot).fcurves.find('key_blocks["Smile"].value')
    ocurves = {(fc.data_path, fc.array_index): fcurve_keys(fc) for fc in anim.fcurves(ob)}
    return {
        "keys": user_keys,
        "key_action": kact.name,
        "smile_curve": fcurve_keys(smile_fc),
        "groups": [g.name for g in ob.vertex_groups if not g.name.startswith("FP.")],
        "cheek": vgroups.read_groups(ob, ["Cheek"]),
        "modifiers": [(m.name, m.type, m.strength) for m in ob.modifiers],
        "object_action": ob.animation_data.action.name,
        "object_curves": ocurves,
    }


def _assert_same(a, b):
    assert a["keys"].keys() == b["keys"].keys()
    for name, (co, *rest) in a["keys"].items():
        np.testing.assert_array_equal(co, b["keys"][name][0])
        assert list(rest) == list(b["keys"][name][1:])
    for k in ("key_action", "groups", "modifiers", "object_action"):
        assert a[k] == b[k], k
    np.testing.assert_array_equal(a["smile_curve"], b["smile_curve"])
    np.testing.assert_array_equal(a["cheek"], b["cheek"])
    assert a["object_curves"].keys() == b["object_curves"].keys()
    for k in a["object_curves"]:
        np.testing.assert_array_equal(a["object_curves"][k], b["object_curves"][k])


def test_user_data_survives_bake_rebake_and_clear(scene, tmp_path):
    ob = make_face(scene)
    rest = mesh_coords(ob)
    # The user's own work before FaceLBS: an animated shape key, a group, a modifier, object animation.
    ob.shape_key_add(name="Basis", from_mix=False)
    smile = ob.shape_key_add(name="Smile", from_mix=False)
    smile_offset = np.zeros_like(rest)
    smile_offset[:, 1] = 0.05 * np.sin(3 * rest[:, 0])
    smile.points.foreach_set("co", (rest + smile_offset).astype(np.float32).ravel())
    smile.value = 0.0
    smile.keyframe_insert("value", frame=1)
    smile.value = 1.0
    smile.keyframe_insert("value", frame=11)
    key = ob.data.shape_keys
    user_action = key.animation_data.action
    cheek = ob.vertex_groups.new(name="Cheek")
    cheek.add(list(range(0, 60, 3)), 0.7, "REPLACE")
    mod = ob.modifiers.new("Displace", "DISPLACE")
    mod.strength = 0.0  # present, but leaves the geometry alone
    ob.keyframe_insert("location", frame=1)
    ob.location = (1.0, 2.0, 3.0)
    ob.keyframe_insert("location", frame=20)
    before = _snapshot(ob)

    _, names, pos, _ = import_take(scene, tmp_path, ob)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    for _round in range(2):  # bake, then re-bake
        assert bpy.ops.facelbs.bake() == {"FINISHED"}
        key = ob.data.shape_keys
        # Takes: the user's action moves, untouched, into an NLA track under the take's own action.
        assert key.animation_data.action.name == "FaceLBS.take1"
        assert key.animation_data.nla_tracks[pipeline.USER_TRACK].strips[0].action == user_action
        assert len(own_fcurves(key)) == 3 * len(names)
        _assert_same(before, _snapshot(ob))
        assert not ob.facelbs.made_basis
        # Both animations play, added on top of each other.
        dF = pos - pos[0]
        for k in (0, 5, 10):
            smile_value = k / 10.0
            ref = reference(ob, rest, names, dF[k]) + smile_value * smile_offset
            np.testing.assert_allclose(evaluated_coords(ob, 1 + k), ref, atol=1e-5)

    assert bpy.ops.facelbs.clear() == {"FINISHED"}
    after = _snapshot(ob)
    _assert_same(before, after)
    key = ob.data.shape_keys
    assert key.animation_data.action == user_action
    assert [kb.name for kb in key.key_blocks] == ["Basis", "Smile"]
    assert not own_fcurves(key)
    assert [fc.data_path for fc in anim.fcurves(key)] == ['key_blocks["Smile"].value']
    assert not [g for g in ob.vertex_groups if g.name.startswith("FP.")]
    assert not [o for o in bpy.data.objects if "facelbs_role" in o]
    assert not [c for c in bpy.data.collections if c.name.startswith("FaceLBS")]
    assert not [a for a in bpy.data.actions if "facelbs_role" in a]
    assert not ob.facelbs.has_track and len(ob.facelbs.markers) == 0
    np.testing.assert_allclose(evaluated_coords(ob, 11), rest + smile_offset, atol=1e-6)


def test_clear_removes_what_the_addon_created(scene, tmp_path):
    ob = make_face(scene)
    rest, names, pos, _ = import_take(scene, tmp_path, ob)
    keeper = bpy.data.objects.new("UserChild", None)  # the user's own child of the face
    scene.collection.objects.link(keeper)
    keeper.parent = ob
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    key = ob.data.shape_keys
    assert ob.facelbs.made_basis
    action = key.animation_data.action
    assert action.name == "FaceLBS.take1"
    assert bpy.ops.facelbs.clear() == {"FINISHED"}
    assert ob.data.shape_keys is None  # the Basis it made went too
    assert "FaceLBS.take1" not in bpy.data.actions
    assert not [a for a in bpy.data.actions if a.name.startswith("Face.MK.")]
    assert len(ob.vertex_groups) == 0
    assert [c.name for c in ob.children] == ["UserChild"]
    assert "FaceLBS Face" not in bpy.data.collections
    np.testing.assert_array_equal(mesh_coords(ob), rest)
    # Clearing again (nothing left) is harmless.
    assert bpy.ops.facelbs.clear() == {"FINISHED"}


def test_mask_group_vertices_outside_never_move(scene, tmp_path):
    ob = make_face(scene)
    rest = mesh_coords(ob)
    inside = rest[:, 0] < 0.15
    mask_w = np.where(inside, np.where(rest[:, 2] > 0, 1.0, 0.3), 0.0)  # partial weights count too
    vgroups.write_groups(ob, {"FaceMask": mask_w})
    _, names, pos, _ = import_take(scene, tmp_path, ob, seed=2)
    op = bpy.ops.facelbs.build_clusters
    assert op(method="EUCLIDEAN", falloff="PAPER_AXIS", mask_group="FaceMask") == {"FINISHED"}
    assert ob.facelbs.built_mask_group == "FaceMask"
    W = dense_weights_from_groups(ob, names)
    assert not W[~inside].any()
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    dF = pos - pos[0]
    for k in FRAMES[1:]:
        ev = evaluated_coords(ob, 1 + k)
        np.testing.assert_array_equal(ev[~inside], rest[~inside])
        assert np.abs(ev[inside] - rest[inside]).max() > 1e-3
        np.testing.assert_allclose(ev, reference(ob, rest, names, dF[k]), atol=1e-5)
    # The feature points went onto vertices inside the mask.
    fp_local = np.array([tuple(o.location) for o in pipeline.feature_points(ob).values()])
    idx = weights.nearest_vertices(rest, fp_local)
    assert inside[idx].all()


# ---------------------------------------------------------------- errors


def test_missing_file_is_a_clear_error(scene, tmp_path):
    ob = make_face(scene)
    missing = tmp_path / "no_such_take.csv"
    with pytest.raises(RuntimeError) as err:
        bpy.ops.facelbs.import_track(filepath=str(missing), reduce_keys=False)
    assert "no_such_take.csv" in str(err.value)
    assert "Traceback" not in str(err.value)
    with pytest.raises(FaceLBSError, match="no_such_take.csv"):
        pipeline.import_track(ob, missing, reduce_keys=False)
    assert not ob.facelbs.has_track and not ob.children


def test_bad_csv_is_a_clear_error(scene, tmp_path):
    ob = make_face(scene)
    bad = tmp_path / "broken_take.csv"
    bad.write_text("Frame,Time,A_X,A_Y,A_Z\n0,0.0,0.1,0.2,0.3\n1,0.0333,0.1,oops,0.3\n")
    with pytest.raises(RuntimeError) as err:
        bpy.ops.facelbs.import_track(filepath=str(bad), reduce_keys=False)
    msg = str(err.value)
    assert "broken_take.csv" in msg and "Traceback" not in msg
    assert not ob.facelbs.has_track and not ob.children


def test_steps_out_of_order_are_clear_errors(scene, tmp_path):
    ob = make_face(scene)
    for op in (bpy.ops.facelbs.bake, bpy.ops.facelbs.build_clusters, bpy.ops.facelbs.snap_feature_points):
        with pytest.raises(RuntimeError, match="import a track first") as err:
            op()
        assert "Traceback" not in str(err.value)
    assert ob.data.shape_keys is None and len(ob.vertex_groups) == 0
    # Imported but not clustered: bake says to build clusters.
    import_take(scene, tmp_path, ob)
    with pytest.raises(FaceLBSError, match="build clusters first"):
        pipeline.bake(ob)
    assert ob.data.shape_keys is None


def test_bad_arguments_are_clear_errors(scene, tmp_path):
    ob = make_face(scene)
    rest, names, pos, csv = import_take(scene, tmp_path, ob)
    with pytest.raises(RuntimeError, match="'Lips'") as err:
        bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS", mask_group="Lips")
    assert "Traceback" not in str(err.value)
    assert not [g for g in ob.vertex_groups if g.name.startswith("FP.")]
    with pytest.raises(RuntimeError, match="neutral frame 40"):
        bpy.ops.facelbs.import_track(filepath=str(csv), neutral_frame=40, reduce_keys=False)
    assert len(pipeline.marker_empties(ob)) == len(names)  # the previous import is intact
    vgroups.write_groups(ob, {"Empty": np.zeros(len(rest))})
    with pytest.raises(FaceLBSError, match="'Empty'"):
        pipeline.build_clusters(ob, method="EUCLIDEAN", falloff="PAPER_AXIS", mask_group="Empty")


# ---------------------------------------------------------------- import details


def test_import_makes_native_marker_and_feature_point_empties(scene, tmp_path):
    ob = make_face(scene, location=(0.5, 1.0, -2.0))
    ob.rotation_euler = Euler((0.0, 0.4, 1.1))
    rest, names, pos, csv = import_take(scene, tmp_path, ob)
    s = ob.facelbs
    coll = bpy.data.collections["FaceLBS Face"]
    assert coll.name in scene.collection.children
    assert s.collection == coll
    mk, fp = pipeline.marker_empties(ob), pipeline.feature_points(ob)
    assert sorted(mk) == sorted(fp) == names
    idx = weights.nearest_vertices(rest, pos[0])
    frames = 1.0 + np.arange(len(pos))
    scene.frame_set(4)
    bpy.context.view_layer.update()
    for j, m in enumerate(names):
        e = mk[m]
        assert e.name == f"Face.MK.{m}" and e.type == "EMPTY" and e.empty_display_type == "PLAIN_AXES"
        assert e["facelbs_role"] == "MARKER" and e["facelbs_marker"] == m
        assert e.parent == ob and e.matrix_parent_inverse == Matrix.Identity(4)
        assert e.users_collection[0] == coll
        assert 0 < e.empty_display_size < 0.05
        for a in range(3):
            fc = anim.find_fcurve(e, "location", a)
            assert {kp.interpolation for kp in fc.keyframe_points} == {"LINEAR"}
            np.testing.assert_allclose(fcurve_keys(fc), np.c_[frames, pos[:, j, a]], atol=1e-6)
        # The marker plays in face space: world = face matrix @ local track position.
        np.testing.assert_allclose(e.matrix_world.translation, ob.matrix_world @ _vec(pos[3, j]), atol=1e-5)
        f = fp[m]
        assert f.name == f"Face.FP.{m}" and f.empty_display_type == "SPHERE"
        assert f["facelbs_role"] == "FEATURE" and f.parent == ob
        np.testing.assert_allclose(f.location, rest[idx[j]], atol=1e-6)
    assert s.has_track and s.source_path == str(csv) and s.take == "take1"
    assert [m.name for m in s.markers] == names
    assert (s.n_frames, s.rate, s.dims, s.neutral_frame, s.rate_from_file) == (12, 30.0, 3, 0, True)
    assert (s.key_frame_start, s.key_frame_end, s.frame_step) == (1.0, 12.0, 1.0)

    res = pipeline.import_track(ob, csv, reduce_keys=False)
    for part in ("5 markers", "12 frames", "30 Hz", "units", "0.0% gaps"):
        assert part in res.message
    # Re-import replaced the empties and their actions: nothing doubled.
    assert len([o for o in bpy.data.objects if "facelbs_role" in o]) == 2 * len(names)
    assert len([a for a in bpy.data.actions if a.get("facelbs_role") == "MARKER_ACTION"]) == len(names)
    assert len(coll.objects) == 2 * len(names)


def test_2d_track_maps_to_the_front_plane(scene, tmp_path):
    ob = make_face(scene)
    rest = mesh_coords(ob)
    names = ["Brow", "Chin"]
    pos2 = np.array([[[0.1, 0.2], [-0.1, -0.3]], [[0.12, 0.25], [-0.1, -0.35]], [[0.15, 0.2], [-0.05, -0.3]]])
    csv = write_wide_csv(tmp_path / "flat.csv", names, pos2)
    assert bpy.ops.facelbs.import_track(filepath=str(csv), align="NONE", reduce_keys=False) == {"FINISHED"}
    assert ob.facelbs.dims == 2
    mk = pipeline.marker_empties(ob)
    for j, m in enumerate(names):
        e = mk[m]
        np.testing.assert_allclose(anim.read_fcurve(e, "location", 0)[1], pos2[:, j, 0], atol=1e-6)
        np.testing.assert_allclose(anim.read_fcurve(e, "location", 2)[1], pos2[:, j, 1], atol=1e-6)
        assert anim.read_fcurve(e, "location", 1) is None and e.location.y == 0.0
    local = np.stack([pos2[0, :, 0], np.zeros(2), pos2[0, :, 1]], axis=1)
    idx = weights.nearest_vertices(rest, local)
    for j, m in enumerate(names):
        np.testing.assert_allclose(pipeline.feature_points(ob)[m].location, rest[idx[j]], atol=1e-6)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    assert not [kb for kb in ob.data.shape_keys.key_blocks if kb.name.endswith(".Y")]  # no depth motion
    dF = np.zeros((3, 2, 3))
    dF[:, :, 0] = pos2[:, :, 0] - pos2[0, :, 0]
    dF[:, :, 2] = pos2[:, :, 1] - pos2[0, :, 1]
    np.testing.assert_allclose(evaluated_coords(ob, 3), reference(ob, rest, names, dF[2]), atol=1e-5)


def test_neutral_frame_is_honoured(scene, tmp_path):
    ob = make_face(scene)
    rest, names, pos, _ = import_take(scene, tmp_path, ob, neutral=4, seed=7)
    assert ob.facelbs.neutral_frame == 4
    idx = weights.nearest_vertices(rest, pos[4])
    fp = pipeline.feature_points(ob)
    for j, m in enumerate(names):
        np.testing.assert_allclose(fp[m].location, rest[idx[j]], atol=1e-6)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    np.testing.assert_allclose(evaluated_coords(ob, 5), rest, atol=1e-6)  # rest at the neutral sample
    dF = pos - pos[4]
    for k in (0, 8, 11):
        np.testing.assert_allclose(evaluated_coords(ob, 1 + k), reference(ob, rest, names, dF[k]), atol=1e-5)
    assert np.abs(evaluated_coords(ob, 1) - rest).max() > 1e-3


def test_track_rate_maps_onto_scene_frames(scene, tmp_path):
    scene.frame_start = 10
    ob = make_face(scene)
    rest = mesh_coords(ob)
    names, pos = synthetic_track(rest, n_markers=3, n_frames=21, seed=5)
    rest, names, pos, _ = import_take(scene, tmp_path, ob, names=names, pos=pos, rate=60.0, rate_mode="TIME")
    s = ob.facelbs
    assert (s.rate, s.frame_step, s.key_frame_start, s.key_frame_end) == (60.0, 0.5, 10.0, 20.0)
    src = np.arange(21)
    for e in pipeline.marker_empties(ob).values():
        np.testing.assert_allclose(anim.read_fcurve(e, "location", 0)[0], 10 + src / 2)
    e = pipeline.marker_empties(ob)[names[1]]
    scene.frame_set(13)
    np.testing.assert_allclose(e.location, pos[6, 1], atol=1e-6)  # source frame 6 at 10 + 6/2
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    assert (s.bake_frame_start, s.bake_frame_end) == (10.0, 20.0)
    for fc in own_fcurves(ob.data.shape_keys):
        np.testing.assert_allclose(fcurve_keys(fc)[:, 0], 10 + src / 2)
    dF = pos - pos[0]
    for f in (10, 13, 17, 20):
        np.testing.assert_allclose(evaluated_coords(ob, f), reference(ob, rest, names, dF[2 * (f - 10)]), atol=1e-5)


def test_scene_range_covers_the_take_without_shrinking(scene, tmp_path):
    ob = make_face(scene)
    scene.frame_end = 5
    rest, names, pos, csv = import_take(scene, tmp_path, ob)
    assert scene.frame_end == 12
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    scene.frame_end = 6
    res = pipeline.bake(ob)
    assert scene.frame_end == 12 and "extended" in res.message
    scene.frame_end = 300
    res = pipeline.bake(ob)
    assert scene.frame_end == 300 and "extended" not in res.message


# ---------------------------------------------------------------- feature points


def test_clusters_follow_moved_feature_points(scene, tmp_path):
    ob = make_face(scene, location=(1.0, 0.0, 0.0))
    ob.rotation_euler = Euler((0.0, 0.0, 0.7))
    rest, names, pos, _ = import_take(scene, tmp_path, ob)
    fp = pipeline.feature_points(ob)
    # The animator drags feature point 0 (in world space) near another vertex.
    target = int(np.argmax(rest[:, 0] + rest[:, 2]))
    world = ob.matrix_world @ _vec(rest[target] + [0.01, 0.0, -0.01])
    mw = fp[names[0]].matrix_world.copy()
    mw.translation = world
    fp[names[0]].matrix_world = mw
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    np.testing.assert_allclose(fp[names[0]].location, rest[target], atol=1e-6)  # snapped onto its centroid
    W = dense_weights_from_groups(ob, names)
    np.testing.assert_allclose(W[target, 0], 1.0)


def test_snap_feature_points_and_snap_toggle(scene, tmp_path):
    ob = make_face(scene)
    rest, names, pos, _ = import_take(scene, tmp_path, ob)
    fp = pipeline.feature_points(ob)
    fp[names[2]].location = rest[17] + np.array([0.02, 0.01, -0.02])
    assert bpy.ops.facelbs.snap_feature_points() == {"FINISHED"}
    np.testing.assert_allclose(fp[names[2]].location, rest[17], atol=1e-6)

    ts = scene.tool_settings
    ts.use_snap = False
    ts.snap_elements = {"INCREMENT"}
    ob.facelbs.snap = True
    assert ts.use_snap and set(ts.snap_elements) == {"VERTEX", "FACE_NEAREST"}
    ob.facelbs.snap = True  # setting it again must not lose the saved state
    ob.facelbs.snap = False
    assert not ts.use_snap and set(ts.snap_elements) == {"INCREMENT"}


# ---------------------------------------------------------------- panel


def test_panel_draws_in_every_state(scene, tmp_path):
    assert "Select the face mesh" in draw_panel()  # nothing active
    empty = bpy.data.objects.new("E", None)
    scene.collection.objects.link(empty)
    activate(empty)
    assert "Select the face mesh" in draw_panel()  # not a mesh
    ob = make_face(scene)
    assert "No track imported" in draw_panel()
    import_take(scene, tmp_path, ob)
    log = draw_panel()
    assert "take1: 5 markers, 12 frames, 30 Hz, unknown" in log and "5 feature points" in log
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    log = draw_panel()
    assert "PAPER_AXIS, 15 groups" in log and "15 keys, frames 1-12" in log


def test_edit_mode_is_a_clear_error(scene, tmp_path):
    ob = make_face(scene)
    import_take(scene, tmp_path, ob)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        for op in (bpy.ops.facelbs.build_clusters, bpy.ops.facelbs.bake, bpy.ops.facelbs.clear):
            with pytest.raises(RuntimeError, match="Edit Mode") as err:
                op()
            assert "Traceback" not in str(err.value)
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    assert not [g for g in ob.vertex_groups if g.name.startswith("FP.")]


def test_baked_file_saves_and_reloads(scene, tmp_path):
    ob = make_face(scene)
    rest, names, pos, _ = import_take(scene, tmp_path, ob)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    expected = evaluated_coords(ob, 7)
    path = tmp_path / "baked.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), check_existing=False)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    ob = activate(bpy.data.objects["Face"])
    s = ob.facelbs
    assert s.has_track and s.n_keys == 3 * len(names) and s.collection.name == "FaceLBS Face"
    assert sorted(pipeline.marker_empties(ob)) == names
    np.testing.assert_allclose(evaluated_coords(ob, 7), expected, atol=1e-6)
    assert bpy.ops.facelbs.bake() == {"FINISHED"}  # the stored state drives a re-bake
    np.testing.assert_allclose(evaluated_coords(ob, 7), expected, atol=1e-6)
    assert bpy.ops.facelbs.clear() == {"FINISHED"}
    assert ob.data.shape_keys is None and not ob.children


def test_import_dialog_lists_every_reader_extension(scene):
    glob = bpy.ops.facelbs.import_track.get_rna_type().properties["filter_glob"].default
    assert {"*.csv", "*.trc", "*.c3d"} <= set(glob.split(";"))


def test_progress_is_silent_headless_and_ends_on_error():
    from addon.blender.progress import Progress

    with Progress(3) as p:
        p.step()
        p.update(10)
    assert p.value == 3  # clamped to the total
    with pytest.raises(ValueError):
        with Progress(2):
            raise ValueError("body failed")


def test_marker_names_blender_cannot_hold_are_refused(scene, tmp_path):
    ob = make_face(scene)
    long_name = "Marker" + "x" * 60
    csv = write_wide_csv(tmp_path / "long_names.csv", ["Jaw", long_name], np.zeros((3, 2, 3)))
    with pytest.raises(RuntimeError, match="too long") as err:
        bpy.ops.facelbs.import_track(filepath=str(csv), reduce_keys=False)
    assert long_name[:20] in str(err.value) and not ob.children


def test_the_defaults_are_seam_free_and_the_papers_clusters_one_choice_away(scene, tmp_path):
    """Build Clusters with nothing chosen: GEODESIC, SMOOTH (one group per marker); the paper's is named so."""
    ob = make_face(scene)
    _, names, _, _ = import_take(scene, tmp_path, ob)
    assert (ob.facelbs.cluster_method, ob.facelbs.cluster_falloff) == ("GEODESIC", "SMOOTH")
    assert bpy.ops.facelbs.build_clusters() == {"FINISHED"}
    assert ob.facelbs.built_falloff == "SMOOTH"
    assert sorted(g.name for g in ob.vertex_groups if g.name.startswith("FP.")) == sorted(f"FP.{m}" for m in names)
    assert "SMOOTH, 5 groups" in draw_panel()
    res = pipeline.build_clusters(ob)
    assert "SMOOTH" in res.message
    rna = bpy.ops.facelbs.build_clusters.get_rna_type().properties
    labels = {i.identifier: i.name for i in rna["method"].enum_items} | {
        i.identifier: i.name for i in rna["falloff"].enum_items
    }
    assert "paper" in labels["EUCLIDEAN"].lower() and "paper" in labels["PAPER_AXIS"].lower()
    assert pipeline.build_clusters(ob, method="EUCLIDEAN", falloff="PAPER_AXIS").info is not None
    assert ob.facelbs.built_falloff == "PAPER_AXIS"
