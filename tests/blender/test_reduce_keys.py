"""reduce_keys on the real AnimFace takes (60 Hz, 41 markers) on the MediaPipe face: the reduced
marker curves and the reduced bake stay within the tolerance of the unreduced ones at every frame,
rests are exactly 0, and what was kept is reported."""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blhelpers import activate  # noqa: E402

from addon.blender import anim, pipeline  # noqa: E402
from addon.blender.faceobjects import bbox_diagonal  # noqa: E402

MESH = "meshes/mediapipe_canonical_face_model.obj"
TAKES = ("Cheeks", "Eyebrows")


@pytest.fixture
def face(scene, shared_data):
    scene.render.fps, scene.render.fps_base = 60, 1.0
    assert bpy.ops.wm.obj_import(filepath=str(shared_data / MESH)) == {"FINISHED"}
    return activate(bpy.context.selected_objects[0])


def played(ob) -> np.ndarray:
    """(F, n, 3) the evaluated mesh at every bake frame, from the keys' curves (Blender's own mix)."""
    key = ob.data.shape_keys
    frames = pipeline.bake_frames(ob)
    basis = pipeline.rest_positions(ob)
    out = np.repeat(basis[None], len(frames), axis=0)
    for kb in key.key_blocks:
        if not kb.name.startswith(pipeline.KEY_PREFIX):
            continue
        co = np.empty(3 * len(kb.points), dtype=np.float32)
        kb.points.foreach_get("co", co)
        at, val = anim.read_fcurve(key, pipeline.key_path(kb.name))
        out += np.interp(frames, at, val)[:, None, None] * (co.reshape(-1, 3) - basis)[None]
    return out


def curve_values(ob, frames):
    return pipeline.sample_markers(ob, frames)


@pytest.mark.parametrize("take", TAKES)
def test_reduced_take_stays_within_the_tolerance(face, shared_data, take):
    ob = face
    path = shared_data / f"face_mocap/AnimFace_{take}MoCap_41markers_60Hz.csv"
    size = bbox_diagonal(pipeline.rest_positions(ob))
    tol = 0.0005 * size  # the default 0.05 %
    # The markers: reduced against every sample.
    raw = pipeline.import_track(ob, path, align="AUTO", units="CM", up_axis="Y", reduce_keys=False)
    frames = raw.info["frames"]
    exact = curve_values(ob, frames)
    res = pipeline.import_track(ob, path, align="AUTO", units="CM", up_axis="Y")
    red = res.info["reduced"]
    assert "marker keys:" in res.message and "samples kept" in res.message
    n_keys = sum(len(fc.keyframe_points) for e in pipeline.marker_empties(ob).values() for fc in anim.fcurves(e))
    assert n_keys == int(red.kept.sum()) and red.n_samples == int(np.isfinite(exact).sum())
    assert np.nanmax(np.abs(curve_values(ob, frames) - exact)) <= tol * (1 + 1e-5)
    print(f"\n{take}: markers {100 * red.fraction:.1f} % kept, largest change {100 * red.error.max() / size:.4f} %")
    assert red.fraction < 0.2

    # The bake: reduced against the unreduced bake of the same marker curves, on the whole mesh.
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    full = pipeline.bake(ob, reduce_keys=False)
    assert full.info["reduced"] is None
    before = played(ob)
    res = pipeline.bake(ob, reduce_keys=True)
    red = res.info["reduced"]
    assert "shape-key keys:" in res.message
    after = played(ob)
    worst = float(np.abs(after - before).max())
    print(f"{take}: shape keys {100 * red.fraction:.1f} % kept, deformation off by {100 * worst / size:.4f} %")
    assert worst <= tol * (1 + 1e-4)
    assert red.error.max() <= tol * (1 + 1e-5)
    assert red.fraction < 0.2
    # Rests are exactly 0, so Blender skips the key there.
    key = ob.data.shape_keys
    zero = 0
    for name in res.info["keys"]:
        _at, val = anim.read_fcurve(key, pipeline.key_path(name))
        zero += int(np.sum(val == 0.0))
    assert zero > 0
