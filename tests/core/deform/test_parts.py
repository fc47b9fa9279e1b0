"""The parts of ICT-FaceKit's production head (../shared/data: 56 islands): the face skin, lashes and the
eye's tear and occlusion shells on it, teeth, gums and tongue, irises and scleras rigid; the same with
the material names gone; a one-island head is all skin."""

from __future__ import annotations

import numpy as np
import pytest

from addon.core.capture import sample
from addon.core.deform.parts import ON_SKIN, RIGID, SKIN, classify_parts, islands, open_vertices, parts_report


def read_obj(path):
    """(verts, edges, tris, a material name per vertex) of an OBJ, quads split."""
    verts, faces, mats, cur = [], [], [], ""
    with open(path) as f:
        for ln in f:
            if ln.startswith("v "):
                verts.append(ln.split()[1:4])
            elif ln.startswith("usemtl"):
                cur = ln.split()[1]
            elif ln.startswith("f "):
                faces.append([int(t.split("/")[0]) - 1 for t in ln.split()[1:]])
                mats.append(cur)
    verts = np.array(verts, dtype=np.float64)
    edges = np.array([(f[i], f[(i + 1) % len(f)]) for f in faces for i in range(len(f))])
    tris = np.array([(f[0], f[i], f[i + 1]) for f in faces for i in range(1, len(f) - 1)])
    names = np.empty(len(verts), dtype=object)
    names[:] = ""
    for f, m in zip(faces, mats):
        names[f] = m
    return verts, edges, tris, names


@pytest.fixture
def ict(shared_data):
    path = shared_data / "meshes" / "ictfacekit_generic_neutral_mesh.obj"
    verts, edges, tris, names = read_obj(path)
    at = sample.place_markers(verts[:9409], front_axis="Z", up_axis="Y")
    fv = np.array([np.argmin(np.linalg.norm(verts - p, axis=1)) for p in at])
    return verts, edges, tris, names, fv


def kinds(parts) -> dict:
    out = {}
    for p in parts:
        out.setdefault(p.kind, []).append(p.name)
    return {k: sorted(v) for k, v in out.items()}


def test_the_ict_heads_parts(ict):
    verts, edges, tris, names, fv = ict
    parts = classify_parts(verts, edges, tris, fv, names=names)
    got = kinds(parts)
    assert got[SKIN] == ["M_Face"] and len(parts[0].vertices) == 14_062
    assert got[ON_SKIN] == sorted(["M_EyeLashes"] * 12 + ["M_LacrimalFluid"] * 2 + ["M_EyeOcclusion"] * 2
                                  + ["M_EyeBlend"] * 2)  # fmt: skip
    assert got[RIGID] == sorted(["M_Teeth"] * 32 + ["M_GumsTongue", "M_IrisLeft", "M_IrisRight", "M_ScleraLeft",
                                                    "M_ScleraRight"])  # fmt: skip
    assert sum(len(p.vertices) for p in parts) == len(verts)
    assert parts_report(parts) == (
        "skin 14,062 v; on skin: M_LacrimalFluid x2, M_EyeOcclusion x2, M_EyeLashes x12, M_EyeBlend x2; "
        "rigid: M_GumsTongue, M_IrisLeft, M_IrisRight, M_ScleraLeft, M_ScleraRight, M_Teeth x32"
    )
    # A feature point that lands on a lash does not make the lash skin.
    assert kinds(classify_parts(verts, edges, tris, np.append(fv, parts[-1].vertices[0]), names=names)) == got


def test_the_same_without_telling_names(ict):
    verts, edges, tris, names, fv = ict
    named = classify_parts(verts, edges, tris, fv, names=names)
    blank = classify_parts(verts, edges, tris, fv)
    key = {tuple(p.vertices[:3]): p.kind for p in named}
    assert {tuple(p.vertices[:3]): p.kind for p in blank} == key
    assert parts_report(blank) == "skin 14,062 v; on skin: unnamed x18; rigid: unnamed x37"


def test_a_one_island_head_is_all_skin():
    # A closed grid (a cube's surface) with feature points on it.
    t = np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6], [0, 4, 5], [0, 5, 1], [1, 5, 6], [1, 6, 2],
                  [2, 6, 7], [2, 7, 3], [3, 7, 4], [3, 4, 0]])  # fmt: skip
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    parts = classify_parts(v, t[:, :2], t, [0, 6])
    assert [(p.kind, len(p.vertices)) for p in parts] == [(SKIN, 8)]
    assert not open_vertices(8, t).any() and len(set(islands(8, t[:, :2]))) == 1


def test_a_part_on_the_skin_takes_the_skins_weights_where_it_sits():
    from addon.core.deform.parts import Part, bind_to_skin

    # A skin triangle in z = 0 and, above it, a lash vertex over the point (0.25, 0.25): its closest skin point.
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.25, 0.25, 0.1]], float)
    t = np.array([[0, 1, 2]])
    w = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
    parts = [Part("skin", SKIN, np.array([0, 1, 2]), 1.0, ""), Part("lash", ON_SKIN, np.array([3]), 1.0, "")]
    out = bind_to_skin(w, v, t, parts)
    np.testing.assert_allclose(out[3], [0.5, 0.25], atol=1e-12)  # barycentric (0.5, 0.25, 0.25)
    np.testing.assert_array_equal(out[:3], w[:3])
    assert bind_to_skin(w, v, t, parts[:1]) is w  # nothing on the skin: unchanged
