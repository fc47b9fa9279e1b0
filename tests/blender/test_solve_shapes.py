"""The take onto the face's own shape keys: ICT-FaceKit's head with its 47 expression keys, a take made
from sparse weights of those keys seen through 33 markers, solved back with pipeline.solve_shapes."""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blhelpers import activate, evaluated_coords, write_wide_csv  # noqa: E402

from addon.blender import anim, pipeline  # noqa: E402
from addon.core.capture import sample  # noqa: E402
from addon.core.deform.shapes import eligible  # noqa: E402
from addon.core.errors import FaceLBSError  # noqa: E402

SKIN = 9409
F = 90


@pytest.fixture
def ict(scene, shared_data, tmp_path):
    z = np.load(shared_data / "meshes" / "ictfacekit_expressions47.npz")
    assert bpy.ops.wm.obj_import(filepath=str(shared_data / "meshes" / "ictfacekit_generic_neutral_mesh.obj")) == {
        "FINISHED"
    }
    ob = activate(bpy.context.selected_objects[0])
    rest = pipeline.rest_positions(ob)
    names = [str(n) for n in z["names"]]
    D = z["deltas"].astype(np.float64)
    ob.shape_key_add(name="Basis", from_mix=False)
    for name, d in zip(names, D):
        kb = ob.shape_key_add(name=name, from_mix=False)
        kb.points.foreach_set("co", (rest + d).astype(np.float32).ravel())
        kb.value = 0.0  # a rig at rest (a new key's value is 1 in Blender 5)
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
    assert bpy.ops.facelbs.build_clusters(falloff="PAPER_AXIS") == {"FINISHED"}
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
         "--no-stabilize", "--solve-shapes", "--residual", "LBS", "--out", out],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "[facelbs] solve: Solved 90 frames onto 35 shape keys" in proc.stdout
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
