"""The skin's share of the jaw on ICT-FaceKit's head with a real AnimFace take and the defaults: the bake is
what Blender's own Hook modifiers make of the same groups, the markers land exactly on their feature points,
and an animator's paint on FaceLBS.Jaw is the share the next bake uses."""

from __future__ import annotations

import pytest

bpy = pytest.importorskip("bpy")

import numpy as np  # noqa: E402
from blhelpers import evaluated_coords  # noqa: E402
from mathutils import Matrix  # noqa: E402
from test_head_parts import ICT, face_with_take  # noqa: E402

from addon.blender import pipeline, vgroups  # noqa: E402
from addon.blender.jaw import JAW_GROUP  # noqa: E402
from addon.core.deform import jaw as corejaw  # noqa: E402


def hooked_copy(ob, names):
    """A key-less point copy of the face at the origin with its groups, a Hook on FaceLBS.Jaw first (the jaw's
    rigid motion), then one a marker on FP.<marker> (a move): (object, jaw empty, marker empties)."""
    rest = pipeline.rest_positions(ob)
    me = bpy.data.meshes.new("Hooked")
    me.from_pydata([tuple(p) for p in rest], [], [])
    copy = bpy.data.objects.new("Hooked", me)
    bpy.context.scene.collection.objects.link(copy)
    groups = [JAW_GROUP] + [f"FP.{m}" for m in names]
    vgroups.write_groups(copy, dict(zip(groups, vgroups.read_groups(ob, groups).T)))
    empties = []
    for g in groups:
        e = bpy.data.objects.new(f"hook {g}", None)
        bpy.context.scene.collection.objects.link(e)
        mod = copy.modifiers.new(g, "HOOK")
        mod.object, mod.vertex_group, mod.falloff_type, mod.strength = e, g, "NONE", 1.0
        mod.matrix_inverse = Matrix.Identity(4)
        empties.append(e)
    return copy, empties[0], empties[1:]


@pytest.fixture
def baked_head(scene, shared_data):
    ob = face_with_take(shared_data, ICT)
    pipeline.build_clusters(ob)
    baked = pipeline.bake(ob, reduce_keys=False)  # every sample keyed: the keys give dF exactly there
    return ob, baked


def test_the_bake_is_hook_modifiers_with_the_same_weights(baked_head):
    ob, baked = baked_head
    names = pipeline.marker_names(ob)
    m = len(names)
    dF = baked.info["dF"]  # (F, M + 4, 3): the markers' motion less their share of the jaw's, the channels
    assert dF.shape[1] == m + 4
    rest = pipeline.rest_positions(ob)
    centre = corejaw.jaw_centre(rest, vgroups.read_groups(ob, [JAW_GROUP])[:, 0])
    copy, jaw_empty, marker_empties = hooked_copy(ob, names)
    frames = pipeline.bake_frames(ob)
    worst = 0.0
    for k in (120, 270, 440, 700):  # the jaw open, expressions
        off = dF[k, m:]
        rot = np.eye(3) + off[:3].T  # the channels: the columns of R - I, then the move of the centre
        t = off[3] + centre - rot @ centre
        jaw_empty.matrix_world = Matrix([[*rot[0], t[0]], [*rot[1], t[1]], [*rot[2], t[2]], [0, 0, 0, 1]])
        for e, d in zip(marker_empties, dF[k, :m]):
            e.matrix_world = Matrix.Translation(tuple(d))
        hooks = evaluated_coords(copy, frames[k])
        worst = max(worst, float(np.abs(evaluated_coords(ob, frames[k]) - hooks).max()))
    assert worst < 1e-4  # cm, on a face 48 across: float32 keys (measured 7e-6)


def test_the_markers_land_on_their_feature_points(baked_head):
    ob, baked = baked_head
    res_markers = pipeline.marker_names(ob)
    fps = pipeline.feature_points(ob)
    from addon.blender.faceobjects import local_positions
    from addon.core.deform.weights import nearest_vertices

    rest = pipeline.rest_positions(ob)
    fpv = nearest_vertices(rest, local_positions(ob, [fps[m] for m in res_markers]))
    share = vgroups.read_groups(ob, [JAW_GROUP])[:, 0]
    assert share[fpv].max() == 1.0 and (share[fpv] > 0).sum() >= 10  # lips, chin, cheeks: on the jaw in part
    pos = pipeline.sample_markers(ob)
    motion = pos - pos[ob.facelbs.neutral_frame]
    frames = pipeline.bake_frames(ob)
    for k in (120, 440):
        ev = evaluated_coords(ob, frames[k])
        assert np.abs(ev[fpv] - rest[fpv] - motion[k]).max() < 1e-4


def test_a_painted_share_is_the_one_the_bake_uses(baked_head):
    ob, _baked = baked_head
    frames = pipeline.bake_frames(ob)
    share = vgroups.read_groups(ob, [JAW_GROUP])[:, 0].astype(np.float64)
    chin_low = pipeline.rest_positions(ob)[:, 1] < -8.3  # under the chin marker (-8.0; the head is Y-up)
    skin = np.arange(len(share)) < 14062
    assert share[chin_low & skin].max() > 0.5
    before = evaluated_coords(ob, frames[120])
    painted = np.where(chin_low & skin, 0.0, share)
    vgroups.write_groups(ob, {JAW_GROUP: painted})
    pipeline.bake(ob, groups=[JAW_GROUP])
    after = evaluated_coords(ob, frames[120])
    moved = np.linalg.norm(after - before, axis=1)
    assert moved[chin_low & skin].max() > 0.1  # the skin under the chin no longer rides on the jaw
    assert "kept 1 groups you painted (FaceLBS.Jaw)" in pipeline.build_clusters(ob).message
    np.testing.assert_array_equal(vgroups.read_groups(ob, [JAW_GROUP])[:, 0], painted.astype(np.float32))
