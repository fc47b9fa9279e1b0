"""Build Clusters names the parts of a production head in its report: ICT-FaceKit's head (its skin, the
lashes and eye shells on it, teeth, gums and tongue, eyes rigid), with and without its material names;
a one-island face reports none."""

from __future__ import annotations

import pytest

bpy = pytest.importorskip("bpy")

import numpy as np  # noqa: E402
from blhelpers import activate, evaluated_coords  # noqa: E402

from addon.blender import pipeline, vgroups  # noqa: E402
from addon.blender.jaw import JAW_GROUP  # noqa: E402
from addon.core.deform.jaw import rigid_misfit  # noqa: E402
from addon.core.deform.parts import JAW, ON_SKIN, RIGID, SKIN  # noqa: E402

TAKE = "face_mocap/AnimFace_CheeksMoCap_41markers_60Hz.csv"
ICT = "ictfacekit_generic_neutral_mesh.obj"


def face_with_take(shared_data, mesh, take=TAKE):
    assert bpy.ops.wm.obj_import(filepath=str(shared_data / "meshes" / mesh)) == {"FINISHED"}
    ob = activate(bpy.context.selected_objects[0])
    pipeline.import_track(ob, shared_data / take, align="AUTO", units="CM", up_axis="Y")
    return ob


def sampled_coords(ob, n=40):
    """(n, N, 3) the evaluated mesh at n frames spread over the take."""
    frames = pipeline.bake_frames(ob)
    return np.stack([evaluated_coords(ob, frames[i]) for i in np.linspace(0, len(frames) - 1, n).astype(int)])


def test_the_ict_heads_parts_are_in_the_report(scene, shared_data):
    ob = face_with_take(shared_data, "ictfacekit_generic_neutral_mesh.obj")
    res = pipeline.build_clusters(ob)
    assert "; parts: skin 14,062 v; on skin: M_LacrimalFluid x2, M_EyeOcclusion x2, M_EyeLashes x12" in res.message
    assert "rigid: M_IrisLeft, M_IrisRight, M_ScleraLeft, M_ScleraRight, M_Teeth x16; " in res.message
    assert "rigid on the jaw: M_GumsTongue, M_Teeth x16;" in res.message
    kinds = [p.kind for p in res.info["parts"]]
    assert (kinds.count(SKIN), kinds.count(ON_SKIN), kinds.count(RIGID), kinds.count(JAW)) == (1, 18, 20, 17)
    # The materials renamed to nothing telling: the same parts.
    for i, mat in enumerate(bpy.data.materials):
        mat.name = f"Material{i}"
    again = pipeline.build_clusters(ob)
    assert [p.kind for p in again.info["parts"]] == kinds
    assert "on skin: Material" in again.message


def test_a_one_island_face_has_no_parts_line(scene, shared_data):
    """A one-island head: no parts line, no jaw, every vertex clustered as before the parts existed."""
    from addon.blender.faceobjects import feature_points, local_positions, mesh_connectivity
    from addon.core.deform import weights

    ob = face_with_take(shared_data, "mediapipe_canonical_face_model.obj")
    fps = feature_points(ob)
    pos = local_positions(ob, [fps[m] for m in pipeline.marker_names(ob)])
    res = pipeline.build_clusters(ob)
    assert "parts:" not in res.message and len(res.info["parts"]) == 1 and "jaw" not in res.message
    assert JAW_GROUP not in ob.vertex_groups and ob.facelbs.jaw_markers == ""
    edges, tris = mesh_connectivity(ob)
    want = weights.build_clusters(pipeline.rest_positions(ob), pos, falloff="SMOOTH", method="GEODESIC",
                                  edges=edges, tris=tris)  # fmt: skip
    got = vgroups.read_groups(ob, [f"FP.{m}" for m in res.info["markers"]])
    assert np.abs(got - want.full).max() < 1e-6
    assert not [n for n in pipeline.bake(ob).info["keys"] if "Jaw" in n]


@pytest.mark.parametrize("take", ["Cheeks", "Eyebrows"])
def test_the_jaw_carries_the_lower_teeth(scene, shared_data, take):
    """Default options on ICT-FaceKit's head with a real AnimFace take: no rigid part bends (misfit from its
    best rigid fit <= 0.5 % of its size at every frame sampled), the lower teeth, gums and tongue ride
    on the jaw (fitted to the chin markers) and follow the chin, the upper teeth and the eyes stay."""
    ob = face_with_take(shared_data, ICT, f"face_mocap/AnimFace_{take}MoCap_41markers_60Hz.csv")
    res = pipeline.build_clusters(ob)
    assert ob.facelbs.jaw_markers == "Chin, Chin_R1, Chin_R2, Chin_L1, Chin_L2"
    assert "the jaw's 17 parts follow Chin, Chin_R1, Chin_R2, Chin_L1, Chin_L2" in res.message
    baked = pipeline.bake(ob)
    assert len([n for n in baked.info["keys"] if n.startswith("FaceLBS.Jaw ")]) == 12
    assert "12 of them move the parts on the jaw rigidly and the skin by its share" in baked.message
    parts, rest = res.info["parts"], pipeline.rest_positions(ob)
    ev = sampled_coords(ob)
    rigid = [p for p in parts if p.kind in (RIGID, JAW)]
    assert len(rigid) == 37
    worst = max(float(rigid_misfit(rest[p.vertices], ev[:, p.vertices]).max()) for p in rigid)
    assert worst <= 0.005  # measured: 0.0015 % (float32 keys)
    chin_v = res.info["clusters"].centroid_index[res.info["markers"].index("Chin")]
    chin = np.linalg.norm(ev[:, chin_v] - rest[chin_v], axis=1)
    k = int(np.argmax(chin))  # the widest opening sampled
    assert chin[k] > {"Cheeks": 2.0, "Eyebrows": 0.3}[take]  # cm (the face is 48 across): 2.3 and 0.4

    def moved(kind, word):
        vi = np.concatenate([p.vertices for p in parts if p.kind == kind and word in p.name])
        return float(np.linalg.norm(ev[k, vi] - rest[vi], axis=1).mean()) / chin[k]

    # Cheeks opens the jaw (the chin 2.4 cm down): 0.55. Eyebrows hardly does (0.4 cm, its soft tissue): 0.36.
    assert moved(JAW, "Teeth") >= {"Cheeks": 0.5, "Eyebrows": 0.3}[take]
    assert moved(RIGID, "Teeth") < 0.1 and moved(RIGID, "Iris") < 0.1 and moved(RIGID, "Sclera") < 0.1
    assert 0.3 <= moved(JAW, "Gums") <= 1.0  # not swung through the cheeks
    # The materials renamed to nothing telling: the same jaw.
    jaw_v = np.flatnonzero(vgroups.read_groups(ob, [JAW_GROUP])[:, 0] > 0)
    for i, mat in enumerate(bpy.data.materials):
        mat.name = f"Material{i}"
    pipeline.build_clusters(ob)
    assert np.array_equal(np.flatnonzero(vgroups.read_groups(ob, [JAW_GROUP])[:, 0] > 0), jaw_v)


def test_the_skin_moves_as_the_skin_alone(scene, shared_data):
    """The parts change nothing on the skin but its share of the jaw: ICT's head with every other island
    deleted (a one-island head of the same skin, same take and alignment) gets the same groups, and bakes
    the same skin motion once the head's FaceLBS.Jaw group holds the parts alone."""
    import bmesh

    ob = face_with_take(shared_data, ICT)
    res = pipeline.build_clusters(ob)
    pipeline.bake(ob)
    skin = res.info["parts"][0].vertices
    assert res.info["parts"][0].kind == SKIN and np.array_equal(skin, np.arange(len(skin)))
    groups = [f"FP.{m}" for m in res.info["markers"]]
    w_parts = vgroups.read_groups(ob, groups)[skin]
    share = vgroups.read_groups(ob, [JAW_GROUP])[:, 0]
    assert 0.5 < share[skin].max() <= 1.0 and (share[skin] > 0).mean() > 0.1  # the jaw moves the skin too
    with_share = sampled_coords(ob, 12)[:, skin]
    vgroups.write_groups(ob, {JAW_GROUP: np.where(np.arange(len(share)) < len(skin), 0.0, share)})
    pipeline.bake(ob)
    with_parts = sampled_coords(ob, 12)[:, skin]
    assert np.abs(with_share - with_parts).max() > 0.1  # cm: what the share adds to an opening jaw
    bm = bmesh.new()
    bm.from_mesh(ob.data)
    bm.verts.ensure_lookup_table()
    bmesh.ops.delete(bm, geom=[bm.verts[i] for i in range(len(skin), len(bm.verts))], context="VERTS")
    bm.to_mesh(ob.data)
    bm.free()
    alone = pipeline.build_clusters(ob)
    assert len(alone.info["parts"]) == 1 and JAW_GROUP not in ob.vertex_groups
    assert np.abs(vgroups.read_groups(ob, groups) - w_parts).max() < 1e-6
    pipeline.bake(ob)
    assert np.abs(sampled_coords(ob, 12) - with_parts).max() < 1e-5 * 48


def test_lashes_stay_on_the_lids(scene, shared_data):
    """With the default (seam-free) weights the lashes take the lid's weights where they sit: they follow
    it and keep their distance from it (without the binding they stay behind: 7-35 % median change)."""
    import numpy as np
    from blhelpers import evaluated_coords

    from addon.blender.faceobjects import mesh_triangles
    from addon.core.deform.meshgeom import MeshIndex

    ob = face_with_take(shared_data, "ictfacekit_generic_neutral_mesh.obj")
    res = pipeline.build_clusters(ob)
    assert "the parts on the skin bound to it" in res.message
    pipeline.bake(ob)
    parts, rest, tris = res.info["parts"], pipeline.rest_positions(ob), mesh_triangles(ob)
    skin = np.zeros(len(rest), bool)
    skin[parts[0].vertices] = True
    skin_tris = tris[skin[tris].all(axis=1)]
    lashes = [p.vertices for p in parts if p.kind == ON_SKIN and "Lash" in p.name]
    assert len(lashes) == 12
    vi = np.concatenate(lashes)
    d0 = MeshIndex(rest, skin_tris).closest_points(rest[vi])[2]
    # Each lash's own rest distance (its 90th percentile) is the yardstick: its root touches the lid.
    ref = np.concatenate([np.full(len(v), np.percentile(d0[o : o + len(v)], 90))
                          for o, v in zip(np.cumsum([0] + [len(v) for v in lashes[:-1]]), lashes)])  # fmt: skip
    frames = pipeline.bake_frames(ob)
    moved = 0.0
    for f in (100, 300, 401, 479):  # a blink (the lids move 2 % of the face), expressions
        ev = evaluated_coords(ob, frames[f])
        rel = np.abs(MeshIndex(ev, skin_tris).closest_points(ev[vi])[2] - d0) / ref
        # At the blink (frame 100) the lid's margin folds (its triangles turn 16 degrees median, up to 76): 16 %
        # at the 95th percentile, 51 % at the worst vertex, and as much with each lash vertex turned exactly
        # with its triangle. The other frames: 0.2-0.4 %.
        assert np.median(rel) <= 0.01 and np.percentile(rel, 95) <= (0.2 if f == 100 else 0.01), f
        moved = max(moved, float(np.abs(ev[vi] - rest[vi]).max()))
    assert moved >= 0.3  # the lashes do move with the lids


def test_a_part_the_user_sets_keeps_its_kind(scene, shared_data):
    """The panel's parts list: the lashes set to Rigid stay rigid through a new Build Clusters (their
    weights then 0: they no longer follow the lids); a part left as found follows the geometry."""
    import numpy as np
    from blhelpers import draw_panel

    from addon.blender import vgroups

    ob = face_with_take(shared_data, "ictfacekit_generic_neutral_mesh.obj")
    res = pipeline.build_clusters(ob)
    s = ob.facelbs
    assert len(s.parts) == 56 and [p.kind for p in s.parts][:1] == ["SKIN"]
    lashes = [p for p in s.parts if p.name == "M_EyeLashes"]
    assert len(lashes) == 12 and all(p.kind == p.found == "ON_SKIN" for p in lashes)
    assert "56 parts: change a kind, then Build Clusters again" in draw_panel()
    groups = [f"FP.{m}" for m in res.info["markers"]]
    lash_v = np.concatenate([p.vertices for p in res.info["parts"] if p.name == "M_EyeLashes"])
    assert vgroups.read_groups(ob, groups)[lash_v].max() > 0.5  # bound: the lids' weights
    for p in lashes:
        p.kind = "RIGID"
    again = pipeline.build_clusters(ob)
    assert vgroups.read_groups(ob, groups)[lash_v].max() == 0.0
    assert all(p.kind == "RIGID" and p.found == "ON_SKIN" for p in ob.facelbs.parts if p.name == "M_EyeLashes")
    assert "rigid: M_EyeLashes x12" in again.message or "M_EyeLashes x12" in again.message.split("rigid: ")[1]


def test_the_jaw_follows_an_edited_chin_and_clear_takes_it(scene, shared_data):
    """An animator's edit of a chin marker's curve re-bakes the jaw's keys with it (the incremental bake
    gives what the whole bake gives); Clear takes the jaw's group and keys with the rest."""
    from addon.blender import anim

    ob = face_with_take(shared_data, ICT)
    pipeline.build_clusters(ob)
    pipeline.bake(ob)
    e = pipeline.marker_empties(ob)["Chin"]
    frames, values = anim.read_fcurve(e, "location", 2)
    anim.write_fcurve(e, "location", 2, frames, values + 0.5 * (values - values[0]))  # a wider opening
    part = pipeline.bake(ob, markers=["Chin"])
    assert part.info["partial"] is True
    assert {"FaceLBS.Chin.Z", "FaceLBS.Jaw move.Y"} <= set(part.info["keys"])
    got = sampled_coords(ob, 6)
    whole = pipeline.bake(ob)
    assert whole.info["partial"] is False
    assert np.abs(sampled_coords(ob, 6) - got).max() < 1e-5
    # The jaw's markers as the animator sets them (the Clusters step's Jaw field): the centre of the chin alone
    # cannot turn it, so it only moves.
    ob.facelbs.jaw_markers = "Chin"
    one = pipeline.bake(ob)
    assert "fitted to Chin;" in one.message
    assert sorted(n for n in one.info["keys"] if "Jaw" in n) == ["FaceLBS.Jaw move.X", "FaceLBS.Jaw move.Y",
                                                                 "FaceLBS.Jaw move.Z"]  # fmt: skip
    # A jaw marker's empty deleted: the jaw follows the others (no NaN in the keys).
    ob.facelbs.jaw_markers = "Chin, Chin_R1, Chin_L1"
    bpy.data.objects.remove(pipeline.marker_empties(ob)["Chin"])
    gone = pipeline.bake(ob)
    assert any("'Chin' has no marker empty" in w for w in gone.warnings)
    assert len([n for n in gone.info["keys"] if "Jaw" in n]) == 3  # two markers: a move, no turn
    assert np.isfinite(sampled_coords(ob, 3)).all()
    res = pipeline.clear(ob)
    assert JAW_GROUP not in ob.vertex_groups
    assert (
        not [k for k in ob.data.shape_keys.key_blocks if k.name.startswith("FaceLBS.")] if ob.data.shape_keys else True
    )
    assert "shape keys" in res.message


def test_a_users_vertex_group_names_a_part(scene, shared_data):
    """With no telling material names, a vertex group of the user's that says what a part is names it in the
    report; the kinds are the geometry's all the same."""
    ob = face_with_take(shared_data, ICT)
    first = pipeline.build_clusters(ob)
    lashes = np.concatenate([p.vertices for p in first.info["parts"] if p.name == "M_EyeLashes"])
    for i, mat in enumerate(bpy.data.materials):
        mat.name = f"Material{i}"
    g = ob.vertex_groups.new(name="Eyelashes")
    g.add([int(v) for v in lashes], 1.0, "REPLACE")
    res = pipeline.build_clusters(ob)
    assert "Eyelashes x12" in res.message.split("on skin: ")[1].split(";")[0]
    assert [p.kind for p in res.info["parts"]] == [p.kind for p in first.info["parts"]]
    assert "Eyelashes" in ob.vertex_groups  # the user's group stays


@pytest.mark.parametrize("method, falloff", [("GEODESIC", "LINEAR"), ("EUCLIDEAN", "PAPER_AXIS")])
def test_hard_clusters_bind_the_lashes_too(scene, shared_data, method, falloff):
    """With one cluster a vertex the lashes take the cluster and weights of the lid vertex nearest their
    closest point: they move with the lids (GEODESIC left them still before; EUCLIDEAN gave them clusters
    of their own)."""
    from addon.blender.faceobjects import mesh_triangles
    from addon.core.deform.meshgeom import MeshIndex

    ob = face_with_take(shared_data, ICT)
    res = pipeline.build_clusters(ob, method=method, falloff=falloff)
    assert "the parts on the skin bound to it" in res.message
    parts, rest = res.info["parts"], pipeline.rest_positions(ob)
    lash_v = np.concatenate([p.vertices for p in parts if p.name == "M_EyeLashes"])
    assert np.all(res.info["clusters"].labels[lash_v] >= 0)
    pipeline.bake(ob)
    tris = mesh_triangles(ob)
    skin = np.zeros(len(rest), bool)
    skin[parts[0].vertices] = True
    skin_tris = tris[skin[tris].all(axis=1)]
    d0 = MeshIndex(rest, skin_tris).closest_points(rest[lash_v])[2]
    ev = evaluated_coords(ob, pipeline.bake_frames(ob)[300])
    assert np.abs(ev[lash_v] - rest[lash_v]).max() >= 0.1
    rel = np.abs(MeshIndex(ev, skin_tris).closest_points(ev[lash_v])[2] - d0) / np.percentile(d0, 90)
    assert np.median(rel) <= 0.01 and np.percentile(rel, 95) <= 0.05  # measured: 0.01 % / 1.8-1.9 %
