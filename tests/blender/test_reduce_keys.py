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
    """(F, M, 3) the marker empties' location curves themselves at frames (not the samples kept beside)."""
    empties = pipeline.marker_empties(ob)
    out = np.full((len(frames), len(empties), 3), np.nan)
    for j, m in enumerate(pipeline.marker_names(ob)):
        for a in range(3):
            cur = anim.read_fcurve(empties[m], "location", a)
            if cur is not None and len(cur[0]):
                out[:, j, a] = np.interp(frames, *cur)
    return out


def distance(a, b) -> float:
    """The largest distance of any vertex on any frame between two evaluations (F, n, 3)."""
    return float(np.linalg.norm(a - b, axis=2).max())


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

    # The bake of the reduced import reads the samples kept beside the curves: exactly the unreduced take's.
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    np.testing.assert_array_equal(pipeline.sample_markers(ob, frames), exact)
    full = pipeline.bake(ob, reduce_keys=False)
    assert full.info["reduced"] is None
    before = played(ob)
    # The reduced bake against it: no vertex on any frame further off than the tolerance (the distance,
    # all keys of all axes together), and the report says how far at most.
    res = pipeline.bake(ob, reduce_keys=True)
    red = res.info["reduced"]
    assert "shape-key keys:" in res.message and "no vertex of the face off by more than" in res.message
    said = float(res.message.split("off by more than ")[1].split(" %")[0]) / 100 * size
    worst = distance(played(ob), before)
    print(f"{take}: shape keys {100 * red.fraction:.1f} % kept, deformation off by {100 * worst / size:.4f} %"
          f" (at most {100 * said / size:.4f} % said)")  # fmt: skip
    assert worst <= said * (1 + 1e-3) + 1e-6 * size and said <= tol * (1 + 1e-3)
    assert red.fraction < 0.2
    # Rests are exactly 0, so Blender skips the key there.
    key = ob.data.shape_keys
    zero = 0
    for name in res.info["keys"]:
        _at, val = anim.read_fcurve(key, pipeline.key_path(name))
        zero += int(np.sum(val == 0.0))
    assert zero > 0


def test_a_noisy_take_stays_within_the_tolerance_on_the_face(scene, tmp_path):
    """A long synthetic take whose every marker moves on every axis at once (sines of 0.5-3 % of the face,
    sensor noise 0.002 %), onto Suzanne: the keys of several markers and axes add on a vertex, and still no
    vertex on any frame is further off the unreduced bake than the tolerance."""
    from blhelpers import make_suzanne, mesh_coords, write_wide_csv

    from addon.core.capture import sample

    ob = make_suzanne(scene)
    rest = mesh_coords(ob)
    size = bbox_diagonal(rest)
    at = sample.place_markers(rest, front_axis="-Y", up_axis="Z", layout="SUZANNE")
    rng = np.random.default_rng(4)
    F = 3000
    t = np.arange(F)[:, None, None] / 24.0
    amp = rng.uniform(0.005, 0.03, (1, len(at), 3)) * size
    pos = at[None] + amp * np.sin(
        2 * np.pi * rng.uniform(0.05, 0.6, (1, len(at), 3)) * t + rng.uniform(0, 6, (1, len(at), 3))
    )
    pos += rng.normal(0, 0.00002 * size, pos.shape)
    names = [f"M{j:02d}" for j in range(len(at))]
    csv = write_wide_csv(tmp_path / "noisy.csv", names, pos, rate=24.0)
    pipeline.import_track(ob, csv, align="NONE", stabilize=False)
    pipeline.build_clusters(ob)
    pipeline.bake(ob, reduce_keys=False)
    before = played(ob)
    res = pipeline.bake(ob, reduce_keys=True)
    worst = distance(played(ob), before)
    tol = 0.0005 * size
    print(f"\nnoisy take: {100 * res.info['reduced'].fraction:.1f} % of the key samples kept, off by "
          f"{100 * worst / size:.4f} % of the face size")  # fmt: skip
    assert worst <= tol * (1 + 1e-3) and worst > 0.2 * tol  # reduced, and within the tolerance
