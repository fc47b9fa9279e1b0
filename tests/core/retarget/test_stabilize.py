"""Neutral pose, rigid fit, stable-marker choice, head stabilization and head motion (no bpy).

The synthetic take: 32 named markers on an ellipsoid face about 15 x 18 cm; the jaw opens
(rotating jaw, chin and lower lip about a hinge), the mouth smiles (corners, cheeks, lips,
nostrils) and the brows rise (brows, lower lids); forehead, temples, nose bridge and nose tip
never move on the skull. Then the whole face turns (up to 25 degrees about every axis, about
a neck pivot) and moves (5 cm) per frame, and some markers have gaps.
"""

from dataclasses import dataclass

import numpy as np
import pytest

from addon.core.errors import FaceLBSError
from addon.core.retarget import stabilize as S

# name: (lateral u, vertical v, extra depth in m); +u is the character's left
LAYOUT = {  # Nose_Tip first: index order alone would pick it before the hinted markers
    "Nose_Tip": (0.00, 0.05, 0.030),
    "ForeHead_L": (0.40, 0.80, 0),
    "ForeHead_M": (0.00, 0.85, 0),
    "ForeHead_R": (-0.40, 0.80, 0),
    "Temple_L": (0.92, 0.45, 0),
    "Temple_R": (-0.92, 0.45, 0),
    "Nose_Bridge": (0.00, 0.40, 0.012),
    "Brow_L_In": (0.20, 0.60, 0),
    "Brow_L_Out": (0.55, 0.58, 0),
    "Brow_R_In": (-0.20, 0.60, 0),
    "Brow_R_Out": (-0.55, 0.58, 0),
    "Eye_L_Lower": (0.35, 0.30, 0),
    "Eye_R_Lower": (-0.35, 0.30, 0),
    "Nose_L": (0.15, 0.00, 0.01),
    "Nose_R": (-0.15, 0.00, 0.01),
    "Cheek_L_Upper": (0.60, 0.10, 0),
    "Cheek_L_Lower": (0.55, -0.25, 0),
    "Cheek_R_Upper": (-0.60, 0.10, 0),
    "Cheek_R_Lower": (-0.55, -0.25, 0),
    "Mouth_Corner_L": (0.30, -0.45, 0),
    "Mouth_Corner_R": (-0.30, -0.45, 0),
    "Lip_Upper_M": (0.00, -0.38, 0),
    "Lip_Upper_L": (0.14, -0.40, 0),
    "Lip_Upper_R": (-0.14, -0.40, 0),
    "Lip_Lower_M": (0.00, -0.58, 0),
    "Lip_Lower_L": (0.14, -0.56, 0),
    "Lip_Lower_R": (-0.14, -0.56, 0),
    "Jaw_L": (0.70, -0.60, 0),
    "Jaw_R": (-0.70, -0.60, 0),
    "Chin_M": (0.00, -0.85, 0),
    "Chin_L": (0.25, -0.80, 0),
    "Chin_R": (-0.25, -0.80, 0),
}
NAMES = list(LAYOUT)
RIGID = ["ForeHead_L", "ForeHead_M", "ForeHead_R", "Temple_L", "Temple_R", "Nose_Bridge", "Nose_Tip"]
HINTED = RIGID[:6]
IDX = {n: i for i, n in enumerate(NAMES)}
RIGID_IDX = [IDX[n] for n in RIGID]
A, B, C = 0.075, 0.09, 0.06  # ellipsoid half width, half height, depth (m)
PIVOT = np.array([0.0, -0.12, -0.08])  # the neck, in face coordinates
N_FRAMES = 240
SHORT = range(150, 154)  # all but 2 stable markers gone: interpolated
LONG = range(200, 220)  # the same for 20 frames: held


def face_neutral():
    u, v, dz = np.array(list(LAYOUT.values())).T
    z = C * np.sqrt(np.clip(1 - u**2 - v**2, 0.04, None)) + dz
    return np.stack([A * u, B * v, z], axis=1)


FACE = face_neutral()
SIZE = S._face_size(FACE)


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def expression(n_frames=N_FRAMES):
    """(F, M, 3) face-coordinate marker positions acting out jaw / smile / brows; frame 0 is neutral."""
    f = np.arange(n_frames)
    jaw = 0.5 * (1 - np.cos(2 * np.pi * f / 120))
    smile = 0.5 * (1 - np.cos(2 * np.pi * f / 80))
    brow = np.sin(np.pi * f / 100) ** 2
    pos = np.repeat(FACE[None], n_frames, axis=0)
    hinge = np.array([0.0, -0.02, -0.05])
    for name, w in [
        ("Jaw_L", 1),
        ("Jaw_R", 1),
        ("Chin_M", 1),
        ("Chin_L", 1),
        ("Chin_R", 1),
        ("Lip_Lower_M", 0.8),
        ("Lip_Lower_L", 0.8),
        ("Lip_Lower_R", 0.8),
        ("Mouth_Corner_L", 0.4),
        ("Mouth_Corner_R", 0.4),
    ]:
        j = IDX[name]
        for k in range(n_frames):
            pos[k, j] = rot_x(np.radians(15) * w * jaw[k]) @ (FACE[j] - hinge) + hinge
    move = {  # per unit of smile / brow: metres
        "Mouth_Corner_L": ([0.008, 0.006, -0.002], 0),
        "Mouth_Corner_R": ([-0.008, 0.006, -0.002], 0),
        "Cheek_L_Upper": ([0.002, 0.005, 0.003], 0),
        "Cheek_R_Upper": ([-0.002, 0.005, 0.003], 0),
        "Cheek_L_Lower": ([0.003, 0.006, 0.002], 0),
        "Cheek_R_Lower": ([-0.003, 0.006, 0.002], 0),
        "Lip_Upper_M": ([0, 0.004, 0.002], 0),
        "Lip_Upper_L": ([0.003, 0.005, 0], 0),
        "Lip_Upper_R": ([-0.003, 0.005, 0], 0),
        "Nose_L": ([0.004, 0.003, 0], 0),
        "Nose_R": ([-0.004, 0.003, 0], 0),
        "Brow_L_In": ([0, 0.010, 0.002], 1),
        "Brow_L_Out": ([0.002, 0.012, 0], 1),
        "Brow_R_In": ([0, 0.010, 0.002], 1),
        "Brow_R_Out": ([-0.002, 0.012, 0], 1),
        "Eye_L_Lower": ([0, 0.005, 0.002], 1),
        "Eye_R_Lower": ([0, 0.005, 0.002], 1),
    }
    for name, (vec, which) in move.items():
        amount = brow if which else smile
        pos[:, IDX[name]] += amount[:, None] * np.array(vec)[None]
    return pos


def head_poses(n_frames=N_FRAMES):
    """(F, 4, 4) face -> capture transforms: turns up to 25 degrees about a neck pivot, 5 cm moves."""
    f = np.arange(n_frames)
    rx = np.radians(25) * np.sin(2 * np.pi * f / 150 + 0.3)
    ry = np.radians(25) * np.sin(2 * np.pi * f / 110 + 1.1)
    rz = np.radians(20) * np.sin(2 * np.pi * f / 170 + 2.0)
    move = np.array([0.2, 1.5, 0.4]) + 0.05 * np.stack(
        [np.sin(2 * np.pi * f / 90), np.cos(2 * np.pi * f / 130), np.sin(2 * np.pi * f / 70 + 0.5)], axis=1
    )
    g = np.zeros((n_frames, 4, 4))
    for k in range(n_frames):
        r = rot_z(rz[k]) @ rot_y(ry[k]) @ rot_x(rx[k])
        g[k, :3, :3] = r
        g[k, :3, 3] = PIVOT - r @ PIVOT + move[k]
    g[:, 3, 3] = 1
    return g


def apply(m, x):
    """Transform(s) m (..., 4, 4) applied to points x (..., M, 3)."""
    return np.einsum("...ab,...mb->...ma", m[..., :3, :3], x) + m[..., None, :3, 3]


def make_take(noise=0.0, seed=0, gaps=True):
    face = expression()
    g = head_poses()
    cap = apply(g, face)
    if noise:
        cap = cap + np.random.default_rng(seed).normal(0, noise, cap.shape)
    if gaps:
        cap[30:40, IDX["Lip_Lower_L"]] = np.nan
        cap[100:105, IDX["Cheek_R_Upper"], 1] = np.nan  # one axis only: still a gap
        cap[50:61, IDX["ForeHead_M"]] = np.nan
        cap[70:76, IDX["Temple_R"]] = np.nan
        for frames in (SHORT, LONG):
            for n in RIGID:
                if n not in ("ForeHead_L", "ForeHead_R"):
                    cap[list(frames), IDX[n]] = np.nan
    return cap, face, g


@pytest.fixture(scope="module")
def take():
    return make_take()


def gap(cap):
    return np.isnan(cap).any(axis=2)


# ---------------------------------------------------------------- neutral pose


def test_neutral_pose_single_frame_and_range_average():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(20, 4, 3))
    np.testing.assert_array_equal(S.neutral_pose(p, 7), p[7])
    p[5, 1] = np.nan
    p[6, 2, 0] = np.nan  # one axis missing: the sample is a gap
    got = S.neutral_pose(p, (4, 8))
    np.testing.assert_allclose(got[0], p[4:9, 0].mean(axis=0), rtol=0, atol=1e-15)
    np.testing.assert_allclose(got[1], p[[4, 6, 7, 8], 1].mean(axis=0), rtol=0, atol=1e-15)
    np.testing.assert_allclose(got[2], p[[4, 5, 7, 8], 2].mean(axis=0), rtol=0, atol=1e-15)
    np.testing.assert_allclose(S.neutral_pose(p, (3, 3)), p[3], rtol=0, atol=0)


def test_neutral_pose_marker_missing_over_range_is_named():
    p = np.ones((30, 3, 3))
    p[10:13, 1] = np.nan
    with pytest.raises(FaceLBSError) as e:
        S.neutral_pose(p, (10, 12), names=["Brow", "Jaw_L", "Chin"], first_frame=100)
    msg = str(e.value)
    assert "Jaw_L" in msg and "frames 110-112" in msg and "Brow" not in msg.split(":")[1]
    assert e.value.marker == "Jaw_L"
    S.neutral_pose(p, (9, 12))  # seen at frame 9: fine
    with pytest.raises(FaceLBSError, match="frame 11"):
        S.neutral_pose(p, 11)


@pytest.mark.parametrize(
    "neutral, text",
    [
        ((5, 2), "empty"),
        ((0, 30), "outside"),
        (-1, "outside"),
        (2.5, "frame or a"),
        ((1, 2, 3), "frame or a"),
        ("abc", "frame or a"),
    ],
)
def test_neutral_pose_bad_ranges(neutral, text):
    with pytest.raises(FaceLBSError, match=text):
        S.neutral_pose(np.zeros((30, 2, 3)), neutral)


# ---------------------------------------------------------------- rigid fit


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_rigid_fit_recovers_rotation_translation_scale():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(9, 3))
    r0, t0 = random_rotation(rng), rng.normal(size=3)
    r, t, s = S.rigid_fit(src, src @ r0.T + t0)
    np.testing.assert_allclose(r, r0, atol=1e-12)
    np.testing.assert_allclose(t, t0, atol=1e-12)
    assert s == 1.0
    r, t, s = S.rigid_fit(src, 2.5 * src @ r0.T + t0, with_scale=True)
    np.testing.assert_allclose(r, r0, atol=1e-12)
    np.testing.assert_allclose(t, t0, atol=1e-12)
    assert s == pytest.approx(2.5, abs=1e-12)


def test_rigid_fit_three_points_nan_rows_and_weights():
    rng = np.random.default_rng(3)
    src = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.02, 0.05, 0], [1, 1, 1], [0.3, -0.2, 0.1]])
    r0, t0 = random_rotation(rng), np.array([0.3, -1.0, 2.0])
    dst = src @ r0.T + t0
    dst[3] = np.nan  # dropped
    dst[4] += 5.0  # an outlier, weight 0
    r, t, _ = S.rigid_fit(src, dst, weights=[1, 2, 0.5, 1, 0])
    np.testing.assert_allclose(r, r0, atol=1e-12)
    np.testing.assert_allclose(t, t0, atol=1e-12)
    # The outlier with weight 1 pulls the fit away: the weights are really used.
    r1, _, _ = S.rigid_fit(src, dst, weights=[1, 2, 0.5, 1, 1])
    assert np.abs(r1 - r0).max() > 1e-3


def test_rigid_fit_reflection_gives_the_best_proper_rotation():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(12, 3)) * [1.0, 0.6, 0.3]
    dst = src * [1, 1, -1]  # a mirror image: no rotation reproduces it
    r, t, _ = S.rigid_fit(src, dst)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)

    def cost(rr):
        a, b = src - src.mean(0), dst - dst.mean(0)
        return float(np.sum((a @ rr.T - b) ** 2))

    best = cost(r)
    # The unconstrained SVD answer would be the mirror itself (det -1, cost 0); the proper rotation costs
    # more than that but no other rotation does better.
    assert best > 0.1
    assert best < min(cost(random_rotation(rng)) for _ in range(2000))
    assert best <= cost(np.eye(3)) + 1e-12 and best <= cost(rot_x(np.pi)) + 1e-12


def test_rigid_fit_degenerate_inputs():
    line = np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2], [-3, -3, -3]])
    with pytest.raises(FaceLBSError, match="line"):
        S.rigid_fit(line, line + 1)
    with pytest.raises(FaceLBSError, match="at least 3"):
        S.rigid_fit(np.eye(3)[:2], np.eye(3)[:2])
    tri = np.eye(3)
    bad = tri.copy()
    bad[1] = np.nan
    with pytest.raises(FaceLBSError, match="at least 3.*got 2"):
        S.rigid_fit(tri, bad)
    with pytest.raises(FaceLBSError, match="line"):
        S.rigid_fit(tri, np.zeros((3, 3)))  # every target the same point
    with pytest.raises(FaceLBSError, match="same shape"):
        S.rigid_fit(np.zeros((4, 3)), np.zeros((4, 2)))
    with pytest.raises(FaceLBSError, match="weights"):
        S.rigid_fit(tri, tri, weights=[1, -1, 1])


# ---------------------------------------------------------------- stable markers


def test_choose_stable_markers_picks_the_rigid_ones(take):
    cap, face, _ = take
    neutral = S.neutral_pose(cap, 0)
    chosen = S.choose_stable_markers(cap, neutral, NAMES)
    assert sorted(chosen) == sorted(RIGID_IDX)  # all 7 rigid markers, nothing that moves
    # Without names no hint or exclusion helps: still only the rigid ones.
    assert set(S.choose_stable_markers(cap, neutral)) <= set(RIGID_IDX)


def test_choose_stable_markers_hints_break_ties_and_counts(take):
    cap, _, _ = take
    neutral = S.neutral_pose(cap, 0)
    # Nose_Tip is as rigid as the rest but has no hinted name: with room for 6 it loses.
    assert sorted(S.choose_stable_markers(cap, neutral, NAMES, min_count=4, max_count=6)) == sorted(
        IDX[n] for n in HINTED
    )
    four = S.choose_stable_markers(cap, neutral, NAMES, min_count=3, max_count=4)
    assert len(four) == 4 and set(four) <= set(IDX[n] for n in HINTED)
    pts = neutral[four]
    assert S._spread(pts, np.full(4, 0.25)) >= 0.2  # well off a line
    for lo, hi in [(2, 4), (5, 4)]:
        with pytest.raises(FaceLBSError, match="min_count"):
            S.choose_stable_markers(cap, neutral, NAMES, min_count=lo, max_count=hi)


def test_choose_stable_markers_never_takes_non_rigid_names():
    face = expression()
    face[:, IDX["Cheek_L_Upper"]] = FACE[IDX["Cheek_L_Upper"]]  # this cheek marker never moves now
    cap = apply(head_poses(), face)
    neutral = cap[0]
    by_motion = S.choose_stable_markers(cap, neutral, None, min_count=8, max_count=8)
    assert sorted(by_motion) == sorted(RIGID_IDX + [IDX["Cheek_L_Upper"]])
    by_name = S.choose_stable_markers(cap, neutral, NAMES, max_count=8)
    assert sorted(by_name) == sorted(RIGID_IDX)
    # min_count is a floor: with only 7 rigid candidates the 8th is the least moving other marker.
    forced = S.choose_stable_markers(cap, neutral, NAMES, min_count=8, max_count=8)
    assert len(forced) == 8 and IDX["Cheek_L_Upper"] not in forced


def test_choose_stable_markers_errors():
    cap = apply(head_poses(), expression())
    names = [f"Jaw_{j}" if j not in RIGID_IDX[:2] else NAMES[j] for j in range(len(NAMES))]
    with pytest.raises(FaceLBSError, match="at least 3 markers that are not on the jaw.*there are 2"):
        S.choose_stable_markers(cap, cap[0], names)
    with pytest.raises(FaceLBSError, match="shape"):
        S.choose_stable_markers(cap, cap[0, :5], NAMES)
    # Only three candidates and they are on a line.
    line = np.zeros((10, 5, 3))
    line[:, :3, 0] = [0.0, 0.05, 0.1]
    line[:, 3:] = np.nan
    neutral = line[0].copy()
    neutral[3:] = np.nan
    with pytest.raises(FaceLBSError, match="line"):
        S.choose_stable_markers(line, neutral, min_count=3)


# ---------------------------------------------------------------- stabilize


def test_stabilize_recovers_expression_and_head_motion(take):
    cap, face, g = take
    neutral = S.neutral_pose(cap, 0)
    stable = S.choose_stable_markers(cap, neutral, NAMES)
    stab = S.stabilize(cap, neutral, stable, names=NAMES)
    # Stabilized = the expression in the neutral frame's head pose (g[0]); NaN where the capture has gaps.
    want = apply(g[0], face)
    good = ~stab.flagged
    assert good.sum() == N_FRAMES - len(SHORT) - len(LONG)
    np.testing.assert_array_equal(np.isnan(stab.positions).any(axis=2), gap(cap))
    err = np.abs(stab.positions[good] - want[good])
    assert np.nanmax(err) < 1e-6 * SIZE
    # ... so the offsets from the neutral are the expression offsets (turned by the neutral head pose).
    d_f = stab.positions - S.neutral_pose(stab.positions, 0)
    want_d = np.einsum("ab,fmb->fma", g[0, :3, :3], face - face[0])
    assert np.nanmax(np.abs(d_f[good] - want_d[good])) < 1e-6 * SIZE
    # The head motion taken out is how the head moved relative to the neutral frame.
    h = S.head_motion(stab)
    true = g @ np.linalg.inv(g[0])[None]
    np.testing.assert_allclose(h[good], true[good], atol=1e-9)
    assert np.nanmax(stab.residual[good]) < 1e-9 * SIZE
    stable_res = stab.marker_residual[stable]
    assert np.all(stable_res < 1e-9 * SIZE)
    assert np.isnan(np.delete(stab.marker_residual, stable)).all()
    # H @ stabilized reproduces the capture.
    seen = ~gap(cap)
    np.testing.assert_allclose(apply(h, stab.positions)[seen], cap[seen], rtol=0, atol=1e-9)


def test_stabilize_dropouts_interpolated_or_held(take):
    cap, face, g = take
    neutral = S.neutral_pose(cap, 0)
    stab = S.stabilize(cap, neutral, RIGID_IDX, names=NAMES, first_frame=1000)
    flagged = np.flatnonzero(stab.flagged)
    np.testing.assert_array_equal(flagged, list(SHORT) + list(LONG))
    np.testing.assert_array_equal(np.flatnonzero(stab.interpolated), list(SHORT))
    np.testing.assert_array_equal(np.flatnonzero(stab.held), list(LONG))
    np.testing.assert_array_equal(stab.n_visible[list(SHORT)], 2)
    # Frames where ForeHead_M or Temple_R were missing still had enough: fitted, not flagged.
    assert not stab.flagged[50:61].any() and not stab.flagged[70:76].any()
    np.testing.assert_array_equal(stab.n_visible[55], 6)
    # Held: exactly the transform of the last good frame.
    for f in LONG:
        np.testing.assert_array_equal(stab.rotations[f], stab.rotations[LONG[0] - 1])
        np.testing.assert_array_equal(stab.translations[f], stab.translations[LONG[0] - 1])
    # Interpolated across 5 frames of a fast head turn (up to 1.5 degrees a frame): within 1% of the face.
    h = S.head_motion(stab)
    true = g @ np.linalg.inv(g[0])[None]
    pts = apply(true[list(SHORT)], apply(g[0], face[list(SHORT)]))
    got = apply(h[list(SHORT)], apply(g[0], face[list(SHORT)]))
    assert np.abs(got - pts).max() < 0.01 * SIZE
    # ... and far better than holding the last good pose would have been.
    hold = apply(np.repeat(true[SHORT[0] - 1][None], len(SHORT), 0), apply(g[0], face[list(SHORT)]))
    assert np.abs(hold - pts).max() > 10 * np.abs(got - pts).max()
    # The residual of the held frames shows the head moving away from the held pose.
    assert np.nanmax(stab.residual[list(LONG)]) > 0.01 * SIZE
    assert np.isfinite(stab.residual).all()  # ForeHead_L/R are seen in every frame
    note = " ".join(stab.warnings)
    assert "24 frames" in note and "interpolated in frames 1150-1153" in note
    assert "held at the nearest earlier good pose in frames 1200-1219" in note


def test_interpolation_is_exact_for_a_steady_turn():
    # A head turning at a constant rate about a fixed axis through the neck, 20 cm from the markers,
    # while sliding along that axis: a screw, which the gap interpolation reproduces exactly.
    n = 40
    axis = np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    pts = FACE[RIGID_IDX]
    pivot = pts.mean(axis=0) + np.array([0.0, -0.15, -0.12])
    cap = np.empty((n, len(pts), 3))
    for f in range(n):
        a = np.radians(2.0) * f
        r = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
        cap[f] = (pts - pivot) @ r.T + pivot + 0.003 * f * axis
    truth = cap.copy()
    cap[10:15, 2:] = np.nan
    stab = S.stabilize(cap, pts, range(len(pts)), max_gap=5)
    np.testing.assert_array_equal(np.flatnonzero(stab.interpolated), range(10, 15))
    got = apply(S.head_motion(stab)[10:15], np.repeat(pts[None], 5, 0))
    np.testing.assert_allclose(got, truth[10:15], rtol=0, atol=1e-12)
    # With max_gap 4 the same gap is held instead.
    stab4 = S.stabilize(cap, pts, range(len(pts)), max_gap=4)
    assert not stab4.interpolated.any() and stab4.held[10:15].all()
    np.testing.assert_array_equal(stab4.rotations[10:15], np.repeat(stab4.rotations[9][None], 5, 0))


def test_leading_dropout_holds_the_first_good_frame():
    cap, face, g = make_take(gaps=False)
    cap = cap.copy()
    cap[:3, RIGID_IDX[2:]] = np.nan
    neutral = S.neutral_pose(cap, 5)
    stab = S.stabilize(cap, neutral, RIGID_IDX)
    np.testing.assert_array_equal(np.flatnonzero(stab.held), [0, 1, 2])
    for f in range(3):
        np.testing.assert_array_equal(stab.rotations[f], stab.rotations[3])


def test_stabilize_with_noise_reports_the_noise_level():
    sigma = 2e-4  # 0.2 mm
    cap, face, g = make_take(noise=sigma, seed=5, gaps=False)
    neutral = apply(g[0], face[0])  # the exact neutral
    stable = S.choose_stable_markers(cap, S.neutral_pose(cap, 0), NAMES)
    assert set(stable) <= set(RIGID_IDX) and len(stable) >= 4
    stab = S.stabilize(cap, neutral, stable)
    k = len(stable)
    # A 6-dof fit to k points with isotropic noise leaves (3k - 6) / k * sigma^2 per point, plus the
    # exact neutral's own noise-free share: the RMS over frames is sigma * sqrt((3k - 6) / k).
    want = sigma * np.sqrt((3 * k - 6) / k)
    got = float(np.sqrt(np.mean(stab.residual**2)))
    assert got == pytest.approx(want, rel=0.08)
    assert np.all(stab.marker_residual[stable] < 2 * sigma)
    # The expression comes out to within a few noise levels.
    err = np.linalg.norm(stab.positions - apply(g[0], face), axis=2)
    assert np.sqrt(np.mean(err**2)) < 3 * sigma
    assert not stab.warnings


def test_stabilize_names_a_stable_marker_that_moves():
    cap, face, g = make_take(gaps=False)
    stable = RIGID_IDX[:5] + [IDX["Brow_L_Out"]]
    stab = S.stabilize(cap, cap[0], stable, names=NAMES)
    assert any("Brow_L_Out" in w and "moving against" in w for w in stab.warnings)
    assert all("ForeHead" not in w for w in stab.warnings)
    assert stab.marker_residual[IDX["Brow_L_Out"]] == np.nanmax(stab.marker_residual)
    # The same set without the brow: nothing to report.
    assert not S.stabilize(cap, cap[0], RIGID_IDX, names=NAMES).warnings


def test_stabilize_errors():
    cap, face, g = make_take(gaps=False)
    neutral = cap[0]
    with pytest.raises(FaceLBSError, match="at least 3"):
        S.stabilize(cap, neutral, RIGID_IDX[:2])
    with pytest.raises(FaceLBSError, match="outside"):
        S.stabilize(cap, neutral, [0, 1, 99])
    with pytest.raises(FaceLBSError, match="twice"):
        S.stabilize(cap, neutral, [0, 1, 1, 2])
    bad = neutral.copy()
    bad[IDX["Temple_L"]] = np.nan
    with pytest.raises(FaceLBSError, match="seen at the neutral") as e:
        S.stabilize(cap, bad, RIGID_IDX, names=NAMES)
    assert e.value.marker == "Temple_L"
    line = [IDX["ForeHead_M"], IDX["Nose_Bridge"], IDX["Nose_Tip"]]  # all on the midline... in x = 0
    flat = neutral.copy()
    flat[line, 2] = flat[line[0], 2]
    flat[line, 0] = 0.0
    flat[line, 1] = [0.0, 0.03, 0.06]
    with pytest.raises(FaceLBSError, match="line"):
        S.stabilize(cap, flat, line)
    gone = cap.copy()
    gone[:, RIGID_IDX[1:]] = np.nan
    with pytest.raises(FaceLBSError, match="no frame"):
        S.stabilize(gone, neutral, RIGID_IDX)
    with pytest.raises(FaceLBSError, match="whole number"):
        S.stabilize(cap, neutral, RIGID_IDX, max_gap=-1)
    with pytest.raises(FaceLBSError, match=r"\(frames, markers, 3\)"):
        S.stabilize(cap[..., :2], neutral[:, :2], RIGID_IDX)


def test_head_motion_in_mesh_space(take):
    cap, face, g = take
    stab = S.stabilize(cap, cap[0], RIGID_IDX)
    h = S.head_motion(stab)
    rng = np.random.default_rng(6)

    @dataclass
    class Sim:  # align.Similarity's fields (x -> s R x + t)
        s: float
        R: np.ndarray
        t: np.ndarray

    sim = Sim(3.0, random_rotation(rng), np.array([0.1, -0.2, 0.5]))
    sm = np.eye(4)
    sm[:3, :3] = sim.s * sim.R
    sm[:3, 3] = sim.t
    hm = S.head_motion(stab, to_mesh=sim)
    np.testing.assert_allclose(hm, S.head_motion(stab, to_mesh=sm), atol=0)
    # Moving a point in mesh space = moving its capture point and mapping that to the mesh.
    x = stab.positions[:, :5]
    y_neutral = apply(sm, x)
    np.testing.assert_allclose(apply(hm, y_neutral), apply(sm, apply(h, x)), atol=1e-9)
    # Rigid in mesh space too: the rotation part stays a rotation, the scale cancels out.
    r = hm[:, :3, :3]
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(hm[0], np.eye(4), atol=1e-12)
    with pytest.raises(FaceLBSError, match="4x4"):
        S.head_motion(stab, to_mesh=np.eye(3))


def test_real_capture_stable_set_and_residual(shared_data):
    from addon.core.track import load_track

    tr = load_track(shared_data / "face_mocap" / "AnimFace_EyebrowsMoCap_41markers_60Hz.csv")
    p = tr.positions  # centimetres
    neutral = S.neutral_pose(p, (0, 9))
    stable = S.choose_stable_markers(p, neutral, tr.names)
    picked = [tr.names[k] for k in stable]
    assert not any(S.NON_RIGID_NAMES.search(n) for n in picked)
    # An eyebrow take: the forehead skin moves with the brows, the nose does not.
    assert "NoseTop" in picked and not any("brow" in n.lower() for n in picked)
    stab = S.stabilize(p, neutral, stable, names=tr.names)
    assert not stab.flagged.any()
    # Skin slides a little over the skull: well under a millimetre RMS.
    assert 0.01 < np.median(stab.residual) < 0.1
    # Stabilizing makes the stable markers hold still much better than the raw capture.
    raw = np.linalg.norm(p[:, stable] - neutral[stable], axis=2)
    assert np.sqrt(np.mean(raw**2)) > 5 * np.sqrt(np.mean(stab.residual**2))
