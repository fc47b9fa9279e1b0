"""auto_align: recover known similarities, keep faces the right way round, fit a real capture."""

from pathlib import Path

import numpy as np
import pytest

from addon.core.capture import sample
from addon.core.deform import meshgeom
from addon.core.errors import FaceLBSError
from addon.core.retarget import align
from addon.core.track import load_track

ROTS = align.axis_rotations()
SCALES = np.logspace(-3, 3, len(ROTS))  # 0.001 ... 1000, one per orientation
NAMES = list(sample.FACE_MARKERS_33)
MP = "meshes/mediapipe_canonical_face_model.obj"
ANIMFACE = "face_mocap/AnimFace_CheeksMoCap_41markers_60Hz.csv"
# As tests/conftest.py's shared_data fixture, for module-scoped fixtures (parse each file once).
SHARED_DATA = Path(__file__).resolve().parents[3].parent / "shared" / "data"


def shared_file(rel):
    path = SHARED_DATA / rel
    if not path.is_file():
        pytest.skip(f"real test data not present at {path} (see the project README, 'Test data')")
    return path


def synthetic_face(n=40, symmetric=False):
    """A half-ellipsoid face (Blender axes: looks along -Y, +Z up) with a nose bump, mirror-symmetric in X.

    symmetric=True also makes it symmetric top to bottom (nose bump centred, equal angle ranges):
    then a face turned upside down fits it exactly as well, and only the marker names can tell.
    """
    th = np.linspace(-np.radians(80), np.radians(80), n)
    ph = np.linspace(-np.radians(72 if symmetric else 70), np.radians(72 if symmetric else 75), n)
    TH, PH = np.meshgrid(th, ph, indexing="ij")
    x, z = 7.0 * np.cos(PH) * np.sin(TH), 9.5 * np.sin(PH)
    y = -6.0 * np.cos(PH) * np.cos(TH)
    z0 = 0.0 if symmetric else -0.5
    y = y - 2.2 * np.exp(-((x / 1.3) ** 2 + ((z - z0) / 2.2) ** 2))
    verts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    tris = np.concatenate([np.stack([a, a + n, a + n + 1], 1), np.stack([a, a + n + 1, a + 1], 1)])
    return verts, tris


def full_face_markers(verts, tris, front="-Y", up="Z"):
    """The 33 sample markers spread over the whole face: the HUMAN layout's (lateral, vertical) points
    scaled to the mesh's front view, then ray cast onto the surface from the front (points inside
    triangles, not vertices)."""
    left, upv, frontv = sample.face_frame(front, up)
    local = verts @ np.stack([left, upv, frontv], axis=1)
    lo, hi = local.min(axis=0), local.max(axis=0)
    half_w, height = 0.5 * (hi[0] - lo[0]), hi[1] - lo[1]
    lat = np.array([sample.LAYOUTS["HUMAN"][n][0] for n in NAMES]) * 0.8 * half_w + 0.5 * (lo[0] + hi[0])
    ver = lo[1] + (0.05 + 0.9 * np.array([sample.LAYOUTS["HUMAN"][n][1] for n in NAMES])) * height
    origins = lat[:, None] * left + ver[:, None] * upv + (hi[2] + height) * frontv
    pts, hit, _, _ = meshgeom.ray_cast(origins, np.tile(-frontv, (len(NAMES), 1)), verts, tris)
    assert hit.all()
    return pts


def capture_of(markers, k, rng):
    """The markers as a capture would give them: orientation k, scale SCALES[k], random offset."""
    s = SCALES[k]
    return s * markers @ ROTS[k].T + rng.normal(size=3) * 50 * s


def check_names_hold(aligned, left, up, names=NAMES):
    """Every _L marker on the character's left of the midline, _R on the right; brows above mouth."""
    lat = aligned @ left
    mid = np.median(lat[[align.marker_side(n) == 0 for n in names]])
    for n, x in zip(names, lat):
        assert align.marker_side(n) * (x - mid) >= 0, f"{n} on the wrong side"
    h = aligned @ up
    upper = [h[i] for i, n in enumerate(names) if align.marker_region(n) == "upper"]
    lower = [h[i] for i, n in enumerate(names) if align.marker_region(n) == "lower"]
    assert min(upper) > max(lower)


def assert_recovered(res, capture, truth, tol=0.005):
    size = sample.face_size(truth)
    err = np.linalg.norm(res.sim.apply(capture) - truth, axis=1)
    assert err.max() < tol * size, f"markers {err.max() / size:.4f} of the face size from their true positions"
    assert np.nanmax(res.residuals) < tol * size
    np.testing.assert_allclose(res.aligned, res.sim.apply(capture))
    assert res.penalties == {} or not any(res.penalties.values())
    assert res.warnings == []


@pytest.fixture(scope="module")
def synth():
    verts, tris = synthetic_face()
    return verts, tris, meshgeom.MeshIndex(verts, tris)


@pytest.fixture(scope="module")
def mediapipe():
    verts, tris = meshgeom.load_obj(shared_file(MP))
    return verts, tris, meshgeom.MeshIndex(verts, tris)


# ----------------------------------------------------------------------------- Similarity, units, names


def test_similarity_algebra():
    rng = np.random.default_rng(0)
    R = align._rodrigues(rng.normal(size=(1, 3)))[0]
    a = align.Similarity(2.5, R, [1.0, -2.0, 3.0])
    b = align.Similarity(0.3, ROTS[7], [0.5, 0.0, -1.0])
    x = rng.normal(size=(10, 3))
    np.testing.assert_allclose(a.apply(x), 2.5 * x @ R.T + [1, -2, 3])
    h = np.c_[x, np.ones(10)]
    np.testing.assert_allclose((h @ a.matrix().T)[:, :3], a.apply(x))
    np.testing.assert_allclose(a.inverse().apply(a.apply(x)), x, atol=1e-12)
    np.testing.assert_allclose(a.compose(b).apply(x), a.apply(b.apply(x)), atol=1e-12)
    np.testing.assert_allclose(a.compose(b).matrix(), a.matrix() @ b.matrix(), atol=1e-12)
    c = align.Similarity.from_matrix(a.matrix())
    assert c.s == pytest.approx(2.5) and np.allclose(c.R, R) and np.allclose(c.t, a.t)
    with pytest.raises(FaceLBSError, match="non-uniform"):
        align.Similarity.from_matrix(np.diag([1.0, 2.0, 1.0, 1.0]))


def test_unit_scale():
    assert align.unit_scale("m") == 1.0 and align.unit_scale("cm") == 0.01 and align.unit_scale("MM") == 0.001
    assert align.unit_scale("unknown") is None and align.unit_scale(None) is None and align.unit_scale("px") is None
    with pytest.raises(FaceLBSError, match="unknown units 'furlong'"):
        align.unit_scale("furlong")


def test_axis_rotations_are_the_cube_group():
    assert ROTS.shape == (24, 3, 3)
    np.testing.assert_allclose(np.linalg.det(ROTS), 1.0)
    assert len({r.tobytes() for r in ROTS}) == 24
    # Closed under composition: a group.
    keys = {r.tobytes() for r in ROTS}
    assert all((a @ b).tobytes() in keys for a in ROTS for b in ROTS)


def test_marker_names():
    sides = {
        "Leyebrow_Inside": 1,
        "Mouth_Lend": 1,
        "Cheek_L": 1,
        "Brow_R_Out": -1,
        "ForeHead_L": 1,
        "Reye_Up": -1,
        "Rcheek_up": -1,
        "Mouth_UpL1": 1,
        "Mouth_DownR": -1,
        "Chin_R2": -1,
        "NoseHead_L": 1,
        "Subject:LeftCheek": 1,
        "MouthCornerRight": -1,
        "l_eye": 1,
        "Lip_Lower_M": 0,
        "Lower_Lip": 0,
        "Rear_Head": 0,
        "Chin": 0,
        "Eyebrow_Center": 0,
        "ForeHead_M": 0,
    }
    assert {n: align.marker_side(n) for n in sides} == sides
    regions = {
        "Leyebrow_M": "upper",
        "ForeHead_R": "upper",
        "Reye_Down": "upper",
        "Eye_L_Lower": "upper",
        "Mouth_Up": "lower",
        "Chin_L1": "lower",
        "Lip_Upper_M": "lower",
        "Jaw_R": "lower",
        "NoseTop": "nose",
        "Nose_L": "nose",
        "Lcheek_Outside": "",
    }
    assert {n: align.marker_region(n) for n in regions} == regions


def test_orientation_strings():
    frame = align.axis_frame("Z")  # Blender: -Y front
    r = align.parse_orientation("Y_UP_Z_FORWARD", frame)
    # A Y-up, +Z-forward capture into Blender: (x, y, z) -> (x, -z, y).
    np.testing.assert_allclose(r @ [0, 1, 0], [0, 0, 1])
    np.testing.assert_allclose(r @ [0, 0, 1], [0, -1, 0])
    np.testing.assert_allclose(r @ [1, 0, 0], [1, 0, 0])
    assert align.orientation_name(r, frame) == "Y_UP_Z_FORWARD"
    np.testing.assert_allclose(align.parse_orientation("z_up_neg_y_forward", frame), np.eye(3))
    assert align.orientation_name(np.eye(3), frame) == "Z_UP_-Y_FORWARD"
    for bad in ("Y_UP", "Y_UP_Y_FORWARD", "UPWARDS", "Y_UP_Z_FORWARD_X"):
        with pytest.raises(FaceLBSError):
            align.parse_orientation(bad, frame)
    with pytest.raises(FaceLBSError, match="proper rotation"):
        align.parse_orientation(np.diag([1.0, 1.0, -1.0]), frame)


# ----------------------------------------------------------------------------- synthetic recovery


@pytest.mark.parametrize("k", range(24))
def test_recovers_every_orientation_and_scale_synthetic(synth, k):
    verts, tris, idx = synth
    truth = full_face_markers(verts, tris)
    capture = capture_of(truth, k, np.random.default_rng(k))
    res = align.auto_align(capture, verts, tris, names=NAMES, index=idx)
    assert_recovered(res, capture, truth)
    assert res.sim.s == pytest.approx(1.0 / SCALES[k], rel=0.005)
    check_names_hold(res.aligned, np.array([1.0, 0, 0]), np.array([0, 0, 1.0]))
    assert res.candidates >= 24


@pytest.mark.parametrize("k", [0, 5, 11, 17, 23])
def test_recovers_without_names_synthetic(synth, k):
    # No names: proper rotations cannot mirror, and the face is not top/bottom symmetric.
    verts, tris, idx = synth
    truth = full_face_markers(verts, tris)
    capture = capture_of(truth, k, np.random.default_rng(100 + k))
    res = align.auto_align(capture, verts, tris, index=idx)
    assert_recovered(res, capture, truth)


@pytest.mark.parametrize("k", [2, 9, 20])
def test_sample_placement_markers_synthetic(synth, k):
    # place_markers' layout (markers on vertices, bunched in the middle of the face) is harder:
    # a shrunk fit slid down the face is a local minimum there.
    verts, tris, idx = synth
    truth = sample.place_markers(verts, front_axis="-Y", up_axis="Z")
    capture = capture_of(truth, k, np.random.default_rng(200 + k))
    res = align.auto_align(capture, verts, tris, names=NAMES, index=idx)
    assert_recovered(res, capture, truth)


@pytest.mark.parametrize("k", [0, 4, 8, 13, 19])
def test_names_decide_on_a_face_symmetric_top_to_bottom(k):
    verts, tris = synthetic_face(symmetric=True)
    idx = meshgeom.MeshIndex(verts, tris)
    truth = full_face_markers(verts, tris)
    # The ambiguity is real: the markers turned upside down (180 degrees about the front axis)
    # lie exactly on the surface too, with left and right swapped.
    flipped = truth @ np.diag([-1.0, 1.0, -1.0])
    assert idx.closest_points(flipped)[2].max() < 1e-3 * sample.face_size(truth)
    capture = capture_of(truth, k, np.random.default_rng(300 + k))
    res = align.auto_align(capture, verts, tris, names=NAMES, index=idx)
    assert_recovered(res, capture, truth)
    check_names_hold(res.aligned, np.array([1.0, 0, 0]), np.array([0, 0, 1.0]))
    # Upside down (k's capture fed the flipped truth) is still put upright.
    capture2 = capture_of(flipped, k, np.random.default_rng(400 + k))
    res2 = align.auto_align(capture2, verts, tris, names=NAMES, index=idx)
    check_names_hold(res2.aligned, np.array([1.0, 0, 0]), np.array([0, 0, 1.0]))
    np.testing.assert_allclose(res2.aligned, truth, atol=0.005 * sample.face_size(truth))


def test_mirrored_capture_is_reported(synth):
    # A capture from a left-handed system: no rotation puts _L markers on the left.
    verts, tris, idx = synth
    truth = full_face_markers(verts, tris)
    mirrored = truth * [-1.0, 1.0, 1.0] * 3.0
    res = align.auto_align(mirrored, verts, tris, names=NAMES, index=idx)
    assert res.penalties["left_right"] > 0 or res.penalties["up_down"] > 0
    assert any("mirrored" in w for w in res.warnings)


def test_known_units_fixed_scale_gaps_and_orientation(synth):
    verts, tris, idx = synth
    truth = full_face_markers(verts, tris)  # "cm"
    # A Y-up capture in millimetres, looking along +Z: (x, y, z)_blender -> (x, z, -y)_capture.
    to_cap = align.parse_orientation("Y_UP_Z_FORWARD", align.axis_frame("Z")).T
    capture = 10.0 * truth @ to_cap.T + [120.0, 1500.0, -40.0]
    capture[5] = np.nan  # a gap in the neutral frame
    res = align.auto_align(
        capture, verts, tris, names=NAMES, units="mm", mesh_units="cm", up_axis="Y", fit_scale=False, index=idx
    )
    assert res.sim.s == 0.1
    assert res.orientation_used == "Y_UP_Z_FORWARD"
    assert np.isnan(res.residuals[5]) and np.isnan(res.closest[5]).all() and res.tri[5] == -1
    ok = np.arange(33) != 5
    size = sample.face_size(truth)
    assert np.abs(res.aligned[ok] - truth[ok]).max() < 0.005 * size
    # The same with the orientation given: only that one candidate, same answer.
    res2 = align.auto_align(
        capture, verts, tris, names=NAMES, units="mm", mesh_units="cm", orientation="Y_UP_Z_FORWARD", index=idx
    )
    assert res2.candidates == 1
    assert np.abs(res2.aligned[ok] - truth[ok]).max() < 0.005 * size
    np.testing.assert_allclose(res2.sim.R, to_cap.T, atol=1e-6)
    res3 = align.auto_align(capture, verts, tris, orientation=to_cap.T, index=idx)
    assert np.abs(res3.aligned[ok] - truth[ok]).max() < 0.005 * size


def test_point_cloud_target(synth):
    # No faces: markers go to the nearest vertices; the fit is as good as the vertex spacing.
    verts, tris, _ = synth
    truth = full_face_markers(verts, tris)
    capture = capture_of(truth, 6, np.random.default_rng(6))
    res = align.auto_align(capture, verts, None, names=NAMES)
    size = sample.face_size(truth)
    assert np.abs(res.aligned - truth).max() < 0.05 * size
    assert (res.tri == -1).all()
    check_names_hold(res.aligned, np.array([1.0, 0, 0]), np.array([0, 0, 1.0]))


def test_bad_input(synth):
    verts, tris, idx = synth
    truth = full_face_markers(verts, tris)
    with pytest.raises(FaceLBSError, match="at least 4 markers"):
        align.auto_align(truth[:3], verts, tris, index=idx)
    with pytest.raises(FaceLBSError, match="one line"):
        align.auto_align(np.outer(np.arange(6.0), [1, 2, 3]), verts, tris, index=idx)
    with pytest.raises(FaceLBSError, match="32 marker names for 33 markers"):
        align.auto_align(truth, verts, tris, names=NAMES[:32], index=idx)
    with pytest.raises(FaceLBSError, match="fit_scale=False needs the units"):
        align.auto_align(truth, verts, tris, fit_scale=False, index=idx)
    with pytest.raises(FaceLBSError, match=r"\(m, 3\)"):
        align.auto_align(truth[:, :2], verts, tris, index=idx)
    with pytest.raises(FaceLBSError, match="mesh up axis"):
        align.auto_align(truth, verts, tris, mesh_up="W", index=idx)


# ----------------------------------------------------------------------------- the MediaPipe face


@pytest.mark.parametrize("k", range(24))
def test_recovers_every_orientation_and_scale_mediapipe(mediapipe, k):
    verts, tris, idx = mediapipe
    truth = full_face_markers(verts, tris, front="Z", up="Y")
    capture = capture_of(truth, k, np.random.default_rng(500 + k))
    res = align.auto_align(capture, verts, tris, names=NAMES, mesh_up="Y", index=idx)
    assert_recovered(res, capture, truth)
    check_names_hold(res.aligned, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))


@pytest.mark.parametrize("k", [1, 10, 21])
def test_mediapipe_without_names_and_sample_placement(mediapipe, k):
    verts, tris, idx = mediapipe
    truth = sample.place_markers(verts, front_axis="Z", up_axis="Y")
    capture = capture_of(truth, k, np.random.default_rng(600 + k))
    assert_recovered(align.auto_align(capture, verts, tris, mesh_up="Y", index=idx), capture, truth)


# ----------------------------------------------------------------------------- real capture onto MediaPipe


@pytest.fixture(scope="module")
def animface_neutral():
    track = load_track(shared_file(ANIMFACE))
    return track.names, track.positions[0]


def test_real_animface_neutral_onto_mediapipe(mediapipe, animface_neutral):
    verts, tris, idx = mediapipe
    names, neutral = animface_neutral
    assert len(names) == 41 and np.isfinite(neutral).all()
    # The capture: centimetres, Y up, the face looking along +Z; MediaPipe: the same axes.
    res = align.auto_align(
        neutral, verts, tris, names=names, units="cm", up_axis="Y", mesh_units="cm", mesh_up="Y", index=idx
    )
    assert res.orientation_used == "Y_UP_Z_FORWARD"
    assert res.warnings == [] and not any(res.penalties.values())
    assert 0.85 < res.sim.s < 1.15  # two human faces in cm
    at = dict(zip(names, res.aligned))
    # MediaPipe landmarks: eye corners 33/133/263/362, mouth corners 61/291, nose tip 1, chin 152.
    eyes_y = verts[[33, 133, 263, 362], 1].max()
    mouth_y = verts[[61, 291], 1].min()
    for n, p in at.items():
        if "brow" in n.lower():
            assert p[1] > eyes_y + 0.5, n
        if n.startswith("Chin"):
            assert p[1] < mouth_y - 1.0, n
        side = align.marker_side(n)
        if side:
            assert side * p[0] > 0.5, n  # the character's left is +X here
    assert np.linalg.norm(at["NoseHead"] - verts[1]) < 1.5
    assert np.linalg.norm(at["Chin"] - verts[152]) < 1.5
    rel = res.relative_residuals
    # Different faces (performer vs the canonical model), markers on top of the skin: a few percent.
    assert np.median(rel) < 0.03 and rel.max() < 0.08
    assert res.face_size == pytest.approx(np.ptp(res.aligned, axis=0).max())
    # Without units, names or the up axis the answer is the same fit.
    for kw in ({"names": names}, {}, {"up_axis": "Y"}):
        other = align.auto_align(neutral, verts, tris, mesh_up="Y", index=idx, **kw)
        assert np.abs(other.aligned - res.aligned).max() < 0.02 * res.face_size, kw
    # Turned and scaled arbitrarily (a metre-scale capture at a slant): still the same fit.
    R = align._rodrigues(np.array([[0.7, -1.9, 0.4]]))[0]
    cap = 0.01 * (neutral - neutral.mean(axis=0)) @ R.T + [2.0, -1.0, 0.3]
    other = align.auto_align(cap, verts, tris, names=names, mesh_up="Y", index=idx)
    assert np.abs(other.aligned - res.aligned).max() < 0.02 * res.face_size
