"""GEODESIC clusters and SMOOTH weights through Blender: groups an animator paints, baked exactly."""

import bpy
import numpy as np
import pytest
from blhelpers import evaluated_coords, make_face, mesh_coords, synthetic_track, write_wide_csv

from addon.blender import pipeline, vgroups
from addon.core.deform import lbs


def _two_sheets(scene):
    """Two grids, one above the other and not connected (an upper and a lower lip)."""
    n = 10
    u = np.linspace(-0.5, 0.5, n)
    x, z = np.meshgrid(u, u * 0.4, indexing="xy")
    upper = np.stack([x.ravel(), np.zeros(n * n), z.ravel() + 0.22], axis=1)
    lower = np.stack([x.ravel(), np.zeros(n * n), z.ravel() - 0.22], axis=1)
    faces = []
    for base in (0, n * n):
        faces += [
            (base + r * n + c, base + r * n + c + 1, base + (r + 1) * n + c + 1, base + (r + 1) * n + c)
            for r in range(n - 1)
            for c in range(n - 1)
        ]
    me = bpy.data.meshes.new("Lips")
    me.from_pydata([tuple(p) for p in np.vstack([upper, lower])], [], faces)
    ob = bpy.data.objects.new("Lips", me)
    scene.collection.objects.link(ob)
    bpy.context.view_layer.objects.active = ob
    return ob, n * n


def _import(ob, tmp_path, names, pos, rate=30.0):
    csv = write_wide_csv(tmp_path / "take.csv", names, pos, rate=rate)
    # stabilize=False: these synthetic markers have no rigid head set
    assert bpy.ops.facelbs.import_track(filepath=str(csv), align="NONE", stabilize=False, reduce_keys=False) == {
        "FINISHED"
    }


@pytest.mark.parametrize("method", ["EUCLIDEAN", "GEODESIC"])
def test_smooth_groups_properties_and_exact_bake(scene, tmp_path, method):
    ob = make_face(scene, n=16)
    rest = mesh_coords(ob)
    names, pos = synthetic_track(rest, n_markers=6, n_frames=10, amplitude=0.04, seed=4)
    _import(ob, tmp_path, names, pos)
    assert bpy.ops.facelbs.build_clusters(method=method, falloff="SMOOTH") == {"FINISHED"}
    groups = [f"FP.{m}" for m in names]
    assert all(g in ob.vertex_groups for g in groups)
    assert not any(f"FP.{m}.X" in ob.vertex_groups for m in names)
    W = vgroups.read_groups(ob, groups).astype(np.float64)  # (n, m)
    assert W.min() >= 0 and W.max() <= 1
    assert W.sum(axis=1).max() <= 1 + 1e-5
    # exactly 1 at its own feature point (the snapped vertex), 0 at the others'
    fp_vertices = pipeline.snap_feature_points(ob).info["vertices"]
    for j, v in enumerate(fp_vertices):
        assert W[v, j] == pytest.approx(1.0, abs=1e-6)
        assert np.delete(W[v], j).max() <= 1e-6
    # continuity: no edge jumps like the paper's hard clusters
    me = ob.data
    e = np.empty(2 * len(me.edges), np.int32)
    me.edges.foreach_get("vertices", e)
    e = e.reshape(-1, 2)
    assert ob.facelbs.built_falloff == "SMOOTH" and ob.facelbs.built_method == method
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    dF = lbs.marker_offsets(pos, 0)
    for k in (3, 7, 9):
        ref = rest + lbs.offsets(W[:, :, None], dF[k])
        np.testing.assert_allclose(evaluated_coords(ob, scene.frame_start + k), ref, atol=1e-5)

    # seams: the offset field's edge jumps (99th percentile) are far below the paper clusters'
    def seam(frame):
        d = evaluated_coords(ob, frame) - rest
        return np.percentile(np.linalg.norm(d[e[:, 0]] - d[e[:, 1]], axis=1), 99)

    smooth_seam = seam(scene.frame_start + 7)
    assert bpy.ops.facelbs.build_clusters(method=method, falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    assert seam(scene.frame_start + 7) > 1.5 * smooth_seam


def test_geodesic_keeps_unconnected_parts_out(scene, tmp_path):
    ob, n_upper = _two_sheets(scene)
    rest = mesh_coords(ob)
    # One marker on each lip, right at the gap: Euclidean-wise each is near the other lip.
    up_i = int(np.argmin(np.linalg.norm(rest[:n_upper] - [0, 0, 0.02], axis=1)))
    lo_i = n_upper + int(np.argmin(np.linalg.norm(rest[n_upper:] - [0.3, 0, -0.02], axis=1)))
    neutral = rest[[up_i, lo_i]]
    pos = np.repeat(neutral[None], 6, axis=0)
    pos[:, 1, 2] -= np.linspace(0, 0.1, 6)  # the lower lip drops, the upper lip stays
    _import(ob, tmp_path, ["UpperLip", "LowerLip"], pos)
    for falloff in ("SMOOTH", "LINEAR", "PAPER_AXIS"):
        assert bpy.ops.facelbs.build_clusters(method="GEODESIC", falloff=falloff) == {"FINISHED"}
        bpy.ops.facelbs.bake()
        moved = evaluated_coords(ob, scene.frame_start + 5) - rest
        assert np.abs(moved[:n_upper]).max() < 1e-7, falloff  # the upper lip never moves
        assert np.abs(moved[lo_i, 2] + 0.1) < 1e-5, falloff  # the lower lip's marker vertex follows
    # The paper's Euclidean clusters, for contrast, let the lower lip drag upper-lip vertices.
    bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="LINEAR")
    bpy.ops.facelbs.bake()
    moved = evaluated_coords(ob, scene.frame_start + 5) - rest
    assert np.abs(moved[:n_upper]).max() > 1e-3


def test_surface_methods_on_a_point_cloud_say_why(scene, tmp_path):
    ob = make_face(scene, n=8, faces=False, verts=np.random.default_rng(1).normal(size=(60, 3)))
    rest = mesh_coords(ob)
    names, pos = synthetic_track(rest, n_markers=4, n_frames=5, seed=2)
    _import(ob, tmp_path, names, pos)
    for method, falloff in (("GEODESIC", "PAPER_AXIS"), ("EUCLIDEAN", "SMOOTH")):
        with pytest.raises(RuntimeError, match="(?i)edge|connect|surface"):
            bpy.ops.facelbs.build_clusters(method=method, falloff=falloff)
    assert not any(g.name.startswith("FP.") for g in ob.vertex_groups)  # nothing half-built
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="LINEAR") == {"FINISHED"}


def _lap_p99(w, e):
    """p99 over vertices of |w - mean of the neighbours'| (per column, then the largest)."""
    n = len(w)
    total, count = np.zeros_like(w), np.zeros(n)
    for a, b in ((0, 1), (1, 0)):
        np.add.at(total, e[:, a], w[e[:, b]])
        np.add.at(count, e[:, a], 1.0)
    lap = np.abs(w - total / np.maximum(count, 1)[:, None])
    return float(np.percentile(lap, 99, axis=0).max())


def _edges(ob):
    me = ob.data
    e = np.empty(2 * len(me.edges), np.int32)
    me.edges.foreach_get("vertices", e)
    return e.reshape(-1, 2)


def _painted_face(scene, tmp_path):
    """A 30x30 grid face, 6 markers, SMOOTH clusters built and baked, one group painted over with noise."""
    ob = make_face(scene, n=30)
    rest = mesh_coords(ob)
    names, pos = synthetic_track(rest, n_markers=6, n_frames=8, amplitude=0.04, seed=7)
    _import(ob, tmp_path, names, pos)
    assert bpy.ops.facelbs.build_clusters() == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    g = f"FP.{names[2]}"
    w = vgroups.read_groups(ob, [g])[:, 0].astype(np.float64)
    strokes = np.where(w > 0, np.clip(w + np.random.default_rng(1).uniform(-0.25, 0.25, len(w)), 0, 1), 0)
    fp = pipeline.snap_feature_points(ob).info["vertices"]
    strokes[fp] = w[fp]  # the painter left the feature points as they were
    vgroups.write_groups(ob, {g: strokes})
    return ob, rest, names, pos, g, strokes


def test_build_clusters_keeps_the_groups_you_painted(scene, tmp_path):
    ob, _rest, names, _pos, g, strokes = _painted_face(scene, tmp_path)
    other = f"FP.{names[0]}"
    before = vgroups.read_groups(ob, [other])[:, 0]
    res = pipeline.build_clusters(ob)
    assert f"kept 1 groups you painted ({g})" in res.message
    np.testing.assert_array_equal(vgroups.read_groups(ob, [g])[:, 0], strokes.astype(np.float32))
    np.testing.assert_array_equal(vgroups.read_groups(ob, [other])[:, 0], before)  # rebuilt as it was
    # Still painted on the next build; Replace Painted rebuilds it.
    assert "kept 1 groups" in pipeline.build_clusters(ob).message
    assert bpy.ops.facelbs.build_clusters(replace_painted=True) == {"FINISHED"}
    rebuilt = vgroups.read_groups(ob, [g])[:, 0]
    assert not np.array_equal(rebuilt, strokes.astype(np.float32))
    assert "kept" not in pipeline.build_clusters(ob).message


@pytest.mark.parametrize("which", ["ACTIVE", "ALL"])
def test_smooth_weights_smooths_your_strokes_within_the_rules(scene, tmp_path, which):
    ob, rest, names, pos, g, strokes = _painted_face(scene, tmp_path)
    groups = [f"FP.{m}" for m in names]
    e = _edges(ob)
    before = vgroups.read_groups(ob, groups).astype(np.float64)
    ob.vertex_groups.active_index = ob.vertex_groups[g].index
    if which == "ACTIVE":  # where a painter is when they smooth their strokes
        assert bpy.ops.object.mode_set(mode="WEIGHT_PAINT") == {"FINISHED"}
    assert bpy.ops.facelbs.smooth_weights(which=which) == {"FINISHED"}
    assert ob.vertex_groups.active.name == g and ob.mode == ("WEIGHT_PAINT" if which == "ACTIVE" else "OBJECT")
    after = vgroups.read_groups(ob, groups).astype(np.float64)
    j = groups.index(g)
    assert _lap_p99(after[:, [j]], e) < 0.5 * _lap_p99(before[:, [j]], e)
    fp = pipeline.snap_feature_points(ob).info["vertices"]
    np.testing.assert_allclose(after[fp], np.eye(len(names)), atol=1e-6)  # the feature points held
    assert after.min() >= 0 and after.max() <= 1 and after.sum(axis=1).max() <= 1 + 1e-5
    if which == "ACTIVE":  # the other groups as they were
        np.testing.assert_array_equal(np.delete(after, j, axis=1), np.delete(before, j, axis=1))
    # The take re-baked on the smoothed weights: exactly sum_j w_j dF_j.
    dF = lbs.marker_offsets(pos, 0)
    ref = rest + lbs.offsets(after[:, :, None], dF[5])
    np.testing.assert_allclose(evaluated_coords(ob, scene.frame_start + 5), ref, atol=1e-5)
    n = 1 if which == "ACTIVE" else len(names)  # smoothed groups are yours: the next build keeps them
    assert f"kept {n} groups you painted" in pipeline.build_clusters(ob).message


def test_smooth_weights_says_what_is_wrong(scene, tmp_path):
    ob, *_ = _painted_face(scene, tmp_path)
    ob.vertex_groups.new(name="Mine")
    ob.vertex_groups.active_index = ob.vertex_groups["Mine"].index
    with pytest.raises(RuntimeError, match="not a marker's FP group"):
        bpy.ops.facelbs.smooth_weights(which="ACTIVE")
    from addon.core.errors import FaceLBSError

    with pytest.raises(FaceLBSError, match="'Mine' is not a group of a marker"):
        pipeline.smooth_weights(ob, groups=["Mine"])
    with pytest.raises(FaceLBSError, match="above 0 rings"):
        pipeline.smooth_weights(ob, rings=0)
