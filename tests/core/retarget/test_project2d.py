"""2D (image) tracks onto the face: front plane, 2D similarities, stabilization, depth from the surface.

The ground truth is a 3D take of markers sliding ON a synthetic curved face
(a triangulated half-ellipsoid bump), projected orthographically onto the front
plane and scaled, rotated and shifted into "pixels" -- so every number the
lift should recover is known exactly.
"""

import math

import numpy as np
import pytest

from addon.core import FaceLBSError
from addon.core.deform import meshgeom
from addon.core.retarget import project2d as P
from addon.core.track import Track

# ---------------------------------------------------------------- the synthetic face

A, B, C = 1.0, 1.3, 0.6  # half width, half height, depth of the bump (mesh units)
NX, NZ = 41, 53  # grid vertices
ORIGIN = np.array([0.3, -0.2, 1.5])  # the face is not at the origin


def _height(x, z):
    """Depth in front of the plate: a half ellipsoid, 0 outside it."""
    return C * np.sqrt(np.clip(1.0 - (x / A) ** 2 - (z / B) ** 2, 0.0, None))


XS = np.linspace(-A, A, NX)
ZS = np.linspace(-B, B, NZ)


def face_mesh():
    """(verts, tris) of the face looking along -Y (Blender's front view), up +Z."""
    gx, gz = np.meshgrid(XS, ZS, indexing="ij")  # (NX, NZ)
    verts = np.stack([gx, -_height(gx, gz), gz], -1).reshape(-1, 3) + ORIGIN
    i, j = np.meshgrid(np.arange(NX - 1), np.arange(NZ - 1), indexing="ij")
    v00 = (i * NZ + j).ravel()
    v10, v01, v11 = v00 + NZ, v00 + 1, v00 + NZ + 1
    tris = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    return verts, tris


def surface_y(x, z):
    """The mesh's own (piecewise linear) surface at (x, z) in face coordinates: what a marker ON it has."""
    fx = (np.asarray(x) + A) / (2 * A) * (NX - 1)
    fz = (np.asarray(z) + B) / (2 * B) * (NZ - 1)
    i = np.clip(np.floor(fx).astype(int), 0, NX - 2)
    j = np.clip(np.floor(fz).astype(int), 0, NZ - 2)
    s, t = fx - i, fz - j
    h = _height(XS[:, None], ZS[None, :])
    h00, h10, h01, h11 = h[i, j], h[i + 1, j], h[i, j + 1], h[i + 1, j + 1]
    # The same split as face_mesh's triangles: (00, 10, 11) below the diagonal, (00, 11, 01) above.
    lower = h00 + s * (h10 - h00) + t * (h11 - h10)
    upper = h00 + t * (h01 - h00) + s * (h11 - h01)
    return -np.where(s >= t, lower, upper)


def grid_point(ix, iz):
    return XS[ix], ZS[iz]


# Neutral positions on grid vertices (so the feature points are mesh vertices),
# the first four are "stable" (forehead, nose bridge: they do not move).
NEUTRAL_GRID = [
    (14, 44),
    (20, 46),
    (26, 44),
    (20, 36),  # stable
    (22, 26),
    (12, 14),
    (28, 14),
    (20, 10),  # moving
    (22, 30),
]  # slides across the cheek
STABLE = [0, 1, 2, 3]
SLIDER = 8
F = 60


def take_3d():
    """(F, M, 3) true marker positions on the surface, mesh space; frame 0 is the neutral."""
    n0 = np.array([grid_point(ix, iz) for ix, iz in NEUTRAL_GRID])  # (M, 2) face (x, z)
    t = np.linspace(0.0, 1.0, F)
    amp = np.zeros((len(n0), 2))
    amp[4:8] = [[0.05, 0.12], [-0.08, -0.06], [0.09, -0.07], [0.0, -0.2]]
    wave = np.sin(2 * math.pi * t)[:, None, None] ** 2
    xz = n0[None] + wave * amp[None]
    # The slider travels from near the nose out over the cheek: depth changes a lot on the way.
    xz[:, SLIDER, 0] = n0[SLIDER, 0] + 0.75 * np.sin(0.5 * math.pi * t) ** 2
    y = surface_y(xz[..., 0], xz[..., 1])
    pos = np.stack([xz[..., 0], y, xz[..., 1]], -1) + ORIGIN
    return pos


PX_S, PX_ANGLE, PX_T, HEIGHT = 412.5, 0.23, np.array([960.0, 515.0]), 1080.0


def to_pixels(pos3d, y_down=False):
    """Orthographic front view (x -> right, z -> up) into pixels."""
    uv = pos3d[..., [0, 2]]
    c, s = math.cos(PX_ANGLE), math.sin(PX_ANGLE)
    R = np.array([[c, -s], [s, c]])
    px = PX_S * uv @ R.T + PX_T
    if y_down:
        px[..., 1] = HEIGHT - px[..., 1]
    return px


def rel_err(a, b):
    scale = float(np.abs(b).max())
    return float(np.nanmax(np.abs(a - b))) / scale


def rotate_to_y_up(p):
    """Blender front view (look -Y, up Z) -> OBJ convention (look +Z, up Y): (x, y, z) -> (x, z, -y)."""
    p = np.asarray(p, dtype=np.float64)
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], -1)


@pytest.fixture
def ray_cast():
    # SURFACE depth casts rays with meshgeom.ray_cast (its own tests live in test_meshgeom.py).
    return meshgeom.ray_cast


# ---------------------------------------------------------------- front plane


def test_front_basis_blender_front_view():
    u, v, w = P.front_basis("-Y")
    # Image right is the character's left (+X), up is +Z, the camera sits at -Y looking along +Y = -w.
    assert np.allclose(u, [1, 0, 0]) and np.allclose(v, [0, 0, 1]) and np.allclose(w, [0, -1, 0])


@pytest.mark.parametrize("axis", ["X", "-X", "Y", "-Y", "Z", "-Z"])
def test_front_basis_right_handed_and_w_is_the_view_axis(axis):
    u, v, w = P.front_basis(axis)
    assert np.allclose(np.cross(u, v), w)
    sign = -1.0 if axis.startswith("-") else 1.0
    assert np.allclose(w, sign * np.eye(3)["XYZ".index(axis[-1])])
    assert np.allclose(v, [0, 1, 0] if axis.endswith("Z") else [0, 0, 1])


def test_front_basis_y_up_mesh_and_bad_axes():
    u, v, w = P.front_basis("Z")
    assert np.allclose(u, [1, 0, 0]) and np.allclose(v, [0, 1, 0]) and np.allclose(w, [0, 0, 1])
    with pytest.raises(FaceLBSError, match="front axis"):
        P.front_basis("Q")
    with pytest.raises(FaceLBSError, match="must differ"):
        P.front_basis("-Y", up_axis="Y")


# ---------------------------------------------------------------- 2D similarity


def _known_sim(src):
    c, s = math.cos(-1.1), math.sin(-1.1)
    return 0.37 * src @ np.array([[c, -s], [s, c]]).T + [5.0, -2.0]


def test_fit_similarity_2d_recovers_a_known_map():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(12, 2)) * 100 + 500
    sim = P.fit_similarity_2d(src, _known_sim(src))
    assert sim.s == pytest.approx(0.37, rel=1e-12)
    assert sim.angle == pytest.approx(-1.1, abs=1e-12)
    assert np.allclose(sim.t, [5.0, -2.0], atol=1e-9)
    assert np.linalg.det(sim.R) == pytest.approx(1.0)
    assert sim.rms < 1e-12
    # The inverse undoes it.
    assert np.allclose(sim.inverse().apply(sim.apply(src)), src, atol=1e-9)


def test_fit_similarity_2d_weights_and_gaps():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(10, 2))
    dst = _known_sim(src)
    dst[0] += [3.0, 3.0]  # an outlier...
    w = np.ones(10)
    w[0] = 0.0  # ...weighted out
    src[5] = np.nan  # a gap
    sim = P.fit_similarity_2d(src, dst, weights=w)
    assert sim.s == pytest.approx(0.37, rel=1e-12)
    assert np.isnan(sim.residuals[0]) and np.isnan(sim.residuals[5])
    assert np.nanmax(sim.residuals) < 1e-12
    # Unweighted, the outlier pulls the fit and shows in its residual.
    sim2 = P.fit_similarity_2d(np.nan_to_num(src), dst)
    assert sim2.residuals[0] > 1.0


def test_fit_similarity_2d_never_reflects_unless_told_y_down():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(9, 2))
    dst = _known_sim(src)
    mirrored = src * [1.0, -1.0] + [0.0, 1080.0]
    sim = P.fit_similarity_2d(mirrored, dst)
    assert np.linalg.det(sim.R) == pytest.approx(1.0)
    assert sim.rms > 0.05  # a proper similarity cannot undo the mirror
    fixed = P.fit_similarity_2d(mirrored, dst, y_down=True)
    assert fixed.rms < 1e-12
    assert np.allclose(fixed.apply(mirrored), dst, atol=1e-12)
    assert np.allclose(fixed.inverse().apply(dst), mirrored, atol=1e-9)


def test_fit_similarity_2d_refuses_too_few_or_coincident_points():
    with pytest.raises(FaceLBSError, match="at least 2 points"):
        P.fit_similarity_2d([[1.0, 2.0], [np.nan, 0.0]], [[0.0, 0.0], [1.0, 1.0]])
    with pytest.raises(FaceLBSError, match="one spot"):
        P.fit_similarity_2d([[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]], [[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]])
    with pytest.raises(FaceLBSError, match="differ in shape"):
        P.fit_similarity_2d(np.zeros((3, 2)), np.zeros((4, 2)))
    with pytest.raises(FaceLBSError, match="weights"):
        P.fit_similarity_2d(np.eye(2), np.eye(2), weights=[1.0, -1.0])


def test_flip_y():
    p = np.array([[[10.0, 20.0]], [[np.nan, 1.0]]])
    assert np.allclose(P.flip_y(p, 1080)[0, 0], [10.0, 1060.0])
    assert np.allclose(P.flip_y(p)[0, 0], [10.0, -20.0])
    assert np.isnan(P.flip_y(p, 1080)[1, 0, 0])
    assert p[0, 0, 1] == 20.0  # the input is not changed


# ---------------------------------------------------------------- the face map and 3D motion


def _truth_and_pixels(y_down=False, view_axis="-Y"):
    verts, tris = face_mesh()
    pos = take_3d()
    px = to_pixels(pos, y_down=y_down)  # projected in the front view before any re-orientation
    if view_axis == "Z":
        verts, pos = rotate_to_y_up(verts), rotate_to_y_up(pos)
    fp = pos[0].copy()
    return verts, tris, pos, px, fp


@pytest.mark.parametrize("y_down", [False, True])
@pytest.mark.parametrize("view_axis", ["-Y", "Z"])
def test_face_map_2d_exact_on_a_projected_layout(y_down, view_axis):
    verts, tris, pos, px, fp = _truth_and_pixels(y_down, view_axis)
    sim = P.face_map_2d(px[0], fp, view_axis, y_down=y_down)
    assert sim.s == pytest.approx(1.0 / PX_S, rel=1e-12)
    assert sim.rms < 1e-12
    u, v, _w = P.front_basis(view_axis)
    assert np.allclose(sim.apply(px[0]), np.stack([fp @ u, fp @ v], 1), atol=1e-12)


@pytest.mark.parametrize("y_down", [False, True])
@pytest.mark.parametrize("view_axis", ["-Y", "Z"])
def test_zero_depth_reproduces_the_in_plane_motion(y_down, view_axis):
    verts, tris, pos, px, fp = _truth_and_pixels(y_down, view_axis)
    sim = P.face_map_2d(px[0], fp, view_axis, y_down=y_down)
    out = P.motion_3d_from_2d(px, px[0], fp, sim, view_axis=view_axis, depth="ZERO")
    u, v, w = P.front_basis(view_axis)
    assert out.shape == pos.shape
    assert rel_err(out @ u, pos @ u) < 1e-9
    assert rel_err(out @ v, pos @ v) < 1e-9
    # dF has no w component: every frame keeps the feature point's depth.
    assert np.abs(out @ w - (fp @ w)[None]).max() < 1e-12
    assert np.array_equal(out[0], fp)  # the neutral frame lands exactly


@pytest.mark.parametrize("y_down", [False, True])
@pytest.mark.parametrize("view_axis", ["-Y", "Z"])
def test_surface_depth_follows_the_mesh(y_down, view_axis, ray_cast):
    verts, tris, pos, px, fp = _truth_and_pixels(y_down, view_axis)
    sim = P.face_map_2d(px[0], fp, view_axis, y_down=y_down)
    out, info = P.motion_3d_from_2d(
        px, px[0], fp, sim, view_axis=view_axis, depth="SURFACE", mesh=(verts, tris), return_info=True
    )
    assert not info.missed.any() and not info.occluded.any()
    size = float(np.ptp(verts, axis=0).max())
    assert np.abs(out - pos).max() < 1e-9 * size
    assert np.array_equal(out[0], fp)
    _u, _v, w = P.front_basis(view_axis)
    # The markers really moved in depth (so ZERO would have been wrong by this much).
    zero = P.motion_3d_from_2d(px, px[0], fp, sim, view_axis=view_axis, depth="ZERO")
    assert np.abs((zero - pos) @ w).max() > 0.2


def test_marker_sliding_across_the_cheek_follows_the_curve(ray_cast):
    verts, tris, pos, px, fp = _truth_and_pixels()
    sim = P.face_map_2d(px[0], fp)
    out = P.motion_3d_from_2d(px, px[0], fp, sim, depth="SURFACE", mesh=(verts, tris))
    track = out[:, SLIDER] - ORIGIN  # face coordinates
    x = track[:, 0]
    assert x.max() - x.min() > 0.7  # it travels most of the way to the edge
    # Its depth is the bump's depth wherever it is (analytic surface, up to the mesh's facets)...
    assert np.abs(-track[:, 1] - _height(x, track[:, 2])).max() < 0.02
    # ...so moving outwards it sinks back towards the plate: about half its depth is lost on the way.
    order = np.argsort(x)
    depth = -track[order, 1]
    drop = _height(0.1, 0.2) - _height(0.85, 0.2)
    assert drop > 0.28
    assert depth[0] - depth[-1] == pytest.approx(drop, abs=0.01)
    assert np.all(np.diff(depth) <= 1e-12)


def test_neutral_exact_despite_fit_residuals(ray_cast):
    """A drawn layout that does not quite fit the mesh: residuals are reported, the neutral still lands exactly."""
    verts, tris, pos, px, fp = _truth_and_pixels()
    rng = np.random.default_rng(9)
    off = rng.normal(scale=4.0, size=px[0].shape)  # pixels
    px_off = px + off[None]  # the same motion from a slightly different layout
    sim = P.face_map_2d(px_off[0], fp)
    assert 0.002 < sim.rms < 0.05  # about 4 px / 412 px per unit
    assert sim.residuals.shape == (len(fp),)
    out, info = P.motion_3d_from_2d(px_off, px_off[0], fp, sim, depth="SURFACE", mesh=(verts, tris), return_info=True)
    assert np.array_equal(out[0], fp)
    assert np.allclose(info.residuals, sim.residuals)
    # The motion itself is unchanged by the layout offset (the map's scale/rotation barely move).
    assert np.abs(out - pos).max() < 0.01


def test_surface_ray_miss_falls_back_to_the_feature_point_depth(ray_cast):
    verts, tris, pos, px, fp = _truth_and_pixels()
    px2 = px.copy()
    # Frames 10-14: the slider leaves the mesh's outline (past x = +A) in the image.
    far = np.array([[1.5 * A + ORIGIN[0], ORIGIN[2] + 0.1]])
    px2[10:15, SLIDER] = to_pixels(np.stack([far[:, 0], [0.0], far[:, 1]], 1))[0]
    sim = P.face_map_2d(px2[0], fp)
    out, info = P.motion_3d_from_2d(px2, px2[0], fp, sim, depth="SURFACE", mesh=(verts, tris), return_info=True)
    assert info.missed[:, SLIDER].sum() == 5 and info.missed[10:15, SLIDER].all()
    assert info.missed.sum() == 5
    assert np.allclose(out[10:15, SLIDER, 1], fp[SLIDER, 1])  # its feature point's depth
    assert np.allclose(out[10:15, SLIDER, 0], far[0, 0])  # but still where the image says
    assert any("fell outside the mesh" in n for n in info.notes())


def test_hidden_feature_point_keeps_zero_depth(ray_cast):
    verts, tris, pos, px, fp = _truth_and_pixels()
    # A flap in front of marker 5 (a nose tip or a lash over it, seen from the camera).
    x0, z0 = fp[5, 0], fp[5, 2]
    # Tilted, so a ray following it would change depth as the marker moves.
    flap = np.array([[x0 - 0.1, -2.05, z0 - 0.1], [x0 + 0.1, -1.95, z0 - 0.1], [x0, -2.0, z0 + 0.1]])
    v2 = np.concatenate([verts, flap])
    t2 = np.concatenate([tris, [[len(verts), len(verts) + 1, len(verts) + 2]]])
    sim = P.face_map_2d(px[0], fp)
    out, info = P.motion_3d_from_2d(px, px[0], fp, sim, depth="SURFACE", mesh=(v2, t2), return_info=True)
    assert info.occluded.tolist() == [j == 5 for j in range(len(fp))]
    assert np.abs(out[:, 5, 1] - fp[5, 1]).max() < 1e-12
    assert np.abs(np.delete(out - pos, 5, axis=1)).max() < 1e-9 * 3
    assert "hidden behind" in info.notes([f"m{j}" for j in range(len(fp))])[0]


def test_gaps_stay_gaps_and_bad_input_is_refused(ray_cast):
    verts, tris, pos, px, fp = _truth_and_pixels()
    px2 = px.copy()
    px2[7:9, 4] = np.nan
    sim = P.face_map_2d(px2[0], fp)
    out = P.motion_3d_from_2d(px2, px2[0], fp, sim, depth="SURFACE", mesh=(verts, tris))
    assert np.isnan(out[7:9, 4]).all() and np.isfinite(np.delete(out, 4, axis=1)).all()
    assert np.isfinite(out[:7, 4]).all() and np.isfinite(out[9:, 4]).all()
    with pytest.raises(FaceLBSError, match="needs the mesh"):
        P.motion_3d_from_2d(px, px[0], fp, sim, depth="SURFACE")
    with pytest.raises(FaceLBSError, match="depth must be one of"):
        P.motion_3d_from_2d(px, px[0], fp, sim, depth="FLAT")
    bad = px[0].copy()
    bad[3] = np.nan
    with pytest.raises(FaceLBSError, match="marker 3.*no neutral"):
        P.motion_3d_from_2d(px, bad, fp, sim)
    with pytest.raises(FaceLBSError, match="index the"):
        P.motion_3d_from_2d(px, px[0], fp, sim, depth="SURFACE", mesh=(verts, tris + len(verts)))
    with pytest.raises(FaceLBSError, match="9 markers in the take, 9 neutral positions, 8 feature points"):
        P.motion_3d_from_2d(px, px[0], fp[:8], sim)


# ---------------------------------------------------------------- stabilization


def _head_motion(n):
    """Per-frame image similarity of a head turning, nodding and drifting; identity at frame 0."""
    t = np.linspace(0.0, 1.0, n)
    s = 1.0 + 0.08 * np.sin(2 * math.pi * t)
    ang = 0.15 * np.sin(3 * math.pi * t)
    tr = np.stack([40.0 * np.sin(2 * math.pi * t), -25.0 * t], 1)
    return s, ang, tr


PIVOT = (960.0, 540.0)


def _apply_head(px, s, ang, tr, pivot=PIVOT):
    c, sn = np.cos(ang), np.sin(ang)
    R = np.stack([np.stack([c, -sn], -1), np.stack([sn, c], -1)], -2)  # (F, 2, 2)
    return s[:, None, None] * np.einsum("fab,fmb->fma", R, px - pivot) + pivot + tr[:, None, :]


def test_stabilize_2d_removes_known_head_motion():
    _v, _t, _pos, px, _fp = _truth_and_pixels()
    s, ang, tr = _head_motion(F)
    moved = _apply_head(px, s, ang, tr)
    assert np.abs(moved - px).max() > 50  # the head motion is big
    out, series, res = P.stabilize_2d(moved, moved[0], STABLE)
    assert rel_err(out, px) < 1e-9
    assert np.allclose(series.s, 1.0 / s, rtol=1e-9)
    assert np.allclose(series.angle, -ang, atol=1e-9)
    assert series.fitted.all() and not series.held.any()
    assert res.shape == (F, len(STABLE)) and res.max() < 1e-9


def test_stabilize_2d_holds_the_last_good_frame_through_dropouts():
    _v, _t, _pos, px, _fp = _truth_and_pixels()
    s, ang, tr = _head_motion(F)
    moved = _apply_head(px, s, ang, tr)
    moved[20:24, STABLE[1:]] = np.nan  # only one stable marker left: no fit
    moved[0:2, STABLE[:3]] = np.nan  # leading frames too
    out, series, res = P.stabilize_2d(moved, px[0], STABLE)
    held = np.zeros(F, dtype=bool)
    held[20:24] = held[0:2] = True
    assert series.held.tolist() == held.tolist()
    for f in range(20, 24):
        assert series.s[f] == series.s[19] and np.array_equal(series.R[f], series.R[19])
    assert series.s[0] == series.s[2]  # leading dropouts take the first good frame
    good = ~held
    assert rel_err(out[good], px[good]) < 1e-9
    # Held frames are off by the head motion since the last good frame: reported in the residuals.
    assert np.nanmax(res[20:24]) > 0.1
    assert np.isnan(res[20:24, 1:]).all()


def test_stabilize_2d_refuses_bad_stable_sets():
    _v, _t, _pos, px, _fp = _truth_and_pixels()
    with pytest.raises(FaceLBSError, match="needs stable markers"):
        P.stabilize_2d(px, px[0], [])
    with pytest.raises(FaceLBSError, match="out of range"):
        P.stabilize_2d(px, px[0], [0, 99])
    with pytest.raises(FaceLBSError, match="listed twice"):
        P.stabilize_2d(px, px[0], [0, 0, 1])
    blank = px.copy()
    blank[:, 1:4] = np.nan
    with pytest.raises(FaceLBSError, match="no frame shows 2"):
        P.stabilize_2d(blank, px[0], STABLE)


# ---------------------------------------------------------------- the whole 2D -> 3D lift


def test_lift_track_video_pixels_with_head_motion_to_surface_motion(ray_cast):
    verts, tris, pos, px, fp = _truth_and_pixels(y_down=True)
    s, ang, tr = _head_motion(F)
    moved = _apply_head(px, s, ang, tr)  # y-down video pixels of a moving head
    names = [f"m{j}" for j in range(len(fp))]
    track = Track(names=names, positions=moved, rate=30.0, units="px", source="take.mp4")
    out, info = P.lift_track(
        track, fp, 0, y_down=True, depth="SURFACE", mesh=(verts, tris), stable=[names[j] for j in STABLE]
    )
    assert out.dims == 3 and out.names == names and out.rate == 30.0
    size = float(np.ptp(verts, axis=0).max())
    assert np.abs(out.positions - pos).max() < 1e-8 * size
    assert info.stabilization is not None and not info.stabilization.held.any()
    assert any("lifted to 3D" in w for w in out.warnings)
    with pytest.raises(FaceLBSError, match="take.mp4, frame 0, marker 'm2'.*missing at the neutral"):
        bad = moved.copy()
        bad[0, 2] = np.nan
        P.lift_track(Track(names=names, positions=bad, rate=30.0, source="take.mp4"), fp, 0)
    with pytest.raises(FaceLBSError, match="stable marker is not in the track"):
        P.lift_track(track, fp, 0, stable=["nope"])
    with pytest.raises(FaceLBSError, match="needs a 2D track"):
        P.lift_track(Track(names=names, positions=pos, rate=30.0), fp, 0)


def test_surface_lift_stays_on_a_real_face_mesh(ray_cast, shared_data):
    """The sample take on the MediaPipe face, seen from the front: SURFACE markers lie ON the mesh."""
    from addon.core.capture import sample
    from addon.core.deform import meshgeom

    verts, tris = meshgeom.load_obj(shared_data / "meshes" / "mediapipe_canonical_face_model.obj")
    fp = sample.place_markers(verts, front_axis="Z", up_axis="Y")  # Y up, looking along +Z
    take = sample.sample_performance(fp, jitter=0.0, front_axis="Z", up_axis="Y").positions
    u, v, w = P.front_basis("Z")
    px = np.stack([take @ u, take @ v], -1) * 37.0 + [500.0, 400.0]
    sim = P.face_map_2d(px[0], fp, "Z")
    out, info = P.motion_3d_from_2d(
        px, px[0], fp, sim, view_axis="Z", depth="SURFACE", mesh=(verts, tris), return_info=True
    )
    assert not info.occluded.any()  # place_markers picks vertices the camera sees
    assert np.array_equal(out[0], fp)
    assert np.abs((out - take) @ u).max() < 1e-9 and np.abs((out - take) @ v).max() < 1e-9
    # The mesh ends at the chin: opening the jaw takes Chin_M past its outline, flagged, nothing else.
    chin = sample.FACE_MARKERS_33.index("Chin_M")
    assert info.missed[:, chin].any() and not np.delete(info.missed, chin, axis=1).any()
    on = ~info.missed
    _c, _t, dist = meshgeom.closest_points(out[on], verts, tris)
    assert dist.max() < 1e-9
    # ZERO depth leaves the surface by up to 0.6 cm on this take; that is what SURFACE fixes.
    _c, _t, dist0 = meshgeom.closest_points(P.motion_3d_from_2d(px, px[0], fp, sim, view_axis="Z")[on], verts, tris)
    assert dist0.max() > 0.3
