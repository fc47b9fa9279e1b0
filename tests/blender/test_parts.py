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
