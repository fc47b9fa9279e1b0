"""The built-in sample performance: marker names, placement, the take, and its CSV."""

import numpy as np
import pytest

from addon.core import FaceLBSError
from addon.core.capture import sample
from addon.core.capture.sample import FACE_MARKERS_33, place_markers, sample_performance, write_csv


def head_cloud(n=6000, front="-Y"):
    """An egg-shaped head: a Fibonacci-sphere ellipsoid, 14 wide, 18 deep, 22 tall, centred at (3, -1, 5).

    front='-Y' gives Blender's front view (up Z); front='Z' the same head turned
    to look along +Z with Y up (the usual OBJ convention).
    """
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    theta = np.pi * (1 + 5**0.5) * k
    p = np.stack([7 * np.sin(phi) * np.cos(theta), 9 * np.sin(phi) * np.sin(theta), 11 * np.cos(phi)], 1)
    p += [3.0, -1.0, 5.0]
    if front == "Z":
        # (x, y, z) -> (x, z, -y): up Z becomes up Y, front -Y becomes front +Z.
        p = np.stack([p[:, 0], p[:, 2], -p[:, 1]], 1)
    return p


def idx(name):
    return FACE_MARKERS_33.index(name)


BROWS = [n for n in FACE_MARKERS_33 if n.startswith("Brow_")]
MOUTH = [n for n in FACE_MARKERS_33 if n.startswith(("Mouth_", "Lip_"))]


def test_33_unique_names_with_sides():
    assert len(FACE_MARKERS_33) == 33
    assert len(set(FACE_MARKERS_33)) == 33
    lefts = [n for n in FACE_MARKERS_33 if sample.side(n) == 1]
    rights = [n for n in FACE_MARKERS_33 if sample.side(n) == -1]
    assert len(lefts) == len(rights) == 13

    # Every left marker has its mirror, and the names say which is which.
    def mirror(n):
        return "_".join({"L": "R", "R": "L"}.get(part, part) for part in n.split("_"))

    assert sorted(mirror(n) for n in lefts) == sorted(rights)
    assert sample.side("Lip_Lower_M") == 0 and sample.side("Brow_L_In") == 1 and sample.side("Jaw_R") == -1
    for layout in sample.LAYOUTS.values():
        assert list(layout) == list(FACE_MARKERS_33)


@pytest.mark.parametrize("layout", ["HUMAN", "SUZANNE"])
def test_place_markers_on_a_head_cloud(layout):
    v = head_cloud()
    p = place_markers(v, front_axis="-Y", up_axis="Z", layout=layout)
    assert p.shape == (33, 3)
    # Each marker sits on its own vertex of the mesh.
    d = np.linalg.norm(v[None] - p[:, None], axis=2)
    hit = d.argmin(axis=1)
    assert np.allclose(d.min(axis=1), 0.0)
    assert len(set(hit.tolist())) == 33
    # On the front half (the face looks along -Y; the centre is at y = -1).
    assert np.all(p[:, 1] < -1.0 - 2.0), p[:, 1]
    z = p[:, 2]
    assert min(z[idx(n)] for n in BROWS) > max(z[idx(n)] for n in MOUTH) + 3.0
    assert z[idx("ForeHead_M")] > z[idx("Brow_M")] > z[idx("Nose_Tip")] > z[idx("Lip_Upper_M")]
    assert z[idx("Lip_Lower_M")] > z[idx("Chin_M")]
    x = p[:, 0]
    for n in FACE_MARKERS_33:
        s = sample.side(n)
        if s == 1:
            assert x[idx(n)] > 3.0 + 0.3, n  # character's left = +X in the front view
        elif s == -1:
            assert x[idx(n)] < 3.0 - 0.3, n
        else:
            assert abs(x[idx(n)] - 3.0) < 0.6, n
    # The mirror pairs are placed symmetrically on a symmetric head.
    assert abs(x[idx("Mouth_Corner_L")] - 3.0) == pytest.approx(abs(x[idx("Mouth_Corner_R")] - 3.0), abs=0.5)


def test_place_markers_y_up_mesh_looking_along_z():
    v = head_cloud(front="Z")
    p = place_markers(v, front_axis="Z", up_axis="Y")
    y = p[:, 1]
    assert min(y[idx(n)] for n in BROWS) > max(y[idx(n)] for n in MOUTH) + 3.0
    assert np.all(p[:, 2] > 1.0 + 2.0)  # front half: +Z (the centre is at z = +1)
    assert p[idx("Mouth_Corner_L"), 0] > 3.5 and p[idx("Mouth_Corner_R"), 0] < 2.5
    assert p[idx("Brow_L_Out"), 0] > p[idx("Brow_L_In"), 0] > 3.0


def test_place_markers_ignores_the_back_of_a_hollow_head():
    """A front shell and a back shell: every marker lands on the front one."""
    v = head_cloud(8000)
    v = v[np.abs(v[:, 1] + 1.0) > 4.0]  # cut the sides away: two caps a long way apart
    p = place_markers(v)
    assert np.all(p[:, 1] < -5.0)


def test_place_markers_rejects_bad_input():
    with pytest.raises(FaceLBSError, match="unknown marker layout"):
        place_markers(head_cloud(), layout="ALIEN")
    with pytest.raises(FaceLBSError, match="must differ"):
        place_markers(head_cloud(), front_axis="Z", up_axis="-Z")
    with pytest.raises(FaceLBSError, match="at least"):
        place_markers(head_cloud()[:10])


def neutral():
    return place_markers(head_cloud())


def test_performance_shape_and_expressions():
    p0 = neutral()
    size = sample.face_size(p0)
    tr = sample_performance(p0, rate=24.0, seconds=8.0, jitter=0.0)
    assert tr.names == list(FACE_MARKERS_33)
    assert tr.positions.shape == (192, 33, 3) and tr.rate == 24.0
    k = sample.key_frames(24.0, 8.0)
    assert k["neutral"] < k["smile"] < k["surprise"] < k["jaw_open"] < 191
    pos = tr.positions
    np.testing.assert_allclose(pos[0], p0, atol=1e-12)  # starts neutral ...
    np.testing.assert_allclose(pos[-1], p0, atol=1e-12)  # ... and ends there
    d = pos - p0

    def move(frame, name):
        return d[frame, idx(name)] / size

    # Smile: mouth corners up and out (left corner to +X, right to -X), cheeks up.
    s = k["smile"]
    assert move(s, "Mouth_Corner_L")[2] > 0.04 and move(s, "Mouth_Corner_R")[2] > 0.04
    assert move(s, "Mouth_Corner_L")[0] > 0.03 and move(s, "Mouth_Corner_R")[0] < -0.03
    assert move(s, "Cheek_L_Lower")[2] > 0.02
    assert np.abs(move(s, "Brow_L_Mid")).max() < 1e-9
    # Surprise: brows up, jaw slightly down.
    s = k["surprise"]
    assert move(s, "Brow_L_Mid")[2] > 0.04 and move(s, "Brow_R_In")[2] > 0.03
    assert -0.08 < move(s, "Chin_M")[2] < -0.02
    # Jaw open: chin, jaw and lower lip well down; the forehead stays.
    s = k["jaw_open"]
    # The pose is designed to move Chin_M by exactly -0.100 of the face size: a margin, not a strict bound.
    assert move(s, "Chin_M")[2] == pytest.approx(-0.100, abs=0.005)
    assert move(s, "Lip_Lower_M")[2] < -0.08 and move(s, "Jaw_L")[2] < -0.05
    assert np.abs(move(s, "ForeHead_M")).max() < 1e-9
    # Eased: no frame-to-frame jump bigger than a small part of the largest move.
    step = np.abs(np.diff(pos, axis=0)).max()
    assert step < 0.15 * np.abs(d).max()
    # Symmetric about the midline plane of the face.
    assert move(k["smile"], "Mouth_Corner_L")[2] == pytest.approx(move(k["smile"], "Mouth_Corner_R")[2])


def test_performance_is_deterministic_and_jitter_scales_with_the_face():
    p0 = neutral()
    a = sample_performance(p0, seed=3)
    b = sample_performance(p0, seed=3)
    c = sample_performance(p0, seed=4)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert not np.array_equal(a.positions, c.positions)
    clean = sample_performance(p0, jitter=0.0)
    noise = (a.positions - clean.positions) / sample.face_size(p0)
    assert noise.std() == pytest.approx(0.0005, rel=0.05)
    # Twice the face, twice every displacement.
    big = sample_performance(2.0 * p0, jitter=0.0)
    np.testing.assert_allclose(big.positions - 2.0 * p0, 2.0 * (clean.positions - p0), atol=1e-12)


def test_gap_and_head_motion():
    p0 = neutral()
    tr = sample_performance(p0, gap=("Nose_Tip", 10, 5), seconds=2.0)
    nan = np.isnan(tr.positions[..., 0])
    assert nan.sum() == 5 and nan[10:15, idx("Nose_Tip")].all()
    assert np.isnan(tr.positions[10:15, idx("Nose_Tip")]).all()
    # The head turn moves the forehead too (rigidly), which the expressions never do.
    still = sample_performance(p0, jitter=0.0)
    moving = sample_performance(p0, jitter=0.0, head_motion=True)
    fh = np.abs(moving.positions[:, idx("ForeHead_M")] - still.positions[:, idx("ForeHead_M")]).max()
    assert fh > 0.005 * sample.face_size(p0)
    # Rigid: distances between forehead markers are kept in every frame.
    pairs = moving.positions[:, idx("ForeHead_L")] - moving.positions[:, idx("ForeHead_R")]
    np.testing.assert_allclose(
        np.linalg.norm(pairs, axis=1), np.linalg.norm(p0[idx("ForeHead_L")] - p0[idx("ForeHead_R")])
    )
    with pytest.raises(FaceLBSError, match="not one of"):
        sample_performance(p0, gap=(40, 0, 1))
    with pytest.raises(FaceLBSError, match="not one of"):
        sample_performance(p0, gap=("Ear_L", 0, 1))
    with pytest.raises(FaceLBSError, match=r"\(33, 3\)"):
        sample_performance(p0[:30])


def test_write_csv_round_trip(tmp_path):
    from addon.core.track import load_track

    p0 = neutral()
    tr = sample_performance(p0, rate=30.0, seconds=3.0, seed=7, gap=("Mouth_Corner_L", 20, 9))
    path = write_csv(tr, tmp_path / "take.csv")
    with open(path, encoding="utf-8") as fh:
        header = fh.readline().rstrip("\n").split(",")
        first = fh.readline().rstrip("\n").split(",")
    assert header[:5] == ["Frame", "Time (Seconds)", "ForeHead_L_X", "ForeHead_L_Y", "ForeHead_L_Z"]
    assert len(header) == 2 + 99 and first[:2] == ["0", "0.0"]

    back = load_track(path)
    assert back.names == tr.names
    assert back.rate == pytest.approx(30.0)
    assert back.positions.shape == tr.positions.shape
    np.testing.assert_array_equal(np.isnan(back.positions), np.isnan(tr.positions))
    assert np.isnan(back.positions[20:29, idx("Mouth_Corner_L")]).all()
    np.testing.assert_allclose(back.positions, tr.positions, rtol=0, atol=1e-12, equal_nan=True)


def test_write_csv_frame_numbers_and_blank_cells(tmp_path):
    tr = sample_performance(neutral(), rate=24.0, seconds=1.0, gap=(0, 2, 1), first_frame=1)
    path = write_csv(tr, tmp_path / "t.csv")
    rows = open(path, encoding="utf-8").read().splitlines()
    assert len(rows) == 1 + 24
    r3 = rows[3].split(",")
    assert r3[0] == "3" and float(r3[1]) == pytest.approx(2 / 24)
    assert r3[2:5] == ["", "", ""]  # the gap: ForeHead_L on its third frame
    assert all(c != "" for c in rows[2].split(","))
