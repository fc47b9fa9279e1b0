"""The take onto the face's own shape keys: ICT-FaceKit's head with its 47 expression keys, a take made
from sparse weights of those keys seen through 33 markers, solved back with pipeline.solve_shapes."""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blhelpers import activate, draw_panel, evaluated_coords, write_wide_csv  # noqa: E402

from addon.blender import anim, pipeline  # noqa: E402
from addon.core.capture import sample  # noqa: E402
from addon.core.deform.shapes import eligible  # noqa: E402
from addon.core.errors import FaceLBSError  # noqa: E402

SKIN = 9409
F = 90


@pytest.fixture
def ict_rig(scene, shared_data):
    """ICT-FaceKit's head with its 47 expression targets as shape keys: (ob, names, deltas, rest)."""
    z = np.load(shared_data / "meshes" / "ictfacekit_expressions47.npz")
    assert bpy.ops.wm.obj_import(filepath=str(shared_data / "meshes" / "ictfacekit_generic_neutral_mesh.obj")) == {
        "FINISHED"
    }
    ob = activate(bpy.context.selected_objects[0])
    rest = pipeline.rest_positions(ob)
    names = [str(n) for n in z["names"]]
    D = z["deltas"].astype(np.float64)
    assert pipeline.add_keys(ob, names, D) == names  # a rig at rest
    assert all(ob.data.shape_keys.key_blocks[n].value == 0.0 for n in names)
    return ob, names, D, rest


@pytest.fixture
def ict(ict_rig, tmp_path):
    ob, names, D, rest = ict_rig
    at = sample.place_markers(rest[:SKIN], front_axis="Z", up_axis="Y")
    idx = np.array([np.argmin(np.linalg.norm(rest[:SKIN] - p, axis=1)) for p in at])
    # Sparse, smooth weights of the keys the markers see (eye rotations and pupils move no skin marker).
    rng = np.random.default_rng(4)
    size = float(np.linalg.norm(np.ptp(rest, axis=0)))
    seen = np.flatnonzero(eligible(D[:, idx], names, size)[0])
    Wt = np.zeros((F, len(names)))
    t = np.arange(F)
    for c in np.arange(0.0, F, 8.0):
        Wt[:, rng.choice(seen)] += rng.uniform(0.3, 1.0) * np.exp(-0.5 * ((t - c) / rng.uniform(6, 14)) ** 2)
    Wt = np.clip(Wt, 0, 1)
    Wt[0] = 0.0  # the neutral frame
    pos = rest[idx][None] + np.einsum("fk,kmc->fmc", Wt, D[:, idx])
    csv = write_wide_csv(tmp_path / "shapes.csv", list(sample.FACE_MARKERS_33), pos, rate=30.0)
    pipeline.import_track(ob, csv, align="NONE", stabilize=False, reduce_keys=False)
    return ob, names, D, Wt, idx, rest


def user_keys(ob) -> dict:
    n = len(ob.data.vertices)
    out = {}
    for kb in ob.data.shape_keys.key_blocks:
        if not kb.name.startswith("FaceLBS."):
            co = np.empty(3 * n, np.float32)
            kb.points.foreach_get("co", co)
            out[kb.name] = (co, kb.value)
    return out


def test_the_take_is_solved_onto_the_faces_own_keys(ict):
    ob, names, D, Wt, idx, rest = ict
    before = user_keys(ob)
    res = pipeline.solve_shapes(ob)
    print("\n" + res.message)
    sol = res.info["solve"]
    assert "eyeLookDown_L" in sol.left_out and "fit at the feature points" in res.message
    key = ob.data.shape_keys
    frames = pipeline.bake_frames(ob)
    got = np.zeros_like(Wt)
    for k, n in enumerate(names):
        cur = anim.read_fcurve(key, pipeline.key_path(n))
        if cur is not None:
            got[:, k] = np.interp(frames, *cur)
    used = sol.used
    assert np.median(np.abs(got[:, used] - Wt[:, used])) <= 0.05
    assert got.min() >= 0.0 and got.max() <= 1.0
    assert not [fc for fc in anim.fcurves(key) if fc.data_path.startswith('key_blocks["FaceLBS.')]
    # The face the keys make, against the face the take was made from (skin, every 15th frame).
    err = motion = 0.0
    for f in range(0, F, 15):
        true = np.einsum("k,kvc->vc", Wt[f], D[:, :SKIN])
        ev = evaluated_coords(ob, frames[f])[:SKIN] - rest[:SKIN]
        err += ((ev - true) ** 2).sum()
        motion += (true**2).sum()
    assert np.sqrt(err / motion) <= 0.02
    # The user's keys themselves are untouched.
    after = user_keys(ob)
    assert all(np.array_equal(after[n][0], before[n][0]) for n in before)


def test_residual_lbs_makes_the_feature_points_exact_and_clear_keeps_the_keys(ict):
    ob, names, D, Wt, idx, rest = ict
    before = user_keys(ob)
    with pytest.raises(FaceLBSError, match="build clusters"):
        pipeline.solve_shapes(ob, residual="LBS")
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.solve_shapes(residual="LBS", keys="") == {"FINISHED"}
    frames = pipeline.bake_frames(ob)
    pos = pipeline.sample_markers(ob)
    size = np.linalg.norm(np.ptp(rest, axis=0))
    for f in (20, 45, 70):
        ev = evaluated_coords(ob, frames[f])
        np.testing.assert_allclose(ev[idx] - rest[idx], pos[f] - pos[0], atol=1e-5 * size)
    # Live leaves a solved take's markers to a new solve; a plain Bake makes it an LBS take again.
    from addon.blender import live

    ob.facelbs.live = True
    e = pipeline.marker_empties(ob)["ForeHead_M"]
    at, val = anim.read_fcurve(e, "location", 1)
    anim.write_fcurve(e, "location", 1, at, val + 0.01)
    n = len(live.history)
    bpy.context.view_layer.update()
    assert len(live.history) == n and "solve again" in ob.facelbs.live_status
    ob.facelbs.live = False
    res = pipeline.bake(ob)
    assert "solved shape-key curves replaced" in res.message
    key = ob.data.shape_keys
    assert not [fc for fc in anim.fcurves(key) if not fc.data_path.startswith('key_blocks["FaceLBS.')]
    assert bpy.ops.facelbs.clear() == {"FINISHED"}
    after = user_keys(ob)
    assert set(after) == set(before) and all(np.array_equal(after[n][0], before[n][0]) for n in before)
    assert ob.data.shape_keys.animation_data is None or ob.data.shape_keys.animation_data.action is None


def test_bad_requests_are_clear_errors(ict):
    ob = ict[0]
    with pytest.raises(FaceLBSError, match="no shape key 'jawOpen'"):
        pipeline.solve_shapes(ob, keys="jawLeft, jawOpen")
    with pytest.raises(FaceLBSError, match="unknown residual"):
        pipeline.solve_shapes(ob, residual="ALL")
    res = pipeline.solve_shapes(ob, keys="jawLeft, mouthSmile_L")
    assert res.info["keys"] == ["jawLeft", "mouthSmile_L"]


def test_cli_solves_onto_the_shape_keys_of_a_blend(ict, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    ob = ict[0]
    name = ob.name
    src, out = tmp_path / "rig.blend", tmp_path / "solved.blend"
    pipeline.clear(ob)  # the rig as a user has it: its 47 keys, no FaceLBS data
    bpy.ops.wm.save_as_mainfile(filepath=str(src), copy=True)
    csv = tmp_path / "shapes.csv"
    cli = Path(__file__).resolve().parents[2] / "scripts" / "facelbs.py"
    proc = subprocess.run(
        [sys.executable, str(cli), "--blend", src, "--mesh", ob.name, "--track", csv, "--align", "NONE",
         "--no-stabilize", "--solve-shapes", "--residual", "LBS", "--curvature", "5", "--out", out],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "[facelbs] solve: Solved 90 frames onto 35 shape keys" in proc.stdout
    assert "curvature 5 (as given)" in proc.stdout
    bpy.ops.wm.open_mainfile(filepath=str(out))
    key = bpy.data.objects[name].data.shape_keys
    paths = {fc.data_path for fc in anim.fcurves(key)}
    assert 'key_blocks["jawLeft"].value' in paths and any(p.startswith('key_blocks["FaceLBS.') for p in paths)


def test_arkit_preset_finds_the_faces_arkit_keys(ict):
    ob = ict[0]
    res = pipeline.solve_shapes(ob, keys="ARKIT")
    used = set(res.info["keys"])
    assert "mouthSmile_L" in used and "jawLeft" in used
    assert not used & {"cheekRaiser_L", "cheekRaiser_R"}  # ICT's own, not ARKit's
    assert "eyeLookDown_L" in res.info["solve"].left_out  # ARKit's, but no marker sees it


def test_reduced_weight_curves_stay_within_the_tolerance(ict):
    """With key reduction on, each weight curve keeps a few of its samples, and no vertex of the face
    moves by more than the tolerance (of the face's size) off where the unreduced curves put it."""
    ob, names, D, Wt, idx, rest = ict
    full = pipeline.solve_shapes(ob, reduce_keys=False)
    assert full.info["reduced"] is None
    key = ob.data.shape_keys
    frames = pipeline.bake_frames(ob)
    used = full.info["keys"]
    sampled = {n: np.interp(frames, *anim.read_fcurve(key, pipeline.key_path(n))) for n in used}
    res = pipeline.solve_shapes(ob, reduce_keys=True, key_tolerance=0.05)
    print("\n" + res.message)
    assert "weight keys:" in res.message and ob.facelbs.reduce_keys
    red = res.info["reduced"]
    assert red.fraction < 0.5
    size = float(np.linalg.norm(np.ptp(rest, axis=0)))
    k_of = {n: k for k, n in enumerate(names)}
    n_keys = 0
    diff = np.zeros((len(frames[::5]), len(used)))
    for i, n in enumerate(used):
        at, val = anim.read_fcurve(key, pipeline.key_path(n))
        n_keys += len(at)
        diff[:, i] = (np.interp(frames, at, val) - sampled[n])[::5]
    assert n_keys < 0.5 * len(used) * len(frames)
    # The whole face, every key together: each vertex's distance from where the unreduced curves put it.
    face = np.einsum("fk,kvc->fvc", diff, D[[k_of[n] for n in used]])
    worst = float(np.linalg.norm(face, axis=2).max())
    said = float(res.message.split("off by more than ")[1].split(" %")[0]) / 100 * size
    print(f"the face off by {100 * worst / size:.4f} % at most, {100 * said / size:.4f} % said")
    assert worst <= said * 1.001 + 1e-6 * size and said <= 0.0005 * size * 1.001  # 0.05 %, float32 keys


def test_no_key_keeps_a_value_no_curve_drives(ict, tmp_path):
    """After a bake, a solve with residual NONE plays the shapes alone (the LBS keys rest, not where the
    last frame left them); a take that solves nothing leaves the keys another take solved at rest."""
    ob, names, D, Wt, idx, rest = ict
    frames = pipeline.bake_frames(ob)
    scene = bpy.context.scene
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="SMOOTH") == {"FINISHED"}
    pipeline.bake(ob)
    scene.frame_set(int(frames[45]))  # the LBS keys now hold that frame's values
    pipeline.solve_shapes(ob, residual="NONE")
    size = float(np.linalg.norm(np.ptp(rest, axis=0)))
    for f in (0, 45):
        true = np.einsum("k,kvc->vc", Wt[f], D)
        ev = evaluated_coords(ob, frames[f]) - rest
        assert np.abs(ev - true).max() <= 0.02 * size, f
    assert np.abs(evaluated_coords(ob, frames[0]) - rest).max() <= 1e-3 * size
    # A second take, baked by LBS from the same markers: the solved keys rest while it plays.
    pos = pipeline.sample_markers(ob)
    csv = write_wide_csv(tmp_path / "lbs.csv", list(sample.FACE_MARKERS_33), pos, rate=30.0)
    pipeline.import_track(ob, csv, align="NONE", stabilize=False, reduce_keys=False, take_name="LBS")
    pipeline.bake(ob)
    scene.frame_set(int(frames[45]))
    key = ob.data.shape_keys
    assert pipeline.active_take(ob) == "LBS"
    assert all(key.key_blocks[n].value == 0.0 for n in names)
    pipeline.set_take(ob, "shapes")
    scene.frame_set(int(frames[45]))
    assert max(key.key_blocks[n].value for n in names) > 0.2


@pytest.mark.parametrize(
    "take, fit_median, fit_max", [("Cheeks", 0.77, 1.82), ("Eyebrows", 0.36, 0.92)]
)  # fmt: skip
def test_real_animface_takes_onto_the_ict_rig(ict_rig, shared_data, take, fit_median, fit_max):
    """The real AnimFace captures (41 markers, cm, Y up) on ICT-FaceKit's 47 keys: the report's fit at
    the feature points (the actor's face is not the rig's: what the shapes cannot explain), the keys
    used, the weights within [0, 1]; with residual LBS the feature points follow the markers exactly."""
    ob, names, D, rest = ict_rig
    path = shared_data / "face_mocap" / f"AnimFace_{take}MoCap_41markers_60Hz.csv"
    pipeline.import_track(ob, path, align="AUTO", units="CM", up_axis="Y")
    res = pipeline.solve_shapes(ob)
    print(f"\n{take}: {res.message}")
    sol, err = res.info["solve"], res.info["error_pct"]
    assert len(res.info["keys"]) == 35 and {"eyeLookDown_L", "PupilDilate_R"} <= set(sol.left_out)
    assert sol.weights.min() >= 0.0 and sol.weights.max() <= 1.0
    assert sol.weights.max() >= 0.5  # the take does move the rig
    # Measured: Cheeks 0.77 % median, 1.82 % max; Eyebrows 0.36 % / 0.92 % of the face size.
    assert np.median(err) <= 1.25 * fit_median and err.max() <= 1.25 * fit_max
    assert f"{np.median(err):.3f} % median" in res.message
    key = ob.data.shape_keys
    for n in res.info["keys"]:
        at, val = anim.read_fcurve(key, pipeline.key_path(n))
        assert val.min() >= 0.0 and val.max() <= 1.0
    assert pipeline.build_clusters(ob, method="GEODESIC", falloff="SMOOTH")
    res = pipeline.solve_shapes(ob, residual="LBS", reduce_keys=False)  # exact: no key reduction
    frames = pipeline.bake_frames(ob)
    sol, verts = res.info["solve"], res.info["vertices"]
    size = float(np.linalg.norm(np.ptp(rest, axis=0)))
    f = int(np.argmax(res.info["error_pct"]))  # where the shapes leave the most over
    ev = evaluated_coords(ob, frames[f])
    dF = sol.fit[f] + sol.residual[f]  # the markers' motion in the face's space, as the bake reads it
    assert np.linalg.norm(sol.residual[f], axis=1).max() >= 0.01 * size
    np.testing.assert_allclose(ev[verts] - rest[verts], dF, atol=1e-5 * size)


def test_the_panel_lists_the_keys_the_markers_see(ict):
    ob, names, D, Wt, idx, rest = ict
    seen, unseen = pipeline.visible_keys(ob)
    assert len(seen) == 35 and len(unseen) == 12 and "eyeLookUp_L" in unseen and "jawLeft" in seen
    assert pipeline.visible_keys(ob) == (seen, unseen)  # remembered: a redraw reads no key
    log = draw_panel()
    assert any(text.startswith("browDown_L, browDown_R, browOuterUp_L") for text in log)
    assert any(text.startswith("Markers cannot see: PupilDilate_L") for text in log)
    ob.shape_key_remove(ob.data.shape_keys.key_blocks["jawLeft"])
    seen2, _ = pipeline.visible_keys(ob)
    assert "jawLeft" not in seen2 and len(seen2) == 34
