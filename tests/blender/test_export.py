"""The baked face through Blender's own exporters: glTF (morph targets + their animation) and FBX.

A face with a user's animated shape key gets a FaceLBS bake; the glTF written by
``export_scene.gltf`` is read back (the GLB's JSON and binary chunks) and checked against the
Blender data: one morph target per shape key, a ``weights`` channel on the face's node with one
keyframe per baked frame, and the weights equal to the shape-key values Blender evaluates. The FBX
is imported back into an empty scene and must carry the same shape keys and their animation.
(tests/blender/test_farm.py also exports glTF in a process without the add-on.)
"""

from __future__ import annotations

import inspect
import json
import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blhelpers import make_suzanne, mesh_coords  # noqa: E402

from addon.blender import pipeline  # noqa: E402
from addon.core.capture import sample  # noqa: E402

RATE, SECONDS = 24.0, 1.0
N_FRAMES = int(RATE * SECONDS)
_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def read_glb(path):
    """(json document, binary chunk) of a GLB file."""
    data = path.read_bytes()
    assert data[:4] == b"glTF" and int.from_bytes(data[4:8], "little") == 2
    n_json = int.from_bytes(data[12:16], "little")
    assert data[16:20] == b"JSON"
    doc = json.loads(data[20 : 20 + n_json])
    at = 20 + n_json
    n_bin = int.from_bytes(data[at : at + 4], "little")
    assert data[at + 4 : at + 8] == b"BIN\x00"
    return doc, data[at + 8 : at + 8 + n_bin]


def accessor(doc, blob, index) -> np.ndarray:
    acc = doc["accessors"][index]
    assert acc["componentType"] == 5126  # float32
    view = doc["bufferViews"][acc["bufferView"]]
    k = _COMPONENTS[acc["type"]]
    assert view.get("byteStride", 4 * k) == 4 * k
    offset = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    return np.frombuffer(blob, dtype="<f4", count=acc["count"] * k, offset=offset).reshape(acc["count"], k)


@pytest.fixture(scope="module")
def face(tmp_path_factory, registered):
    """Suzanne (2,012 vertices) with the user's animated key 'Pout', baked from a 1 s sample take
    with head motion (stabilized onto an empty the face follows, where the pipeline does that)."""
    tmp = tmp_path_factory.mktemp("export")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sc.render.fps, sc.render.fps_base = int(RATE), 1.0
    sc.frame_start, sc.frame_end = 1, N_FRAMES
    ob = make_suzanne(name="Suzanne")
    verts = mesh_coords(ob)
    # The user's own key, animated 0 -> 1 over the take: it must export beside FaceLBS's.
    ob.shape_key_add(name="Basis")
    pout = ob.shape_key_add(name="Pout", from_mix=False)
    moved = verts.copy()
    moved[:, 1] -= 0.05 * np.clip(-verts[:, 2], 0, None)
    pout.points.foreach_set("co", moved.astype(np.float32).ravel())
    pout.value = 0.0
    pout.keyframe_insert("value", frame=1)
    pout.value = 1.0
    pout.keyframe_insert("value", frame=N_FRAMES)
    neutral = sample.place_markers(verts, layout="SUZANNE")
    params = inspect.signature(pipeline.import_track).parameters
    head = "stabilize" in params and "head_motion" in params
    take = sample.sample_performance(
        neutral, rate=RATE, seconds=SECONDS, seed=5, head_motion=head, head_turn=20.0, head_nod=5.0
    )
    sample.write_csv(take, tmp / "take.csv")
    opts = {"stabilize": True, "head_motion": "EMPTY"} if head else {}
    pipeline.import_track(ob, tmp / "take.csv", align="NONE", scene=sc, **opts)
    pipeline.build_clusters(ob, method="EUCLIDEAN", falloff="PAPER_AXIS")
    pipeline.bake(ob, scene=sc)
    assert ob.facelbs.n_keys > 33
    return tmp, ob


@pytest.fixture(scope="module")
def gltf(face):
    tmp, ob = face
    for o in bpy.context.view_layer.objects:
        o.select_set(o == ob)
    path = tmp / "face.glb"
    # Mode SCENE: one animation of what the scene plays (the take's action and the user's action,
    # which the bake moved into an NLA track), sampled per frame, the face's own transform included:
    # glTF has no constraints, so the head motion (the face's Child Of the HEAD empty) must arrive
    # as node rotation/translation.
    res = bpy.ops.export_scene.gltf(
        filepath=str(path),
        export_format="GLB",
        use_selection=True,
        export_morph=True,
        export_animations=True,
        export_morph_animation=True,
        export_animation_mode="SCENE",
    )
    assert "FINISHED" in res
    doc, blob = read_glb(path)
    return doc, blob


def test_gltf_has_a_morph_target_per_shape_key(face, gltf):
    _, ob = face
    doc, _ = gltf
    keys = [kb.name for kb in ob.data.shape_keys.key_blocks][1:]  # all but the reference key
    assert "Pout" in keys and sum(k.startswith("FaceLBS.") for k in keys) == ob.facelbs.n_keys
    (node,) = [i for i, nd in enumerate(doc["nodes"]) if nd.get("name") == "Suzanne"]
    mesh = doc["meshes"][doc["nodes"][node]["mesh"]]
    for prim in mesh["primitives"]:
        assert len(prim["targets"]) == len(keys)
        assert "POSITION" in prim["targets"][0]
    assert mesh["extras"]["targetNames"] == keys
    assert len(mesh["weights"]) == len(keys)


def test_gltf_animates_the_weights_frame_by_frame(face, gltf):
    _, ob = face
    doc, blob = gltf
    (node,) = [i for i, nd in enumerate(doc["nodes"]) if nd.get("name") == "Suzanne"]
    chans = [
        (a, c)
        for a in doc["animations"]
        for c in a["channels"]
        if c["target"]["path"] == "weights" and c["target"]["node"] == node
    ]
    assert len(chans) == 1
    anim, chan = chans[0]
    sampler = anim["samplers"][chan["sampler"]]
    times = accessor(doc, blob, sampler["input"])[:, 0]
    values = accessor(doc, blob, sampler["output"])[:, 0]
    names = doc["meshes"][doc["nodes"][node]["mesh"]]["extras"]["targetNames"]
    # One keyframe per baked frame (scene frames 1..24, at frame / fps seconds).
    assert len(times) == N_FRAMES
    np.testing.assert_allclose(times * RATE, np.arange(1, N_FRAMES + 1), atol=1e-4)
    weights = values.reshape(len(times), len(names))
    kbs = ob.data.shape_keys.key_blocks
    sc = bpy.context.scene
    keys = sample.key_frames(RATE, SECONDS)
    checked = 0
    for f in (1, 1 + keys["smile"], 1 + keys["surprise"], 1 + keys["jaw_open"], N_FRAMES):
        sc.frame_set(f)
        blender = np.array([kbs[n].value for n in names])
        np.testing.assert_allclose(weights[f - 1], blender, atol=2e-5, err_msg=f"frame {f}")
        checked += int(np.abs(blender).max() > 0.5)
    assert checked >= 3  # the poses really move the keys
    assert weights[-1, names.index("Pout")] == pytest.approx(1.0)
    corner = names.index("FaceLBS.Mouth_Corner_L.Z")
    assert abs(weights[keys["smile"], corner]) > 0.5 > abs(weights[0, corner])


def _angle(m3) -> float:
    """Rotation angle (degrees) of a 3x3 rotation: the same in Blender's axes and glTF's Y-up ones."""
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(m3) - 1.0) / 2.0))))


def test_gltf_carries_the_head_motion_as_node_rotation(face, gltf):
    _, ob = face
    if not any(c.type == "CHILD_OF" for c in ob.constraints):
        pytest.skip("this pipeline has no head motion onto an empty")
    doc, blob = gltf
    (node,) = [i for i, nd in enumerate(doc["nodes"]) if nd.get("name") == "Suzanne"]
    (anim,) = [a for a in doc["animations"] if any(c["target"]["node"] == node for c in a["channels"])]
    rot = [c for c in anim["channels"] if c["target"]["node"] == node and c["target"]["path"] == "rotation"]
    assert len(rot) == 1
    sampler = anim["samplers"][rot[0]["sampler"]]
    times = accessor(doc, blob, sampler["input"])[:, 0]
    quats = accessor(doc, blob, sampler["output"])  # x, y, z, w
    assert len(times) == N_FRAMES
    sc = bpy.context.scene
    turned = 0
    for f in (1, 6, 12, 18, N_FRAMES):
        sc.frame_set(f)
        want = _angle(np.array(ob.matrix_world)[:3, :3])
        got = math.degrees(2.0 * math.acos(min(1.0, abs(float(quats[f - 1, 3])))))
        assert got == pytest.approx(want, abs=0.05), f
        turned += want > 5.0
    assert turned >= 2


def test_fbx_round_trip_keeps_the_shape_keys_and_their_animation(face, tmp_path):
    _, ob = face
    for o in bpy.context.view_layer.objects:
        o.select_set(o == ob)
    names = [kb.name for kb in ob.data.shape_keys.key_blocks]
    sc = bpy.context.scene
    f_smile = 1 + sample.key_frames(RATE, SECONDS)["smile"]
    sc.frame_set(f_smile)
    at_smile = {n: ob.data.shape_keys.key_blocks[n].value for n in names[1:]}
    turn_at_smile = _angle(np.array(ob.matrix_world)[:3, :3])
    head = any(c.type == "CHILD_OF" for c in ob.constraints)
    assert turn_at_smile > 5.0 or not head
    path = tmp_path / "face.fbx"
    # One animation stack sampled over the scene's frames (the defaults export per-NLA-strip and
    # per-action stacks only, and the face's object has neither: its keys' action is on the Key).
    res = bpy.ops.export_scene.fbx(
        filepath=str(path),
        use_selection=True,
        object_types={"MESH"},
        bake_anim=True,
        bake_anim_use_nla_strips=False,
        bake_anim_use_all_actions=False,
    )
    assert "FINISHED" in res and path.stat().st_size > 100_000

    bpy.ops.wm.read_factory_settings(use_empty=True)
    # anim_offset: the importer adds 1 frame to every key by default (FBX times start at 0).
    assert "FINISHED" in bpy.ops.import_scene.fbx(filepath=str(path), anim_offset=0.0)
    (back,) = [o for o in bpy.data.objects if o.type == "MESH"]
    key = back.data.shape_keys
    assert [kb.name for kb in key.key_blocks][1:] == names[1:]
    assert key.animation_data is not None and key.animation_data.action is not None
    bpy.context.scene.frame_set(f_smile)
    # The head motion (the face's Child Of an empty) is baked into the face's own transform.
    assert _angle(np.array(back.matrix_world)[:3, :3]) == pytest.approx(turn_at_smile, abs=0.1)
    got = np.array([key.key_blocks[n].value for n in names[1:]])
    # FBX keeps deform percentages (value * 100) as float32 curves.
    np.testing.assert_allclose(got, [at_smile[n] for n in names[1:]], atol=1e-4)
    assert np.abs(got).max() > 0.5
