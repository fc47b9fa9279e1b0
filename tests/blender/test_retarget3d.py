"""Actor to character in Blender: neutral pose, head stabilization, automatic alignment, retargeted
motion, gains and head motion, on a synthetic take with known answers.

The character is a subdivided Suzanne; the actor's neutral markers are points of its surface
(sample.place_markers) moved into capture space by a known similarity (any axis-aligned
orientation, scale 0.001..1000). The take adds known expression offsets E(t) (in mesh space) and
a known rigid head motion H(t) (mesh space, H(0) = identity):
    capture(t) = sim^-1( H(t) (P + E(t)) )
so after stabilization and alignment the marker empties must hold P + E(t) (face-local), the
feature points P, and with head motion keyed the face must carry H(t) in world space.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blhelpers import dense_weights_from_groups, evaluated_coords, make_suzanne, mesh_coords, write_wide_csv  # noqa: E402
from mathutils import Euler, Vector  # noqa: E402

from addon.blender import anim, pipeline  # noqa: E402
from addon.core.capture import sample  # noqa: E402
from addon.core.deform import lbs  # noqa: E402
from addon.core.errors import FaceLBSError  # noqa: E402
from addon.core.retarget import align  # noqa: E402
from addon.core.retarget import proportions as retarget  # noqa: E402

NAMES = list(sample.FACE_MARKERS_33)
RIGID = ("ForeHead_L", "ForeHead_M", "ForeHead_R", "Nose_Bridge", "Eye_L_Lower", "Eye_R_Lower")
N_FRAMES = 40
RATE = 30.0  # the scene's fps: sample k is scene frame 1 + k
ROTATIONS = align.axis_rotations()


def _rot(axis, angle):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def make_take(points, seed=0, n=N_FRAMES, head=True, still=0):
    """(E (F, M, 3) expression offsets, H (F, 4, 4) head motion), both in mesh space, E(0) = 0, H(0) = I.

    Rigid markers never move on the head; the others move smoothly by 2-5 % of the face size.
    still: frames 0..still-1 hold the neutral head with a little expression wobble (a neutral range).
    """
    rng = np.random.default_rng(seed)
    size = np.ptp(points, axis=0).max()
    m = len(points)
    t = np.arange(n, dtype=np.float64)[:, None, None]
    amp = rng.uniform(0.02, 0.05, size=(1, m, 3)) * size
    w = rng.uniform(0.15, 0.45, size=(1, m, 3))
    ph = rng.uniform(0, 2 * np.pi, size=(1, m, 3))
    E = amp * (np.sin(w * t + ph) - np.sin(ph))
    if still:
        E[:still] = rng.normal(scale=0.002 * size, size=(still, m, 3))
        E[0] = 0.0
    rigid = [NAMES.index(r) for r in RIGID]
    E[:, rigid] = 0.0
    H = np.tile(np.eye(4), (n, 1, 1))
    if head:
        # Turn, nod and tilt about a pivot behind the face (the neck), and drift.
        pivot = points.mean(axis=0) + np.array([0.0, 0.6, -0.4]) * size
        tt = np.arange(n, dtype=np.float64)
        tt[:still] = 0.0
        yaw, pitch, roll = (np.radians(a) * np.sin(f * tt) for a, f in ((12, 0.21), (8, 0.33), (5, 0.17)))
        for k in range(n):
            R = _rot((0, 0, 1), yaw[k]) @ _rot((1, 0, 0), pitch[k]) @ _rot((0, 1, 0), roll[k])
            H[k, :3, :3] = R
            H[k, :3, 3] = pivot - R @ pivot + 0.05 * size * np.array([np.sin(0.1 * tt[k]), 0.0, np.sin(0.13 * tt[k])])
    return E, H


def head_moved(H, x):
    """(F, M, 3): H(f) applied to points x (F, M, 3) or (M, 3)."""
    x = np.broadcast_to(x, (len(H),) + np.shape(x)[-2:])
    return np.einsum("fab,fmb->fma", H[:, :3, :3], x) + H[:, None, :3, 3]


def write_take(tmp_path, sim, P, E, H, name="take"):
    """The capture csv: sim^-1(H (P + E))."""
    mesh_space = head_moved(H, P[None] + E)
    cap = sim.inverse().apply(mesh_space)
    return write_wide_csv(tmp_path / f"{name}.csv", NAMES, cap, rate=RATE)


def empties_positions(ob):
    return pipeline.sample_markers(ob)


def similarity(k, s):
    """The capture -> mesh similarity with rotation ROTATIONS[k] and scale s."""
    return align.Similarity(s, ROTATIONS[k], np.array([0.4, -0.7, 1.1]))


def setup(scene, tmp_path, k=0, s=1.0, seed=0, head=True, still=0):
    ob = make_suzanne(scene)
    rest = mesh_coords(ob)
    P = sample.place_markers(rest, layout="SUZANNE")
    E, H = make_take(P, seed=seed, head=head, still=still)
    sim = similarity(k, s)
    csv = write_take(tmp_path, sim, P, E, H)
    return SimpleNamespace(ob=ob, rest=rest, P=P, E=E, H=H, sim=sim, csv=csv, size=np.ptp(P, axis=0).max())


def run_import(csv, **options):
    return bpy.ops.facelbs.import_track(filepath=str(csv), **options, reduce_keys=False)


# ---------------------------------------------------------------- alignment + stabilization

CASES = [  # (rotation index, scale, units label)
    (0, 1.0, "M"),
    (5, 0.001, "MM"),
    (11, 1000.0, "UNKNOWN"),
    (17, 0.01, "CM"),
    (22, 1.0, "FILE"),
]


@pytest.mark.parametrize("k,s,units", CASES, ids=[f"rot{k}-x{s:g}" for k, s, _u in CASES])
def test_auto_alignment_and_stabilization_recover_the_known_answers(scene, tmp_path, k, s, units):
    c = setup(scene, tmp_path, k=k, s=s, seed=k)
    assert run_import(c.csv, align="AUTO", stabilize=True, units=units) == {"FINISHED"}
    st = c.ob.facelbs
    fp = pipeline.feature_points(c.ob)
    # Feature points: the true surface points, within 0.5 % of the face size (in practice ~1e-8).
    got = np.array([fp[m].location for m in NAMES])
    err = np.linalg.norm(got - c.P, axis=1) / c.size
    assert err.max() < 0.005, err.max()
    # The report: the orientation and scale found, the per-marker residuals, the fit residual summary.
    assert st.aligned and st.align_orientation == align.orientation_name(c.sim.R, align.axis_frame("Z", "-Y"))
    assert st.align_scale == pytest.approx(s, rel=1e-6)
    assert np.allclose(np.array(st.align_matrix).reshape(4, 4), c.sim.matrix(), rtol=1e-4, atol=1e-4 * c.size)
    res = np.array([item.residual for item in st.markers])
    assert res.max() < 0.005 * c.size and st.align_residual_max < 0.5
    assert "aligned 33 markers" in st.align_summary and "residual median" in st.align_summary
    # Stabilization: the rigid markers were chosen and the head motion is gone from the marker empties,
    # which hold P + E(t) face-local to 1e-6 of the face size.
    assert st.stabilized and set(st.stable_markers.split(", ")) <= set(RIGID)
    assert {item.name for item in st.markers if item.stable} == set(st.stable_markers.split(", "))
    assert st.stable_residual_max < 1e-6 * c.size
    pos = empties_positions(c.ob)
    motion = pos - pos[0]
    assert np.abs(motion - c.E).max() < 1e-6 * c.size
    assert np.abs(pos[0] - c.P).max() < 0.005 * c.size
    # The head really moved in the capture (it is not a no-op test): several % of the face size.
    assert np.abs(head_moved(c.H, c.P) - c.P).max() > 0.1 * c.size


def test_point_cloud_face_and_align_none_with_stabilization(scene, tmp_path):
    # A face without polygons aligns point to point; NONE keeps face-local coordinates but stabilizes.
    c = setup(scene, tmp_path, k=9, s=2.0, seed=3)
    me = c.ob.data
    cloud = bpy.data.meshes.new("Cloud")
    cloud.from_pydata([tuple(v) for v in c.rest], [], [])
    c.ob.data = cloud
    bpy.data.meshes.remove(me)
    assert run_import(c.csv, align="AUTO") == {"FINISHED"}
    fp = pipeline.feature_points(c.ob)
    got = np.array([fp[m].location for m in NAMES])
    assert np.linalg.norm(got - c.P, axis=1).max() < 0.005 * c.size
    pos = empties_positions(c.ob)
    assert np.abs(pos - pos[0] - c.E).max() < 1e-6 * c.size

    # NONE: the capture is already face-local (identity similarity); the head motion still comes out.
    csv = write_wide_csv(tmp_path / "local.csv", NAMES, head_moved(c.H, c.P[None] + c.E), rate=RATE)
    assert run_import(csv, align="NONE", stabilize=True) == {"FINISHED"}
    st = c.ob.facelbs
    assert st.stabilized and not st.aligned
    pos = empties_positions(c.ob)
    assert np.abs(pos - (c.P[None] + c.E)).max() < 1e-6 * c.size
    assert run_import(csv, align="NONE", stabilize=False) == {"FINISHED"}
    assert not c.ob.facelbs.stabilized
    assert np.abs(empties_positions(c.ob) - head_moved(c.H, c.P[None] + c.E)).max() < 1e-6 * c.size


# ---------------------------------------------------------------- bake, gains


def reference(ob, rest, dF):
    return rest + lbs.offsets(dense_weights_from_groups(ob, NAMES), dF)


def test_bake_matches_numpy_reference_and_gains_scale_it_exactly(scene, tmp_path):
    c = setup(scene, tmp_path, k=3, s=10.0, seed=1)
    assert run_import(c.csv, align="AUTO") == {"FINISHED"}
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    frames = (5, 17, 33)
    for f in frames:
        np.testing.assert_allclose(evaluated_coords(c.ob, 1 + f), reference(c.ob, c.rest, c.E[f]), atol=2e-5 * c.size)
    base = {f: evaluated_coords(c.ob, 1 + f) - c.rest for f in frames}

    # Gains are read at bake time: no re-import. Global 1.5, the left mouth corner 0 and the chin 2.
    st = c.ob.facelbs
    st.gain = 1.5
    g = np.ones(len(NAMES))
    for m, v in (("Mouth_Corner_L", 0.0), ("Chin_M", 2.0)):
        st.markers[NAMES.index(m)].gain = v
        g[NAMES.index(m)] = v
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    W = dense_weights_from_groups(c.ob, NAMES)
    for f in frames:
        got = evaluated_coords(c.ob, 1 + f) - c.rest
        np.testing.assert_allclose(got, lbs.offsets(W, 1.5 * g[:, None] * c.E[f]), atol=3e-5 * c.size)
    # Only the global gain: exactly 1.5 x the first bake.
    for m in ("Mouth_Corner_L", "Chin_M"):
        st.markers[NAMES.index(m)].gain = 1.0
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    for f in frames:
        np.testing.assert_allclose(evaluated_coords(c.ob, 1 + f) - c.rest, 1.5 * base[f], atol=2e-5 * c.size)
    # The import's gain option is the take's gain; per-marker gains survive a re-import by name.
    st.markers[NAMES.index("Chin_M")].gain = 0.5
    assert run_import(c.csv, align="AUTO", gain=2.0) == {"FINISHED"}
    assert st.gain == pytest.approx(2.0) and st.markers[NAMES.index("Chin_M")].gain == pytest.approx(0.5)
    np.testing.assert_allclose(pipeline.marker_gains(c.ob)[NAMES.index("Chin_M")], 1.0)


def test_feature_points_stay_editable_after_auto(scene, tmp_path):
    c = setup(scene, tmp_path, k=14, s=1.0, seed=2)
    assert run_import(c.csv, align="AUTO") == {"FINISHED"}
    fp = pipeline.feature_points(c.ob)
    chin = fp["Chin_M"]
    # Feature points sit on the surface, not necessarily on vertices; snapping puts them on vertices.
    moved = c.rest[int(np.argmin(np.linalg.norm(c.rest - (c.P[NAMES.index("Chin_M")] + [0.15, 0, 0]), axis=1)))]
    chin.location = Vector(tuple(moved + [0.01, 0.0, 0.0]))
    assert bpy.ops.facelbs.snap_feature_points() == {"FINISHED"}
    np.testing.assert_allclose(chin.location, moved, atol=1e-6)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    np.testing.assert_allclose(chin.location, moved, atol=1e-6)  # re-clustered around it
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    v = int(np.argmin(np.linalg.norm(c.rest - moved, axis=1)))
    # The centroid vertex follows its marker exactly.
    np.testing.assert_allclose(
        evaluated_coords(c.ob, 1 + 20)[v] - c.rest[v], c.E[20, NAMES.index("Chin_M")], atol=2e-5 * c.size
    )


# ---------------------------------------------------------------- head motion


def test_head_motion_empty_replays_the_head_in_world_space_and_clear_removes_it(scene, tmp_path):
    c = setup(scene, tmp_path, k=7, s=0.001, seed=4)
    ob = c.ob
    ob.location = (0.3, -1.2, 0.8)
    ob.rotation_euler = Euler((0.2, -0.1, 0.7))
    ob.scale = (1.5, 1.5, 1.5)
    # The user's own object animation (constant location keys) must stay untouched.
    for f in (1, 40):
        ob.keyframe_insert("location", frame=f)
    user_action = ob.animation_data.action
    user_keys = {(fc.data_path, fc.array_index): [tuple(k.co) for k in fc.keyframe_points] for fc in anim.fcurves(ob)}
    scene.frame_set(1)
    W0 = np.array(ob.matrix_world)
    assert run_import(c.csv, align="AUTO", head_motion="EMPTY") == {"FINISHED"}
    st = ob.facelbs
    head = st.head_object
    assert head is not None and head.name == "Face.HEAD" and head.type == "EMPTY"
    assert head.animation_data.action.get("facelbs_role") == "HEAD_ACTION"
    cons = [con for con in ob.constraints if con.type == "CHILD_OF"]
    assert len(cons) == 1 and cons[0].target == head
    fp = pipeline.feature_points(ob)
    mk = pipeline.marker_empties(ob)
    fp_local = np.array([fp[m].location for m in NAMES])
    for f in (0, 9, 23, 39):
        scene.frame_set(1 + f)
        bpy.context.view_layer.update()
        # The face carries the head motion: W0 H(f), so each feature point is where the head put it ...
        want_fp = head_moved(c.H[f : f + 1], fp_local)[0] @ W0[:3, :3].T + W0[:3, 3]
        got_fp = np.array([fp[m].matrix_world.translation for m in NAMES])
        np.testing.assert_allclose(got_fp, want_fp, atol=2e-5 * c.size * 1.5)
        # ... and the markers play the actor's whole motion (head + expression) on the character.
        want_mk = head_moved(c.H[f : f + 1], c.P[None] + c.E[f : f + 1])[0] @ W0[:3, :3].T + W0[:3, 3]
        got_mk = np.array([mk[m].matrix_world.translation for m in NAMES])
        np.testing.assert_allclose(got_mk, want_mk, atol=2e-5 * c.size * 1.5)
    scene.frame_set(1)  # the neutral frame: the rest pose, unchanged
    bpy.context.view_layer.update()
    np.testing.assert_allclose(np.array(ob.matrix_world), W0, atol=1e-5)
    # The bake is unaffected by the head motion (it deforms in face space).
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    np.testing.assert_allclose(evaluated_coords(ob, 1 + 23), reference(ob, c.rest, c.E[23]), atol=2e-5 * c.size)
    # The user's animation is as it was.
    assert ob.animation_data.action == user_action
    assert {
        (fc.data_path, fc.array_index): [tuple(k.co) for k in fc.keyframe_points] for fc in anim.fcurves(ob)
    } == user_keys

    # Re-importing replaces the empty (never two); without head motion it is gone; clear removes it all.
    assert run_import(c.csv, align="AUTO", head_motion="EMPTY") == {"FINISHED"}
    assert len([o for o in bpy.data.objects if o.get("facelbs_role") == "HEAD"]) == 1
    assert len([con for con in ob.constraints if con.type == "CHILD_OF"]) == 1
    assert run_import(c.csv, align="AUTO", head_motion="NONE") == {"FINISHED"}
    assert not [o for o in bpy.data.objects if o.get("facelbs_role") == "HEAD"] and not ob.constraints
    assert run_import(c.csv, align="AUTO", head_motion="EMPTY") == {"FINISHED"}
    assert bpy.ops.facelbs.clear() == {"FINISHED"}
    assert not [o for o in bpy.data.objects if o.get("facelbs_role") == "HEAD"]
    assert not [a for a in bpy.data.actions if a.get("facelbs_role") == "HEAD_ACTION"]
    assert not [con for con in ob.constraints if con.type == "CHILD_OF"]
    scene.frame_set(20)
    bpy.context.view_layer.update()
    np.testing.assert_allclose(np.array(ob.matrix_world), W0, atol=1e-5)
    assert ob.animation_data.action == user_action
    assert {
        (fc.data_path, fc.array_index): [tuple(k.co) for k in fc.keyframe_points] for fc in anim.fcurves(ob)
    } == user_keys


# ---------------------------------------------------------------- neutral range, stable set, overrides


def test_neutral_range_and_user_stable_markers(scene, tmp_path):
    c = setup(scene, tmp_path, k=2, s=1.0, seed=5, still=6)
    picked = "ForeHead_L, ForeHead_M, ForeHead_R, Nose_Bridge"
    res = pipeline.import_track(
        c.ob, c.csv, align="AUTO", neutral_frame=0, neutral_frame_end=5, stable_markers=picked, reduce_keys=False
    )
    st = c.ob.facelbs
    assert (st.neutral_frame, st.neutral_frame_end) == (0, 5)
    assert st.stable_markers == picked
    assert [item.name for item in st.markers if item.stable] == picked.split(", ")
    # The neutral pose is the average over samples 0-5, in the empties and in the bake. (It is off the
    # surface by the wobble, so the fitted similarity differs a little from the true one: the motion is
    # the true offsets mapped by the fitted similarity.)
    fit = res.info["retarget"].sim
    lin = fit.s * fit.R @ c.sim.R.T / c.sim.s
    assert abs(fit.s / c.sim.s - 1) < 0.01
    mean = c.E[:6].mean(axis=0)
    pos = empties_positions(c.ob)
    assert np.abs((pos - pos[:6].mean(axis=0)) - (c.E - mean) @ lin.T).max() < 1e-6 * c.size
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    np.testing.assert_allclose(
        evaluated_coords(c.ob, 1 + 30), reference(c.ob, c.rest, (c.E[30] - mean) @ lin.T), atol=2e-5 * c.size
    )

    # Bad picks are one clear error naming the file and what is wrong (the operator reports it).
    with pytest.raises(RuntimeError, match="take.csv: unknown stable marker 'Nose_Tipp'.*'Nose_Tip'"):
        run_import(c.csv, stable_markers="ForeHead_M, Nose_Tipp, Brow_M")
    with pytest.raises(RuntimeError, match="neutral range 8-4 ends before it starts"):
        run_import(c.csv, neutral_frame=8, neutral_frame_end=4)
    with pytest.raises(FaceLBSError, match="neutral range end 40 is outside the take"):
        pipeline.import_track(c.ob, c.csv, neutral_frame_end=40, reduce_keys=False)
    with pytest.raises(FaceLBSError, match="cannot stabilize on the stable markers given: .*at least 3"):
        pipeline.import_track(c.ob, c.csv, stable_markers="ForeHead_L, ForeHead_M", reduce_keys=False)


def test_axis_overrides(scene, tmp_path):
    k = 6
    c = setup(scene, tmp_path, k=k, s=1.0, seed=6)
    name = align.orientation_name(c.sim.R, align.axis_frame("Z", "-Y"))
    assert run_import(c.csv, orientation=name) == {"FINISHED"}
    st = c.ob.facelbs
    assert st.align_orientation == name
    got = np.array([pipeline.feature_points(c.ob)[m].location for m in NAMES])
    assert np.linalg.norm(got - c.P, axis=1).max() < 0.005 * c.size
    # An orientation that turns the face upside down is what the user asked for: it is used (and fits badly).
    up, fwd = name.split("_UP_")
    flipped = f"{up[1:] if up.startswith('-') else '-' + up}_UP_{fwd}"
    res = pipeline.import_track(c.ob, c.csv, orientation=flipped, reduce_keys=False)
    assert st.align_orientation == flipped
    assert any("fit" in w or "name" in w for w in res.warnings)
    # The capture's stated up axis is only a preference: a wrong one does not break a clean fit.
    assert run_import(c.csv, up_axis="Y") == {"FINISHED"}
    assert st.align_orientation == name
    with pytest.raises(FaceLBSError, match="orientation 'UP_Y' is not like"):
        pipeline.import_track(c.ob, c.csv, orientation="UP_Y", reduce_keys=False)
    with pytest.raises(FaceLBSError, match="gain must be a number >= 0"):
        pipeline.import_track(c.ob, c.csv, gain=-1.0, reduce_keys=False)
    with pytest.raises(FaceLBSError, match="unknown head motion"):
        pipeline.import_track(c.ob, c.csv, head_motion="PARENT", reduce_keys=False)


def test_mesh_imported_y_up_is_found(scene, tmp_path):
    # The same character with its vertices turned Y up (looking along +Z), as an OBJ imported without
    # axis conversion: AUTO tries Z up, sees the names disagree, and fits it Y up.
    c = setup(scene, tmp_path, k=0, s=1.0, seed=7)
    to_y = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # (x, y, z) -> (x, z, -y)
    c.ob.data.vertices.foreach_set("co", (c.rest @ to_y.T).astype(np.float32).ravel())
    c.ob.data.update()
    assert run_import(c.csv) == {"FINISHED"}
    st = c.ob.facelbs
    assert "mesh Y up looking along Z" in st.align_summary
    got = np.array([pipeline.feature_points(c.ob)[m].location for m in NAMES])
    assert np.linalg.norm(got - c.P @ to_y.T, axis=1).max() < 0.005 * c.size
    pos = empties_positions(c.ob)
    assert np.abs((pos - pos[0]) - c.E @ to_y.T).max() < 1e-6 * c.size


def test_local_proportions_scale_each_markers_motion(scene, tmp_path):
    # The character is the actor with a 30 % wider face: with local scaling the markers move more
    # where the character is bigger, exactly by retarget.local_scale_ratios of the fit.
    c = setup(scene, tmp_path, k=4, s=1.0, seed=8, head=False)
    wide = c.rest * np.array([1.3, 1.0, 1.0])
    c.ob.data.vertices.foreach_set("co", wide.astype(np.float32).ravel())
    c.ob.data.update()
    res = pipeline.import_track(c.ob, c.csv, local_scale=True, reduce_keys=False)
    st = c.ob.facelbs
    rt = res.info["retarget"]
    assert st.local_scale
    neutral_cap = c.sim.inverse().apply(c.P)
    want = retarget.local_scale_ratios(neutral_cap, rt.feature_points, rt.sim.s)
    got = np.array([item.scale_ratio for item in st.markers])
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert got.max() > 1.05
    pos = empties_positions(c.ob)
    expect = want[None, :, None] * (c.E @ (rt.sim.s * rt.sim.R @ c.sim.R.T / c.sim.s).T)
    assert np.abs((pos - pos[0]) - expect).max() < 1e-5 * c.size
    plain = pipeline.import_track(c.ob, c.csv, local_scale=False, reduce_keys=False).info["retarget"]
    assert plain.ratios is None and not st.local_scale


def test_panel_shows_the_retargeting_report(scene, tmp_path):
    from test_import_options import _Layout, _texts

    c = setup(scene, tmp_path, k=0, s=1.0, seed=9)
    assert run_import(c.csv, head_motion="EMPTY") == {"FINISHED"}
    log = []
    bpy.types.FACELBS_PT_main.draw(SimpleNamespace(layout=_Layout(log)), bpy.context)
    texts = _texts(log)
    st = c.ob.facelbs
    assert f"Stable: {st.stable_markers}" in texts
    assert any(t.startswith("Aligned Z_UP_-Y_FORWARD, scale 1") for t in texts)
    assert any(t.startswith("Fit residual median") for t in texts)
    assert "Head motion on Face.HEAD" in texts
    assert ("prop", "neutral_frame_end") in log and ("prop", "gain") in log
    row = []
    item = st.markers[0]
    bpy.types.FACELBS_UL_markers.draw_item(None, bpy.context, _Layout(row), st, item, 0, st, "marker_index")
    assert (item.name, "PINNED") in row and ("prop", "gain") in row
    assert any(t.startswith("fit ") and t.endswith("%") for t, _i in row if isinstance(t, str))


def test_gaps_and_operator_defaults(scene, tmp_path):
    rna = bpy.ops.facelbs.import_track.get_rna_type().properties
    got = {
        k: rna[k].default
        for k in (
            "align",
            "stabilize",
            "stable_markers",
            "neutral_frame_end",
            "head_motion",
            "up_axis",
            "orientation",
            "mesh_up",
            "gain",
            "local_scale",
        )
    }
    assert got == {
        "align": "AUTO",
        "stabilize": True,
        "stable_markers": "",
        "neutral_frame_end": -1,
        "head_motion": "NONE",
        "up_axis": "FILE",
        "orientation": "AUTO",
        "mesh_up": "AUTO",
        "gain": pytest.approx(1.0),
        "local_scale": False,
    }
    assert len(rna["orientation"].enum_items) == 25  # AUTO and the 24 axis-aligned orientations
    # A marker lost for 16 samples and a stable one for 2 (no gap filling): the import still stabilizes
    # (on the stable markers seen) and aligns, the gaps are stored, and the rest of the take is exact.
    c = setup(scene, tmp_path, k=1, s=1.0, seed=10)
    mesh_space = head_moved(c.H, c.P[None] + c.E)
    cap = c.sim.inverse().apply(mesh_space)
    lip, brow = NAMES.index("Lip_Upper_L"), NAMES.index("ForeHead_L")
    cap[10:26, lip] = np.nan
    cap[5:7, brow] = np.nan
    csv = write_wide_csv(tmp_path / "gappy.csv", NAMES, cap, rate=RATE)
    assert run_import(csv, fill_gaps=False) == {"FINISHED"}
    st = c.ob.facelbs
    assert [(g.start, g.length) for g in st.markers[lip].gaps] == [(10, 16)]
    assert [(g.start, g.length) for g in st.markers[brow].gaps] == [(5, 2)]
    pos = empties_positions(c.ob)
    ok = np.ones(len(pos), dtype=bool)
    ok[10:26] = False
    assert np.abs((pos - pos[0] - c.E)[ok]).max() < 1e-6 * c.size
    assert st.n_flagged == 0 and st.stabilized and st.aligned
