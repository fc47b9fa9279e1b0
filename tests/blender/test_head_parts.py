"""Build Clusters names the parts of a production head in its report: ICT-FaceKit's head (its skin, the
lashes and eye shells on it, teeth, gums and tongue, eyes rigid), with and without its material names;
a one-island face reports none."""

from __future__ import annotations

import pytest

bpy = pytest.importorskip("bpy")

from blhelpers import activate  # noqa: E402

from addon.blender import pipeline  # noqa: E402
from addon.core.deform.parts import ON_SKIN, RIGID, SKIN  # noqa: E402

TAKE = "face_mocap/AnimFace_CheeksMoCap_41markers_60Hz.csv"


def face_with_take(shared_data, mesh):
    assert bpy.ops.wm.obj_import(filepath=str(shared_data / "meshes" / mesh)) == {"FINISHED"}
    ob = activate(bpy.context.selected_objects[0])
    pipeline.import_track(ob, shared_data / TAKE, align="AUTO", units="CM", up_axis="Y")
    return ob


def test_the_ict_heads_parts_are_in_the_report(scene, shared_data):
    ob = face_with_take(shared_data, "ictfacekit_generic_neutral_mesh.obj")
    res = pipeline.build_clusters(ob)
    assert "; parts: skin 14,062 v; on skin: M_LacrimalFluid x2, M_EyeOcclusion x2, M_EyeLashes x12" in res.message
    assert "rigid: M_GumsTongue, M_IrisLeft, M_IrisRight, M_ScleraLeft, M_ScleraRight, M_Teeth x32" in res.message
    kinds = [p.kind for p in res.info["parts"]]
    assert (kinds.count(SKIN), kinds.count(ON_SKIN), kinds.count(RIGID)) == (1, 18, 37)
    # The materials renamed to nothing telling: the same parts.
    for i, mat in enumerate(bpy.data.materials):
        mat.name = f"Material{i}"
    again = pipeline.build_clusters(ob)
    assert [p.kind for p in again.info["parts"]] == kinds
    assert "on skin: Material" in again.message


def test_a_one_island_face_has_no_parts_line(scene, shared_data):
    ob = face_with_take(shared_data, "mediapipe_canonical_face_model.obj")
    res = pipeline.build_clusters(ob)
    assert "parts:" not in res.message and len(res.info["parts"]) == 1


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
    for f in (100, 300, 401, 479):  # a blink (the lids move 1.0 units, 2 % of the face), expressions
        ev = evaluated_coords(ob, frames[f])
        rel = np.abs(MeshIndex(ev, skin_tris).closest_points(ev[vi])[2] - d0) / ref
        assert np.median(rel) <= 0.01 and np.percentile(rel, 95) <= 0.1, f  # measured: 0.04 % / 0.5-6 %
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
