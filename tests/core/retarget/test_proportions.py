"""Retargeting marker offsets from the actor to the character (no bpy)."""

import warnings

import numpy as np
import pytest

from addon.core.errors import FaceLBSError
from addon.core.retarget import proportions as RT

# An actor's neutral markers (metres, capture space): a 15 x 18 cm face, with a compact mouth.
LAYOUT = {
    "ForeHead_L": (0.40, 0.80),
    "ForeHead_M": (0.00, 0.85),
    "ForeHead_R": (-0.40, 0.80),
    "Temple_L": (0.92, 0.45),
    "Temple_R": (-0.92, 0.45),
    "Nose_Bridge": (0.00, 0.40),
    "Nose_Tip": (0.00, 0.05),
    "Brow_L": (0.35, 0.60),
    "Brow_R": (-0.35, 0.60),
    "Eye_L": (0.35, 0.30),
    "Eye_R": (-0.35, 0.30),
    "Cheek_L": (0.60, 0.00),
    "Cheek_R": (-0.60, 0.00),
    "Mouth_Corner_L": (0.30, -0.45),
    "Mouth_Corner_R": (-0.30, -0.45),
    "Lip_Upper_M": (0.00, -0.38),
    "Lip_Upper_L": (0.14, -0.40),
    "Lip_Upper_R": (-0.14, -0.40),
    "Lip_Lower_M": (0.00, -0.55),
    "Lip_Lower_L": (0.14, -0.53),
    "Lip_Lower_R": (-0.14, -0.53),
    "Jaw_L": (0.75, -0.70),
    "Jaw_R": (-0.75, -0.70),
    "Chin_M": (0.00, -0.95),
}
NAMES = list(LAYOUT)
MOUTH = [i for i, n in enumerate(NAMES) if n.startswith(("Mouth", "Lip"))]


def actor_neutral():
    u, v = np.array(list(LAYOUT.values())).T
    z = 0.06 * np.sqrt(np.clip(1 - u**2 - v**2, 0.04, None))
    return np.stack([0.075 * u, 0.09 * v, z], axis=1) + np.array([0.1, 1.6, 0.3])


def rotation(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


S_SIM = 12.5  # metres -> a character in decimetre-ish units
R_SIM = rotation([0.2, 1.0, -0.4], 1.1)
T_SIM = np.array([3.0, -2.0, 0.5])
CAP = actor_neutral()


def to_mesh(x):
    return S_SIM * x @ R_SIM.T + T_SIM


def offsets(n_frames=30, seed=0):
    d = np.random.default_rng(seed).normal(0, 0.004, (n_frames, len(NAMES), 3))
    d[3:7, 5] = np.nan
    d[10, 8, 1] = np.nan
    return d


def knn_mouth_only(k):
    """Markers whose k nearest actor neighbours are all mouth markers (and which are mouth markers)."""
    d = np.linalg.norm(CAP[:, None] - CAP[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    nn = np.argsort(d, axis=1)[:, :k]
    inside = np.isin(nn, MOUTH).all(axis=1) & np.isin(np.arange(len(NAMES)), MOUTH)
    outside = ~np.isin(nn, MOUTH).any(axis=1) & ~np.isin(np.arange(len(NAMES)), MOUTH)
    return np.flatnonzero(inside), np.flatnonzero(outside)


# ---------------------------------------------------------------- similarity, gains


def test_offsets_turn_and_scale_with_the_similarity_translation_ignored():
    d = offsets()
    got = RT.retarget_offsets(d, S_SIM, R_SIM)
    want = S_SIM * np.einsum("ab,fmb->fma", R_SIM, d)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(np.isnan(got).any(axis=2), np.isnan(d).any(axis=2))
    # Exactly the motion of the mapped positions: (sR(n + d) + t) - (sR n + t).
    moved = to_mesh(CAP[None] + d) - to_mesh(CAP)[None]
    np.testing.assert_allclose(got, moved, rtol=0, atol=1e-12)
    # Length grows by s, angles between offsets are kept.
    a, b = d[0, 0], d[0, 1]
    ga, gb = got[0, 0], got[0, 1]
    assert np.linalg.norm(ga) == pytest.approx(S_SIM * np.linalg.norm(a), rel=1e-12)
    assert ga @ gb == pytest.approx(S_SIM**2 * (a @ b), rel=1e-10)
    # One frame (markers, 3) works too.
    np.testing.assert_allclose(RT.retarget_offsets(d[0], S_SIM, R_SIM), want[0], rtol=0, atol=1e-15)


def test_global_and_per_marker_gains():
    d = offsets()
    base = RT.retarget_offsets(d, S_SIM, R_SIM)
    np.testing.assert_allclose(RT.retarget_offsets(d, S_SIM, R_SIM, gain=0.5), 0.5 * base, rtol=1e-15)
    g = np.linspace(0.0, 2.0, len(NAMES))
    np.testing.assert_allclose(
        RT.retarget_offsets(d, S_SIM, R_SIM, gain=2.0, marker_gains=g), 2.0 * g[None, :, None] * base, rtol=1e-15
    )
    by_name = RT.retarget_offsets(d, S_SIM, R_SIM, marker_gains={"Jaw_L": 1.5, "Brow_R": 0.0}, names=NAMES)
    want = base.copy()
    want[:, NAMES.index("Jaw_L")] *= 1.5
    want[:, NAMES.index("Brow_R")] *= 0.0
    np.testing.assert_allclose(by_name, want, rtol=1e-15)
    np.testing.assert_array_equal(by_name[:, NAMES.index("Brow_R")][np.isfinite(d[:, 8]).all(axis=1)], 0.0)


def test_gain_and_similarity_errors():
    d = offsets()
    with pytest.raises(FaceLBSError, match="Jaw_L"):  # a close match is suggested
        RT.retarget_offsets(d, S_SIM, R_SIM, marker_gains={"jaw_l": 2}, names=NAMES)
    with pytest.raises(FaceLBSError, match="need the marker names"):
        RT.retarget_offsets(d, S_SIM, R_SIM, marker_gains={"Jaw_L": 2})
    with pytest.raises(FaceLBSError, match="3 per-marker gains for 24 markers"):
        RT.retarget_offsets(d, S_SIM, R_SIM, marker_gains=[1, 2, 3])
    with pytest.raises(FaceLBSError, match=">= 0") as e:
        RT.retarget_offsets(d, S_SIM, R_SIM, marker_gains={"Chin_M": -1}, names=NAMES)
    assert e.value.marker == "Chin_M"
    with pytest.raises(FaceLBSError, match="must be a number"):
        RT.retarget_offsets(d, S_SIM, R_SIM, marker_gains={"Chin_M": "x"}, names=NAMES)
    with pytest.raises(FaceLBSError, match="positive"):
        RT.retarget_offsets(d, 0.0, R_SIM)
    with pytest.raises(FaceLBSError, match="not a rotation"):
        RT.retarget_offsets(d, 1.0, R_SIM * [1, 1, -1])  # a mirror
    with pytest.raises(FaceLBSError, match="not a rotation"):
        RT.retarget_offsets(d, 1.0, 2 * R_SIM)
    with pytest.raises(FaceLBSError, match="3x3"):
        RT.retarget_offsets(d, 1.0, np.eye(4))
    with pytest.raises(FaceLBSError, match="finite"):
        RT.retarget_offsets(d, 1.0, R_SIM, gain=np.inf)
    with pytest.raises(FaceLBSError, match=r"\(frames, markers, 3\)"):
        RT.retarget_offsets(d[..., :2], 1.0, R_SIM)


# ---------------------------------------------------------------- local proportions


def test_local_scale_is_one_for_the_actor_itself():
    mesh = to_mesh(CAP)
    notes = []
    r = RT.local_scale_ratios(CAP, mesh, S_SIM, names=NAMES, notes=notes)
    np.testing.assert_allclose(r, 1.0, rtol=0, atol=1e-12)
    assert notes == []
    d = offsets()
    np.testing.assert_allclose(
        RT.retarget_offsets(d, S_SIM, R_SIM, local_scale=True, capture_neutral=CAP, mesh_points=mesh),
        RT.retarget_offsets(d, S_SIM, R_SIM),
        rtol=1e-13,
        atol=0,
    )


def test_local_scale_follows_a_bigger_mouth():
    k = 4
    inside, outside = knn_mouth_only(k)
    assert {NAMES[i] for i in inside} >= {"Lip_Upper_M", "Lip_Lower_M", "Lip_Upper_L", "Lip_Lower_R"}
    assert {NAMES[i] for i in outside} >= {"ForeHead_M", "Temple_L", "Brow_R", "Nose_Bridge"}
    mesh = to_mesh(CAP)
    centre = mesh[MOUTH].mean(axis=0)
    mesh[MOUTH] = centre + 1.6 * (mesh[MOUTH] - centre)  # the character's mouth is 1.6 x the actor's
    r = RT.local_scale_ratios(CAP, mesh, S_SIM, k_neighbours=k)
    np.testing.assert_allclose(r[inside], 1.6, rtol=1e-12)
    np.testing.assert_allclose(r[outside], 1.0, rtol=1e-12)
    mixed = np.setdiff1d(np.arange(len(NAMES)), np.concatenate([inside, outside]))
    assert len(mixed) and np.all(r[mixed] != 1.0) and np.all((r[mixed] > 0.5) & (r[mixed] < 3.0))
    d = offsets()
    got = RT.retarget_offsets(
        d, S_SIM, R_SIM, gain=0.8, local_scale=True, capture_neutral=CAP, mesh_points=mesh, k_neighbours=k
    )
    np.testing.assert_allclose(got, 0.8 * r[None, :, None] * RT.retarget_offsets(d, S_SIM, R_SIM), rtol=1e-14)
    lip = NAMES.index("Lip_Lower_M")
    f = 0
    assert np.linalg.norm(got[f, lip]) == pytest.approx(0.8 * 1.6 * S_SIM * np.linalg.norm(d[f, lip]), rel=1e-12)


def test_local_scale_a_whole_bigger_character():
    # The similarity was fitted too small by 1.3: every ratio says so.
    mesh = to_mesh(CAP)
    r = RT.local_scale_ratios(CAP, mesh, S_SIM / 1.3, k_neighbours=3)
    np.testing.assert_allclose(r, 1.3, rtol=1e-12)


def test_local_scale_clamps_and_reports():
    mesh = to_mesh(CAP)
    j = NAMES.index("Chin_M")
    mesh[j] = to_mesh(CAP[j] + np.array([0.0, -2.0, 0.0]))  # its feature point is 2 m off
    notes = []
    r = RT.local_scale_ratios(CAP, mesh, S_SIM, names=NAMES, notes=notes)
    assert r[j] == 4.0
    assert len(notes) == 1 and "Chin_M" in notes[0] and "clamped to 0.25..4" in notes[0]
    # Python warnings when no notes list is given.
    with pytest.warns(UserWarning, match="Chin_M"):
        RT.retarget_offsets(
            offsets(), S_SIM, R_SIM, names=NAMES, local_scale=True, capture_neutral=CAP, mesh_points=mesh
        )
    tiny = to_mesh(CAP)
    tiny[MOUTH] = tiny[MOUTH].mean(axis=0) + 0.01 * (tiny[MOUTH] - tiny[MOUTH].mean(axis=0))
    notes = []
    r = RT.local_scale_ratios(CAP, tiny, S_SIM, names=NAMES, notes=notes)
    inside, _ = knn_mouth_only(4)
    np.testing.assert_array_equal(r[inside], 0.25)


def test_local_scale_missing_markers_keep_one():
    cap = CAP.copy()
    cap[NAMES.index("Brow_L")] = np.nan
    mesh = to_mesh(CAP)
    notes = []
    r = RT.local_scale_ratios(cap, mesh, S_SIM, names=NAMES, notes=notes)
    np.testing.assert_allclose(r, 1.0, rtol=0, atol=1e-12)
    assert any("Brow_L" in n and "missing" in n for n in notes)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        RT.retarget_offsets(
            offsets(), S_SIM, R_SIM, local_scale=True, capture_neutral=cap, mesh_points=mesh, notes=[]
        )  # notes given: no Python warning


def test_local_scale_errors():
    d = offsets()
    with pytest.raises(FaceLBSError, match="needs the capture neutral"):
        RT.retarget_offsets(d, S_SIM, R_SIM, local_scale=True, capture_neutral=CAP)
    with pytest.raises(FaceLBSError, match="24 neutral markers"):
        RT.retarget_offsets(d, S_SIM, R_SIM, local_scale=True, capture_neutral=CAP[:5], mesh_points=CAP[:5])
    with pytest.raises(FaceLBSError, match="whole number"):
        RT.local_scale_ratios(CAP, CAP, 1.0, k_neighbours=0)
    with pytest.raises(FaceLBSError, match="at least 2"):
        RT.local_scale_ratios(CAP[:1], CAP[:1], 1.0)
    # More neighbours than markers: all the others are used.
    r = RT.local_scale_ratios(CAP[:3], 2 * CAP[:3], 1.0, k_neighbours=10)
    np.testing.assert_allclose(r, 2.0, rtol=1e-12)
