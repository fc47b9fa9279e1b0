"""A real capture drives a real face end to end: the AnimFace 'Cheeks' take (41 markers, 60 Hz,
centimetres, Y up, no unit header) onto the MediaPipe canonical face imported with Blender's own OBJ
importer, with automatic alignment and head stabilization.

Checked on what a user sees: the feature points land in their named places (brows above the eyes,
chin below the mouth, L markers on the character's left), and the baked face moves with the take.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blhelpers import activate, evaluated_coords  # noqa: E402

from addon.blender import pipeline  # noqa: E402
from addon.core.retarget import align  # noqa: E402

TAKE = "face_mocap/AnimFace_CheeksMoCap_41markers_60Hz.csv"
MESH = "meshes/mediapipe_canonical_face_model.obj"
_TOKEN = re.compile(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+")
_SIDE_GLUED = re.compile(r"^[LR](eye|eyebrow|cheek|end)$", re.IGNORECASE)


def twin_key(name):
    """The name without its side: Leyebrow_M / Reyebrow_M -> 'eyebrow m', Mouth_UpL1 -> 'mouth up 1'."""
    out = []
    for tok in _TOKEN.findall(name):
        if tok in ("L", "R"):
            continue
        out.append(tok[1:].lower() if _SIDE_GLUED.match(tok) else tok.lower())
    return " ".join(out)


@pytest.fixture
def face(scene, shared_data):
    scene.render.fps, scene.render.fps_base = 60, 1.0
    assert bpy.ops.wm.obj_import(filepath=str(shared_data / MESH)) == {"FINISHED"}
    ob = activate(bpy.context.selected_objects[0])
    assert ob.type == "MESH" and len(ob.data.vertices) == 468
    return ob


def world(ob, local):
    w = np.array(ob.matrix_world)
    return np.asarray(local) @ w[:3, :3].T + w[:3, 3]


def test_animface_take_lands_in_named_places_and_drives_the_mediapipe_face(scene, shared_data, face):
    ob = face
    rest_local = pipeline.rest_positions(ob)
    rest = world(ob, rest_local)
    # The importer turns the OBJ's Y-up into Blender's Z-up by the object's rotation: the face now looks
    # along world -Y (its nose is the front-most point) with world +Z up, so the character's left is +X.
    nose_tip = rest[np.argmin(rest[:, 1])]
    assert nose_tip[2] > np.percentile(rest[:, 2], 30) and abs(nose_tip[0]) < 0.05 * np.ptp(rest[:, 0])
    assert np.ptp(rest[:, 2]) > np.ptp(rest[:, 1])  # taller than deep

    res = pipeline.import_track(ob, shared_data / TAKE, align="AUTO", units="CM", up_axis="Y", reduce_keys=False)
    st = ob.facelbs
    names = [m.name for m in st.markers]
    assert len(names) == 41 and st.units == "cm" and st.n_frames == 1499
    print("\n" + res.message)
    for w in res.warnings:
        print("warning:", w)
    assert st.aligned and st.stabilized
    # The actor's face is not MediaPipe's: the residual is the shape difference, a few % at most.
    assert st.align_residual_median < 3.0 and st.align_residual_max < 10.0
    assert 0.5 < st.align_scale < 2.0  # cm markers onto a cm-sized mesh
    stable = st.stable_markers.split(", ")
    assert len(stable) >= 4 and not [m for m in stable if re.search("mouth|chin|cheek|jaw", m, re.I)]
    assert st.stable_residual_median < 0.01 * st.align_face_size

    fp = pipeline.feature_points(ob)
    assert sorted(fp) == sorted(names)
    P = {m: world(ob, np.array(fp[m].location)) for m in names}

    def pts(pred):
        return {m: P[m] for m in names if pred(m)}

    brows = pts(lambda m: "brow" in m.lower())
    eyes_low = pts(lambda m: re.match(r"^[LR]eye_(Down|Inside|Outside)$", m))
    eyes = pts(lambda m: re.match(r"^[LR]eye_", m))
    mouth = pts(lambda m: m.startswith("Mouth"))
    chins = pts(lambda m: m.startswith("Chin"))
    assert len(brows) == 7 and len(eyes_low) == 6 and len(mouth) == 8 and len(chins) == 5
    eye_level = np.mean([p[2] for p in eyes.values()])
    for m, p in brows.items():  # brows above the eyes
        assert p[2] > eye_level and p[2] > max(q[2] for q in eyes_low.values()), m
    mouth_level = np.mean([p[2] for p in mouth.values()])
    for m, p in chins.items():  # the chin below the mouth
        assert p[2] < mouth_level, m
    assert P["Chin"][2] < min(p[2] for p in mouth.values())
    assert P["ForeHead_M"][2] > max(p[2] for p in brows.values())
    # Every left marker on the character's left (+X) of its right twin.
    right = {twin_key(m): m for m in names if align.marker_side(m) < 0}
    pairs = [(m, right[twin_key(m)]) for m in names if align.marker_side(m) > 0]
    assert len(pairs) == 17
    for left_m, right_m in pairs:
        assert P[left_m][0] > P[right_m][0] + 0.02 * np.ptp(rest[:, 0]), (left_m, right_m)
    # The nose tip marker is in front (-Y) of the eyes.
    assert P["NoseHead"][1] < min(p[1] for p in eyes.values())

    # Bake, and the face moves with the take: each feature point's centroid vertex follows its
    # marker's (stabilized, aligned) motion exactly, and at the take's busiest frames that is real motion.
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    pos = pipeline.sample_markers(ob)
    dF = pos - pos[st.neutral_frame]
    busiest = np.argsort(np.linalg.norm(dF, axis=2).max(axis=1))[-3:]
    frames = [int(f) for f in busiest] + [int(len(pos) // 3)]
    centroid = {m: int(np.argmin(np.linalg.norm(rest_local - np.array(fp[m].location), axis=1))) for m in names}
    size = st.align_face_size
    moved_most = 0.0
    for f in frames:
        ev = evaluated_coords(ob, pipeline.bake_frames(ob)[f])
        for j, m in enumerate(names):
            v = centroid[m]
            np.testing.assert_allclose(ev[v] - rest_local[v], dF[f, j], atol=1e-4 * size, err_msg=f"{m} @ {f}")
        moved_most = max(moved_most, float(np.linalg.norm(ev - rest_local, axis=1).max()))
    assert moved_most > 0.03 * size  # a visible expression, not noise
    print(f"largest vertex motion at the checked frames: {100 * moved_most / size:.1f}% of the face size")


def test_animface_head_motion_is_taken_out_and_can_be_replayed(scene, shared_data, face):
    ob = face
    res = pipeline.import_track(
        ob, shared_data / TAKE, align="AUTO", units="CM", up_axis="Y", head_motion="EMPTY", reduce_keys=False
    )
    st = ob.facelbs
    stab = res.info["retarget"].stab
    # The actor's head turned: stabilization removed rotations of a few degrees.
    angles = np.degrees(np.arccos(np.clip((np.trace(stab.rotations, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    print(f"\nhead rotation removed: max {angles.max():.1f} deg, median {np.median(angles):.1f} deg")
    assert angles.max() > 1.0
    head = st.head_object
    assert head is not None and ob.constraints[-1].target == head
    # The face turns with the head at the frame of the largest turn, and rests at the neutral frame.
    f = int(np.argmax(angles))
    w0 = np.array(ob.matrix_world)
    scene.frame_set(int(pipeline.bake_frames(ob)[f]))
    bpy.context.view_layer.update()
    r = np.array(ob.matrix_world)[:3, :3] @ np.linalg.inv(w0[:3, :3])
    turned = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
    assert turned == pytest.approx(angles[f], abs=0.05)
    scene.frame_set(int(pipeline.bake_frames(ob)[st.neutral_frame]))
    bpy.context.view_layer.update()
    np.testing.assert_allclose(np.array(ob.matrix_world), w0, atol=1e-5)
    assert bpy.ops.facelbs.clear() == {"FINISHED"}
    assert not ob.constraints and not [o for o in bpy.data.objects if o.get("facelbs_role")]
