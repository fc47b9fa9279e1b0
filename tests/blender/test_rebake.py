"""The incremental bake: pipeline.bake(ob, groups=..., markers=...) rewrites exactly the keys whose
data or curve changed, and the face then moves as a whole bake would move it."""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blhelpers import evaluated_coords, fcurve_keys, make_face  # noqa: E402
from test_pipeline import FRAMES, import_take, reference  # noqa: E402

from addon.blender import anim, pipeline  # noqa: E402


def own_keys(ob) -> dict:
    """name -> (points (n, 3), curve keys (F, 2)) of every FaceLBS key."""
    key = ob.data.shape_keys
    n = len(ob.data.vertices)
    out = {}
    for kb in key.key_blocks:
        if kb.name.startswith(pipeline.KEY_PREFIX):
            co = np.empty(3 * n, dtype=np.float32)
            kb.points.foreach_get("co", co)
            out[kb.name] = (co.reshape(n, 3), fcurve_keys(anim.find_fcurve(key, pipeline.key_path(kb.name))))
    return out


def changed(a, b) -> set:
    return {k for k in a if k not in b or not (np.array_equal(a[k][0], b[k][0]) and np.array_equal(a[k][1], b[k][1]))}


@pytest.fixture
def baked(scene, tmp_path):
    ob = make_face(scene)
    rest, names, pos, _ = import_take(scene, tmp_path, ob)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert pipeline.bake(ob).info["partial"] is False
    return ob, rest, names, pos


def test_painted_group_rewrites_its_key_only(baked):
    ob, rest, names, pos = baked
    before = own_keys(ob)
    g = ob.vertex_groups[f"FP.{names[0]}.X"]
    g.add([0, 1, 2], 0.75, "REPLACE")
    res = pipeline.bake(ob, groups=[g.name, f"FP.{names[1]}.Y"])  # the second one is unchanged
    assert res.info["partial"] is True
    assert res.info["keys"] == [f"FaceLBS.{names[0]}.X"]
    assert set(res.info["looked_at"]) == {f"FaceLBS.{names[0]}.X", f"FaceLBS.{names[1]}.Y"}
    after = own_keys(ob)
    assert changed(after, before) == {f"FaceLBS.{names[0]}.X"}
    # Its curve is untouched: only the weights changed.
    np.testing.assert_array_equal(after[f"FaceLBS.{names[0]}.X"][1], before[f"FaceLBS.{names[0]}.X"][1])
    dF = pos - pos[0]
    for k in FRAMES:
        np.testing.assert_allclose(evaluated_coords(ob, 1 + k), reference(ob, rest, names, dF[k]), atol=1e-5)
    # Nothing changed since: nothing is written.
    assert pipeline.bake(ob, groups=[g.name]).info["keys"] == []


def test_edited_marker_curve_rewrites_its_keys_and_the_scale(baked):
    ob, rest, names, pos = baked
    before = own_keys(ob)
    e = pipeline.marker_empties(ob)[names[1]]
    frames = 1 + np.arange(len(pos))
    edited = pos.copy()
    edited[:, 1, 0] = pos[0, 1, 0] + 2.0 * (pos[:, 1, 0] - pos[0, 1, 0])  # a larger motion: a larger scale
    anim.write_fcurve(e, "location", 0, frames, edited[:, 1, 0])
    res = pipeline.bake(ob, markers=[names[1]])
    assert res.info["partial"] is True
    assert res.info["keys"] == [f"FaceLBS.{names[1]}.X"]
    after = own_keys(ob)
    assert changed(after, before) == {f"FaceLBS.{names[1]}.X"}
    k = f"FaceLBS.{names[1]}.X"
    assert not np.array_equal(after[k][0], before[k][0])  # the key's points carry the new scale
    dF = edited - edited[0]
    for f in FRAMES:
        np.testing.assert_allclose(evaluated_coords(ob, 1 + f), reference(ob, rest, names, dF[f]), atol=1e-5)


def test_a_changed_plan_gets_the_whole_bake(baked):
    ob, rest, names, pos = baked
    # Marker 4's Z flattened: its key must go, which only the whole bake does.
    e = pipeline.marker_empties(ob)[names[4]]
    anim.write_fcurve(e, "location", 2, [1, len(pos)], [pos[0, 4, 2]] * 2)
    res = pipeline.bake(ob, markers=[names[4]])
    assert res.info["partial"] is False
    assert f"FaceLBS.{names[4]}.Z" not in ob.data.shape_keys.key_blocks
    # A group removed: the same.
    ob.vertex_groups.remove(ob.vertex_groups[f"FP.{names[2]}.Y"])
    res = pipeline.bake(ob, groups=[f"FP.{names[2]}.Y"])
    assert res.info["partial"] is False
    assert f"FaceLBS.{names[2]}.Y" not in ob.data.shape_keys.key_blocks
    edited = pos.copy()
    edited[:, 4, 2] = pos[0, 4, 2]
    dF = edited - edited[0]
    np.testing.assert_allclose(evaluated_coords(ob, 8), reference(ob, rest, names, dF[7]), atol=1e-5)


def test_another_take_playing_gets_the_whole_bake(baked, tmp_path):
    ob, rest, names, pos = baked
    first = ob.facelbs.take
    import_take(bpy.context.scene, tmp_path, ob, name="take2", seed=3, names=names, pos=pos[::-1].copy())
    pipeline.bake(ob)
    pipeline.set_take(ob, first)
    ob.facelbs.take = "take2"  # the track now names take2, the Key plays the first one
    assert pipeline.bake(ob, groups=[f"FP.{names[0]}.X"]).info["partial"] is False


def test_reduced_curves_rebake_as_the_whole_bake_keys_them(scene, tmp_path):
    ob = make_face(scene)
    rest, names, pos, _ = import_take(scene, tmp_path, ob, n_frames=90, reduce_keys=True, key_tolerance=0.5)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    red = pipeline.bake(ob).info["reduced"]
    assert red is not None and red.fraction < 1.0
    e = pipeline.marker_empties(ob)[names[2]]
    at, val = anim.read_fcurve(e, "location", 0)
    anim.write_fcurve(e, "location", 0, at, val + 0.3 * np.sin(at / 7.0))
    res = pipeline.bake(ob, markers=[names[2]])
    assert res.info["partial"] and res.info["keys"] == [f"FaceLBS.{names[2]}.X"]
    partial = own_keys(ob)
    assert pipeline.bake(ob).info["partial"] is False
    assert not changed(own_keys(ob), partial)  # the whole bake keys exactly what the partial one did
    assert pipeline.bake(ob, markers=names).info["keys"] == []
