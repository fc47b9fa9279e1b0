"""The jaw: four LBS channels whose mix is exactly a rigid motion, its fit to the chin markers, which rigid
parts of a head ride on it (the lower row of the mouth), which markers measure it, and the misfit that
tells a rigid part from a bent one."""

from __future__ import annotations

import numpy as np

from addon.core.deform import jaw
from addon.core.deform.parts import JAW, ON_SKIN, RIGID, SKIN, Part, clustered


def rotation(axis, angle):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def test_the_four_channels_mix_to_the_rigid_motion_exactly():
    rng = np.random.default_rng(3)
    verts = rng.normal(size=(200, 3)) * 2 + [0, -4, 8]
    member = np.zeros(200)
    member[:150] = 1.0
    rot = np.stack([rotation([1, 0.2, 0.1], a) for a in (0.0, 0.2, 0.45)])  # up to a 26 degree opening
    t = np.array([[0, 0, 0], [0.1, -0.5, 0.2], [0.3, -1.2, -0.4]])
    centre = jaw.jaw_centre(verts, member)
    assert np.allclose(centre, verts[:150].mean(axis=0))
    off = jaw.jaw_offsets(rot, t, centre)
    w = jaw.jaw_weights(verts, member, centre)
    assert off.shape == (3, 4, 3) and w.shape == (200, 4)
    moved = verts[None] + np.einsum("nk,fka->fna", w, off)  # v + sum_k w_k dF_k, the bake's mix
    want = np.einsum("fab,nb->fna", rot, verts) + t[:, None]
    assert np.abs(moved[:, :150] - want[:, :150]).max() < 1e-12
    assert np.array_equal(moved[:, 150:], np.broadcast_to(verts[150:], (3, 50, 3)))  # not on the jaw
    assert jaw.rigid_misfit(verts[:150], moved[:, :150]).max() < 1e-12
    # Six first-order keys (a move and an infinitesimal rotation) bend the part by about angle^2 / 2 of its
    # radius: at the 26 degree opening 3 % of its size, where the 0.5 % goal allows none.
    axis = np.array([1, 0.2, 0.1]) / np.linalg.norm([1, 0.2, 0.1])
    first = verts[:150] + 0.45 * np.cross(axis, verts[:150] - centre) + off[2, 3]
    assert 0.02 < jaw.rigid_misfit(verts[:150], first[None])[0] < 0.1  # measured: 0.031


def test_the_fit_finds_the_motion_of_the_chin_markers():
    rng = np.random.default_rng(5)
    chin = rng.normal(size=(5, 3)) + [0, -7, 8]
    rot = np.stack([rotation([1, 0, 0], a) for a in np.linspace(0, 0.4, 6)])
    t = np.linspace([0, 0, 0], [0.2, -0.3, 0.1], 6)
    moved = np.einsum("fab,kb->fka", rot, chin) + t[:, None]
    r, tt = jaw.jaw_motion(chin, moved)
    assert np.abs(r - rot).max() < 1e-9 and np.abs(tt - t).max() < 1e-9
    # Two markers cannot give a rotation: the mean move.
    r2, t2 = jaw.jaw_motion(chin[:2], moved[:, :2])
    assert np.array_equal(r2, np.broadcast_to(np.eye(3), (6, 3, 3)))
    assert np.allclose(t2, (moved[:, :2] - chin[:2]).mean(axis=1))


def test_a_bent_part_has_a_misfit():
    rng = np.random.default_rng(7)
    part = rng.uniform(-1, 1, size=(100, 3))
    bent = part.copy()
    bent[:, 1] += 0.1 * part[:, 0] ** 2  # a sag of 0.1 over a part 3.5 across
    got = jaw.rigid_misfit(part, np.stack([part, bent]))
    assert got[0] < 1e-12 and 0.005 < got[1] < 0.05


def box(centre, size=0.5, n=20, rng=None):
    rng = rng or np.random.default_rng(0)
    return np.asarray(centre, dtype=np.float64) + rng.uniform(-size / 2, size / 2, size=(n, 3))


def head():
    """A face sheet (skin) with eyes above, two rows of teeth and a tongue below, Y up: (verts, parts, fp)."""
    rng = np.random.default_rng(1)
    skin = np.column_stack([rng.uniform(-6, 6, 400), rng.uniform(-9, 10, 400), np.full(400, 10.0)])
    pieces = {"eye L": (3, 3.6, 8), "eye R": (-3, 3.6, 8), "top 1": (1, -2.1, 9), "top 2": (-1, -2.3, 9),
              "low 1": (1, -4.0, 9), "low 2": (-1, -4.2, 9), "tongue": (0, -3.5, 7)}  # fmt: skip
    verts = [skin]
    parts = [Part("skin", SKIN, np.arange(400), 0.0, "")]
    for name, c in pieces.items():
        vi = np.arange(sum(len(v) for v in verts), sum(len(v) for v in verts) + 20)
        verts.append(box(c, rng=rng))
        parts.append(Part(name, RIGID, vi, 0.0, "a closed volume"))
    fp = np.array([[0, 10, 10], [3, 6, 10], [0, 0, 10], [0, -2, 10], [0, -5.5, 10], [0, -8, 10], [3, -7, 10]])
    return np.concatenate(verts), parts, fp


def test_the_lower_row_of_the_mouth_rides_on_the_jaw():
    verts, parts, fp = head()
    got = {p.name: p.kind for p in jaw.split_jaw(parts, verts, fp, [0, 1, 0])}
    assert got == {"skin": SKIN, "eye L": RIGID, "eye R": RIGID, "top 1": RIGID, "top 2": RIGID,
                   "low 1": JAW, "low 2": JAW, "tongue": JAW}  # fmt: skip
    # The same head lying down (Z up in its mesh): the same split along its up.
    turn = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])
    verts2, parts2, fp2 = head()
    got2 = {p.name: p.kind for p in jaw.split_jaw(parts2, verts2 @ turn.T, fp2 @ turn.T, turn @ [0, 1, 0])}
    assert got2 == got


def test_a_mouth_of_one_row_rides_on_the_jaw_whole():
    """No gap as wide as GAP of the face size between the mouth's parts: all of them ride on the jaw (a
    mouth of the upper row alone would too: the parts list is where to say otherwise)."""
    verts, parts, fp = head()
    parts = [p for p in parts if not p.name.startswith("top")]
    tongue = next(p for p in parts if p.name == "tongue")
    verts[tongue.vertices, 1] += -4.1 - verts[tongue.vertices, 1].mean()
    got = {p.name: p.kind for p in jaw.split_jaw(parts, verts, fp, [0, 1, 0])}
    assert got["low 1"] == got["low 2"] == got["tongue"] == JAW and got["eye L"] == RIGID
    # The upper row alone, named so: it stays with the head.
    verts, parts, fp = head()
    parts = [p for p in parts if not p.name.startswith("low") and p.name != "tongue"]
    parts[3].name, parts[4].name = "UpperTeeth_1", "part 5"
    got = {p.name: p.kind for p in jaw.split_jaw(parts, verts, fp, [0, 1, 0])}
    assert got == {"skin": SKIN, "eye L": RIGID, "eye R": RIGID, "UpperTeeth_1": RIGID, "part 5": JAW}


def test_the_markers_of_the_jaw():
    names = ["ForeHead", "Mouth_Up", "Mouth_Down", "Chin", "Chin_L1", "Jaw_R", "Nose"]
    fp = np.array([[0, 10, 0], [0, -2, 0], [0, -5, 0], [0, -8, 0], [2, -7.5, 0], [-5, -5, 0], [0, 1, 0.0]])
    assert list(jaw.jaw_markers(names, fp, [0, 1, 0])) == [3, 4, 5]
    # Without telling names: the lowest fifth of the feature points' height (-8 .. 10: below -4.4).
    anon = [f"m{i}" for i in range(7)]
    assert list(jaw.jaw_markers(anon, fp, [0, 1, 0])) == [2, 3, 4, 5]
    assert list(jaw.jaw_markers(anon, fp[:, [0, 2, 1]], [0, 0, 1])) == [2, 3, 4, 5]


def test_rigid_parts_are_not_clustered():
    parts = [Part("s", SKIN, np.arange(5), 0, ""), Part("l", ON_SKIN, np.arange(5, 7), 0, ""),
             Part("t", RIGID, np.arange(7, 9), 0, ""), Part("j", JAW, np.arange(9, 10), 0, "")]  # fmt: skip
    assert list(np.flatnonzero(clustered(10, parts))) == [0, 1, 2, 3, 4, 5, 6]
    assert list(np.flatnonzero(clustered(10, parts, bound=True))) == [0, 1, 2, 3, 4]
    mask = np.ones(10, bool)
    mask[0] = False
    assert list(np.flatnonzero(clustered(10, parts, mask))) == [1, 2, 3, 4, 5, 6]
    assert clustered(5, parts[:1]) is None  # nothing to leave out: the clusters as before


def test_the_markers_share_of_the_jaw_goes_by_height():
    # Heights 0 (the jaw markers, lowest) ... 10: full share at the jaw markers' mean height and below,
    # none from RAMP of the height above it, smooth between.
    fp = np.stack([np.zeros(6), [0.0, 1.0, 2.0, 3.5, 6.0, 10.0], np.zeros(6)], axis=1)
    share = jaw.marker_shares(fp, [0, 1], up=[0, 1, 0])
    low, top = 0.5, 0.5 + jaw.RAMP * 10.0
    assert share[0] == 1.0 and share[-1] == 0.0 and share[4] == 0.0
    assert np.all(np.diff(share) <= 0) and 0 < share[3] < 1
    s = (top - 2.0) / (top - low)
    assert share[2] == np.clip(s * s * (3 - 2 * s), 0, 1)
    assert not jaw.marker_shares(fp, [], up=[0, 1, 0]).any()


def test_the_skin_share_and_the_residual_land_the_markers_exactly():
    # A face-like sheet with a jaw: the skin moves by its share of the jaw's motion plus the markers'
    # weights times what is left of their motion; every feature point lands exactly on its marker, and a
    # skin whose markers all ride on the jaw rigidly moves rigidly where the share is 1.
    from addon.core.deform import weights

    k = 31
    u = np.linspace(-1.0, 1.0, k)
    x, y = np.meshgrid(u, u)
    verts = np.stack([x.ravel(), y.ravel(), 0.2 * np.cos(x.ravel())], axis=1)
    q = np.arange(k * k).reshape(k, k)
    edges = np.concatenate([np.stack([q[:, :-1].ravel(), q[:, 1:].ravel()], 1),
                            np.stack([q[:-1].ravel(), q[1:].ravel()], 1)])  # fmt: skip
    mk = np.array([q[r, c] for r in (3, 9, 15, 21, 27) for c in (3, 9, 15, 21, 27)])
    cw = weights.build_clusters(verts, verts[mk], falloff="SMOOTH", method="GEODESIC", edges=edges)
    up = np.array([0.0, 1.0, 0.0])
    low = np.flatnonzero(verts[mk, 1] < -0.5)  # the two lowest rows measure the jaw
    share = jaw.skin_share(cw.field, verts[mk], low, up)
    assert share.min() >= 0 and share.max() <= 1
    np.testing.assert_allclose(share[mk], jaw.marker_shares(verts[mk], low, up), atol=1e-12)
    assert share[q[0, 15]] > 0.9 and share[q[30, 15]] == 0.0  # under the chin, the forehead
    rot = np.stack([rotation([1, 0, 0], a) for a in (0.1, 0.3)])
    t = np.array([[0.0, -0.05, 0.02], [0.0, -0.2, 0.05]])
    centre = jaw.jaw_centre(verts, share)
    off = jaw.jaw_offsets(rot, t, centre)
    rigid = np.einsum("fab,nb->fna", rot, verts) + t[:, None] - verts  # the jaw's motion everywhere
    dF = share[mk][None, :, None] * rigid[:, mk] + np.random.default_rng(2).normal(size=(2, len(mk), 3)) * 0.01
    residual = jaw.residual_offsets(dF, off, verts[mk], share[mk], centre)
    on_jaw = np.einsum("nk,fka->fna", jaw.jaw_weights(verts, share, centre), off)
    moved = np.einsum("nm,fma->fna", cw.full, residual) + on_jaw
    np.testing.assert_allclose(moved[:, mk], dF, atol=1e-12)
    # No noise, every marker fully on the jaw: the share-1 skin moves rigidly.
    dF1 = rigid[:, mk]
    ones = np.ones(len(mk))
    res1 = jaw.residual_offsets(dF1, off, verts[mk], ones, centre)
    full = np.ones(len(verts))
    on_jaw1 = np.einsum("nk,fka->fna", jaw.jaw_weights(verts, full, centre), off)
    moved1 = np.einsum("nm,fma->fna", cw.full, res1) + on_jaw1
    np.testing.assert_allclose(moved1, rigid, atol=1e-9)
    np.testing.assert_allclose(np.abs(res1).max(), 0.0, atol=1e-12)
