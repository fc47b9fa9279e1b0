"""2D tracks onto a Blender face: retarget2d and the import's 2D branch, headless.

Ground truth: a curved head (a UV sphere squashed into an egg with a nose bump)
and a 3D take of markers moving ON its surface (surface points, moved
tangentially and put back onto the surface by the BVH's nearest point),
projected orthographically onto the front plane and scaled, rotated and
shifted into "pixels" -- written as a 2D CSV (Frame, Time, NAME_X, NAME_Y) or
into a movie clip. Importing it must give back the 3D take's x/z motion
(depth ZERO) and, with depth SURFACE, its y too (the markers stay on the surface).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import bmesh  # noqa: E402
from blhelpers import activate, evaluated_coords, write_wide_csv  # noqa: E402
from mathutils import Matrix, Vector  # noqa: E402
from mathutils.bvhtree import BVHTree  # noqa: E402

from addon.blender import anim, pipeline, retarget2d  # noqa: E402
from addon.blender import clip as clipmod  # noqa: E402
from addon.core.capture import sample  # noqa: E402
from addon.core.deform import meshgeom  # noqa: E402
from addon.core.errors import FaceLBSError  # noqa: E402
from addon.core.retarget import place2d, project2d  # noqa: E402
from addon.core.track import Track  # noqa: E402

F = 40  # frames of the take
PX_S, PX_ANGLE, PX_T = 260.0, 0.2, np.array([480.0, 270.0])
HEIGHT = 540.0  # image height for y-down pixels
HEAD_LOCATION = (0.7, -0.4, 1.2)

# Neutral (x, z) of the generic markers on the front of the head; the first three do not move.
NEUTRAL_XZ = np.array(
    [
        [-0.35, 0.55],
        [0.0, 0.6],
        [0.35, 0.55],  # forehead (stable)
        [-0.3, 0.2],
        [0.3, 0.2],
        [-0.25, -0.35],
        [0.25, -0.35],
        [0.0, -0.55],
        [0.08, -0.05],
    ]
)  # slides off the nose
NAMES = [f"M{j:02d}" for j in range(len(NEUTRAL_XZ))]
STABLE = 3
SLIDER = len(NEUTRAL_XZ) - 1


# ---------------------------------------------------------------- the head and the take


def head_verts():
    me = bpy.data.meshes.new("tmp_sphere")
    bm = bmesh.new()
    bmesh.ops.create_uvsphere(bm, u_segments=72, v_segments=48, radius=1.0)
    bm.to_mesh(me)
    bm.free()
    n = len(me.vertices)
    v = np.empty(3 * n)
    me.vertices.foreach_get("co", v)
    polys = [tuple(p.vertices) for p in me.polygons]
    bpy.data.meshes.remove(me)
    v = v.reshape(n, 3)
    v[:, 0] *= 0.8
    v[:, 2] *= 1.05
    # A nose: the front pushed towards the viewer (-Y); each front (x, z) keeps one surface point.
    front = v[:, 1] < 0
    v[:, 1] -= front * 0.25 * np.exp(-(v[:, 0] ** 2 / (2 * 0.12**2) + (v[:, 2] + 0.05) ** 2 / (2 * 0.18**2)))
    return v, polys


def make_head(scene, name="Head"):
    v, polys = head_verts()
    me = bpy.data.meshes.new(name)
    me.from_pydata([tuple(p) for p in v], [], polys)
    me.update()
    ob = bpy.data.objects.new(name, me)
    # Placed, turned and scaled in the scene: everything here is face-local all the same.
    ob.location = HEAD_LOCATION
    ob.rotation_euler = (0.1, -0.2, 0.3)
    ob.scale = (1.3, 1.3, 1.3)
    scene.collection.objects.link(ob)
    return activate(ob)


def bvh_of(ob):
    verts, tris = retarget2d.face_mesh(ob)
    return BVHTree.FromPolygons(verts.tolist(), tris.tolist(), all_triangles=True)


def surface_take(bvh, neutral, n_frames=F, seed=1, stable=STABLE, slider=None):
    """(F, M, 3) markers ON the surface: frame 0 = neutral, tangential motion put back by nearest point."""
    rng = np.random.default_rng(seed)
    m = len(neutral)
    t = np.linspace(0.0, 1.0, n_frames)
    wave = np.sin(2 * math.pi * t) ** 2
    amp = rng.uniform(-0.09, 0.09, size=(m, 3))
    amp[:stable] = 0.0
    moved = neutral[None] + wave[:, None, None] * amp[None]
    if slider is not None:
        moved[:, slider, 0] += 0.4 * np.sin(0.5 * math.pi * t) ** 2
    pos = np.empty_like(moved)
    for f in range(n_frames):
        for j in range(m):
            loc, _n, _i, _d = bvh.find_nearest(Vector(moved[f, j]))
            pos[f, j] = tuple(loc)
    pos[0] = neutral
    pos[:, :stable] = neutral[None, :stable]
    return pos


def front_vertices(ob, xz):
    """The front vertices nearest (x, z) in the front view: neutral points that are mesh vertices, so the
    feature points a 3D import makes (nearest vertices) are exactly them."""
    rest = pipeline.rest_positions(ob)
    cand = np.flatnonzero(rest[:, 1] < 0)
    return np.array([rest[cand[np.argmin(((rest[cand][:, [0, 2]] - q) ** 2).sum(1))]] for q in xz])


def generic_take(ob, seed=1):
    bvh = bvh_of(ob)
    neutral = front_vertices(ob, NEUTRAL_XZ)
    return neutral, surface_take(bvh, neutral, seed=seed, slider=SLIDER), bvh


def to_pixels(pos3d, y_down=False):
    """Orthographic front view (x right, z up) into pixels: scaled, rotated, shifted."""
    c, s = math.cos(PX_ANGLE), math.sin(PX_ANGLE)
    px = PX_S * pos3d[..., [0, 2]] @ np.array([[c, -s], [s, c]]).T + PX_T
    if y_down:
        px[..., 1] = HEIGHT - px[..., 1]
    return px


def add_feature_points(ob, names, positions):
    """Feature-point empties as the import makes them (face-local location)."""
    for m, p in zip(names, positions):
        e = bpy.data.objects.new(f"{ob.name}.FP.{m}", None)
        e[pipeline.ROLE] = pipeline.ROLE_FEATURE
        e[pipeline.MARKER_PROP] = m
        bpy.context.scene.collection.objects.link(e)
        e.parent = ob
        e.matrix_parent_inverse = Matrix.Identity(4)
        e.location = tuple(p)


def import_2d(tmp_path, ob, names, pixels, *, depth="SURFACE", y_down=False, name="take2d", **options):
    pg = ob.facelbs_mapping
    pg.depth_2d = depth
    pg.y_down = y_down
    csv = write_wide_csv(tmp_path / f"{name}.csv", names, pixels, rate=30.0)
    activate(ob)
    assert bpy.ops.facelbs.import_track(filepath=str(csv), align="AUTO", **options, reduce_keys=False) == {"FINISHED"}
    return pipeline.sample_markers(ob)


def rel(a, b, size):
    return float(np.nanmax(np.abs(np.asarray(a) - np.asarray(b)))) / size


def surface_distance(bvh, pts):
    return np.array([bvh.find_nearest(Vector(p))[3] for p in pts.reshape(-1, 3)])


# ---------------------------------------------------------------- ray casting


def test_bvh_ray_caster_hits_like_meshgeom(scene):
    ob = make_head(scene)
    verts, tris = retarget2d.face_mesh(ob)
    caster = retarget2d.BVHRayCaster(verts, tris)
    rng = np.random.default_rng(0)
    k = 400
    o = np.column_stack([rng.uniform(-1.2, 1.2, k), np.full(k, -3.0), rng.uniform(-1.2, 1.2, k)])
    d = np.column_stack([rng.normal(0, 0.1, k), np.ones(k), rng.normal(0, 0.1, k)])
    pts, hit, tri, dist = caster(o, d)
    assert 0.3 < hit.mean() < 0.9  # some rays pass beside the head
    assert np.isnan(pts[~hit]).all() and (tri[~hit] == -1).all() and np.isinf(dist[~hit]).all()
    dn = d / np.linalg.norm(d, axis=1)[:, None]
    np.testing.assert_allclose(pts[hit], o[hit] + dist[hit, None] * dn[hit], atol=1e-12)
    bvh = bvh_of(ob)
    assert surface_distance(bvh, pts[hit]).max() < 1e-5
    # One shared direction (the view axis) takes the one-Vector path: the same as casting one by one.
    same = np.broadcast_to([0.0, 2.0, 0.0], o.shape)
    p1, h1, t1, d1 = caster(o, same)
    for k in range(0, len(o), 7):
        loc, _n, i, dd = bvh.ray_cast(Vector(o[k]), Vector((0.0, 1.0, 0.0)))
        assert h1[k] == (loc is not None)
        if loc is not None:
            assert t1[k] == i and math.isclose(d1[k], dd, rel_tol=1e-12)
            np.testing.assert_allclose(p1[k], tuple(loc), atol=1e-6)
    # The first hit, as meshgeom (the pure-Python default) finds it.
    mp, mh, _mt, md = meshgeom.ray_cast(o, d, verts, tris)
    both = hit & mh
    assert (hit != mh).sum() <= 2  # grazing rays may differ at an edge
    np.testing.assert_allclose(pts[both], mp[both], atol=1e-5)
    np.testing.assert_allclose(dist[both], md[both], atol=1e-5)
    with pytest.raises(FaceLBSError, match="no faces"):
        retarget2d.BVHRayCaster(verts, np.zeros((0, 3), dtype=np.int64))


def test_lift_track_takes_a_ray_caster(scene):
    """project2d.lift_track(ray_cast=...) gives what its meshgeom default gives."""
    ob = make_head(scene)
    neutral, pos, _bvh = generic_take(ob)
    verts, tris = retarget2d.face_mesh(ob)
    tr = Track(names=NAMES, positions=to_pixels(pos), rate=30.0)
    caster = retarget2d.BVHRayCaster(verts, tris)
    calls = []

    def counting(o, d):
        calls.append(len(o))
        return caster(o, d)

    got, info = project2d.lift_track(tr, neutral, 0, depth="SURFACE", mesh=(verts, tris), ray_cast=counting)
    assert calls == [len(NAMES) * (F + 1)]  # the neutral rays and every sample, in one call
    size = float(np.ptp(pos, axis=(0, 1)).max())
    assert rel(got.positions, pos, size) < 1e-5
    ref, _ = project2d.lift_track(tr, neutral, 0, depth="SURFACE", mesh=(verts, tris))
    assert rel(got.positions, ref.positions, size) < 1e-6


# ---------------------------------------------------------------- import: feature points on the face


@pytest.mark.parametrize("y_down", [False, True])
def test_zero_depth_reproduces_the_3d_takes_xz_motion(scene, tmp_path, y_down):
    """Case (a): the face's feature points are the take's neutral points; the 3D import is the reference."""
    ob = make_head(scene)
    neutral, pos, _bvh = generic_take(ob)
    size = float(np.ptp(pos, axis=(0, 1)).max())
    # The 3D result: the same take imported as 3D, coordinates already face-local.
    csv3 = write_wide_csv(tmp_path / "take3d.csv", NAMES, pos, rate=30.0)
    assert bpy.ops.facelbs.import_track(filepath=str(csv3), align="NONE", stabilize=False, reduce_keys=False) == {
        "FINISHED"
    }
    ref = pipeline.sample_markers(ob)
    assert rel(ref, pos, size) < 1e-6
    # Its feature points are the nearest vertices of the neutral markers: here those very points.
    fps = retarget2d.existing_feature_points(ob)
    assert sorted(fps) == sorted(NAMES)

    got = import_2d(tmp_path, ob, NAMES, to_pixels(pos, y_down), depth="ZERO", y_down=y_down)
    s = ob.facelbs
    assert s.dims == 2 and s.n_frames == F and [m.name for m in s.markers] == NAMES
    assert rel(got[..., [0, 2]], ref[..., [0, 2]], size) < 1e-6
    assert rel(got[..., [0, 2]], pos[..., [0, 2]], size) < 1e-6
    # ZERO: no depth motion, each marker keeps its feature point's depth.
    np.testing.assert_allclose(got[..., 1], np.broadcast_to(neutral[:, 1], (F, len(NAMES))), atol=1e-6)
    # The slider really moved in depth in the 3D take, so ZERO differs from it there.
    assert np.ptp(pos[:, SLIDER, 1]) > 0.1
    fp_now = retarget2d.existing_feature_points(ob)
    assert max(np.abs(fp_now[m] - fps[m]).max() for m in NAMES) < 1e-6


def test_surface_depth_follows_the_surface(scene, tmp_path):
    ob = make_head(scene)
    neutral, pos, bvh = generic_take(ob)
    add_feature_points(ob, NAMES, neutral)
    size = float(np.ptp(pos, axis=(0, 1)).max())
    got = import_2d(tmp_path, ob, NAMES, to_pixels(pos), depth="SURFACE")
    assert rel(got[..., [0, 2]], pos[..., [0, 2]], size) < 1e-6
    assert rel(got[..., 1], pos[..., 1], size) < 1e-5  # y = the take's: the surface
    assert surface_distance(bvh, got).max() < 1e-5 * size
    # The slider went from the nose over the cheek: a big change in depth, followed.
    assert np.ptp(got[:, SLIDER, 1]) > 0.1
    np.testing.assert_allclose(got[:, SLIDER, 1], pos[:, SLIDER, 1], atol=1e-5 * size)
    # The empties have keys on all three axes (Y moves with the surface).
    e = pipeline.marker_empties(ob)[NAMES[SLIDER]]
    assert all(anim.read_fcurve(e, "location", a) is not None for a in range(3))


def test_lift_api_with_given_feature_points(scene):
    """retarget2d.lift on a Track, feature points passed in (no empties), both depths."""
    ob = make_head(scene)
    neutral, pos, bvh = generic_take(ob)
    tr = Track(names=NAMES, positions=to_pixels(pos), rate=30.0)
    given = dict(zip(NAMES, neutral))
    size = float(np.ptp(pos, axis=(0, 1)).max())
    zero, notes = retarget2d.lift(ob, tr, 0, depth="ZERO", feature_points=given)
    assert rel(zero[..., [0, 2]], pos[..., [0, 2]], size) < 1e-9  # float64 all the way
    surf, _ = retarget2d.lift(ob, tr, 0, depth="SURFACE", feature_points=given)
    assert rel(surf, pos, size) < 1e-5
    assert any("from the face's feature points" in n for n in notes)
    r = retarget2d.lift_details(ob, tr, 0, feature_points=given)
    assert r.sources == [retarget2d.SOURCE_FEATURE_POINT] * len(NAMES)
    np.testing.assert_array_equal(r.feature_points, neutral)


# ---------------------------------------------------------------- import: no feature points


def test_no_feature_points_fits_the_markers_box_to_the_front(scene, tmp_path):
    """Case (b): generic names, no feature points: the neutral pixels' box fitted to the front of the mesh.

    The scale is a guess, so the motion is the 3D take's up to one uniform scale k
    (no rotation, no shear); with SURFACE every sample is on the surface.
    """
    ob = make_head(scene)
    neutral, pos, bvh = generic_take(ob)
    tr = Track(names=NAMES, positions=to_pixels(pos), rate=30.0)
    r = retarget2d.lift_details(ob, tr, 0, depth="ZERO")
    assert r.sources == [retarget2d.SOURCE_BOX] * len(NAMES) and r.layout is None
    assert any("box" in n for n in r.notes)
    # Feature points on the front of the mesh, inside its outline.
    assert surface_distance(bvh, r.feature_points).max() < 1e-5
    assert (r.feature_points[:, 1] < 0).all()
    # The image's roll cannot be known without feature points: the motion is the take's turned by the
    # pixels' rotation and scaled by the guessed size -- a similarity, nothing else.
    d_true = (pos - neutral[None])[..., [0, 2]].reshape(-1, 2)
    d_got = (r.positions - r.feature_points[None])[..., [0, 2]].reshape(-1, 2)
    A, *_ = np.linalg.lstsq(d_true, d_got, rcond=None)
    k = float(np.sqrt(abs(np.linalg.det(A))))
    assert 0.5 < k < 2.0
    np.testing.assert_allclose(
        A.T / k, [[math.cos(PX_ANGLE), -math.sin(PX_ANGLE)], [math.sin(PX_ANGLE), math.cos(PX_ANGLE)]], atol=1e-9
    )
    assert rel(d_got, d_true @ A, float(np.abs(d_got).max())) < 1e-9
    # The box of the markers fills the front region on its tighter axis.
    lo, hi, _vis, _local = place2d.front_region(retarget2d.face_mesh(ob)[0], project2d.front_basis("-Y"))
    ext = np.ptp(np.stack([r.feature_points[:, 0], r.feature_points[:, 2]], 1), axis=0)
    assert np.isclose(ext / (hi - lo), 1.0, atol=1e-9).any() and (ext <= (hi - lo) * (1 + 1e-9)).all()

    got = import_2d(tmp_path, ob, NAMES, to_pixels(pos), depth="SURFACE")
    assert surface_distance(bvh, got).max() < 1e-5
    assert ob.facelbs.n_warnings >= 1
    # The feature points the import made sit on the vertices nearest the fitted neutral points.
    fps = retarget2d.existing_feature_points(ob)
    rest = pipeline.rest_positions(ob)
    for j, m in enumerate(NAMES):
        assert np.linalg.norm(rest - fps[m], axis=1).min() < 1e-6  # float32 locations
        assert np.linalg.norm(fps[m] - got[0, j]) < 0.1


def layout_take(ob, seed=4):
    """The 33-marker layout placed on the head (HUMAN) moving on the surface; forehead and nose bridge still."""
    bvh = bvh_of(ob)
    neutral = sample.place_markers(pipeline.rest_positions(ob), "-Y", "Z", "HUMAN")
    stable = [sample.FACE_MARKERS_33.index(n) for n in ("ForeHead_L", "ForeHead_M", "ForeHead_R", "Nose_Bridge")]
    order = stable + [j for j in range(33) if j not in stable]
    pos = surface_take(bvh, neutral[order], seed=seed, stable=len(stable))
    inv = np.argsort(order)
    return neutral, pos[:, inv], bvh


def animface_names():
    """The 33 layout markers under the AnimFace capture's names (the shipped animface_41 preset)."""
    from addon.core.capture import mapping

    doc = mapping.load_preset("animface_41")
    back = {t: m for m, t in doc["mapping"].items()}
    return [back[n] for n in sample.FACE_MARKERS_33]


def test_layout_names_through_a_preset_with_head_motion(scene, tmp_path):
    """Case (c): capture names mapped (animface_41 preset) onto the 33-marker layout: the layout's
    vertices are the feature points; the preset's stable markers remove a 2D head motion exactly."""
    ob = make_head(scene)
    names = animface_names()
    neutral, pos, bvh = layout_take(ob)
    px = to_pixels(pos)
    # Head motion in the image: a per-frame similarity about the image centre (turn, zoom, shift).
    t = np.linspace(0, 1, F)
    ang = 0.08 * np.sin(2 * math.pi * t)
    sc = 1.0 + 0.05 * np.sin(4 * math.pi * t)
    sh = np.stack([12 * np.sin(2 * math.pi * t), -7 * np.sin(6 * math.pi * t)], -1)
    c = np.array([480.0, 270.0])
    R = np.stack([np.stack([np.cos(ang), -np.sin(ang)], -1), np.stack([np.sin(ang), np.cos(ang)], -1)], -2)
    moved = sc[:, None, None] * np.einsum("fab,fmb->fma", R, px - c) + c + sh[:, None]
    moved[0] = px[0]
    assert np.abs(moved - px).max() > 10  # the head really moves in the image

    activate(ob)
    assert bpy.ops.facelbs.mapping_load(preset="animface_41") == {"FINISHED"}
    pg = ob.facelbs_mapping
    assert pg.stable == "ForeHead_L, ForeHead_M, ForeHead_R, Nose_Bridge"
    got = import_2d(tmp_path, ob, names, moved, depth="SURFACE")
    size = float(np.ptp(pos, axis=(0, 1)).max())
    assert rel(got, pos, size) < 1e-5
    assert surface_distance(bvh, got).max() < 1e-5

    tr = Track(names=names, positions=moved, rate=30.0)
    mapped = retarget2d.settings(ob)["mapping"]
    assert len(mapped) == 33
    r = retarget2d.lift_details(ob, tr, 0, depth="ZERO", mapping=mapped, stable=pg.stable, feature_points={})
    assert r.sources == [retarget2d.SOURCE_LAYOUT] * 33 and r.layout == "HUMAN"
    np.testing.assert_array_equal(r.feature_points, neutral)
    assert sorted(r.stable) == sorted(["ForeHead_L", "ForeHead_M", "ForeHead_R", "NoseTop"])
    assert rel(r.positions[..., [0, 2]], pos[..., [0, 2]], size) < 1e-9
    # Without stabilization the head motion would be in the face.
    r2 = retarget2d.lift_details(ob, tr, 0, depth="ZERO", mapping=mapped, feature_points={})
    assert rel(r2.positions[..., [0, 2]], pos[..., [0, 2]], size) > 1e-2


# ---------------------------------------------------------------- movie clips, gaps, bake


def test_movie_clip_goes_through_the_2d_lift(scene, tmp_path):
    cv2 = pytest.importorskip("cv2")
    W, H = 960, 540
    black = np.zeros((H, W, 3), dtype=np.uint8)
    for k in range(F):
        cv2.imwrite(str(tmp_path / f"frame_{k + 1:04d}.png"), black)
    ob = make_head(scene)
    neutral, pos, bvh = generic_take(ob)
    add_feature_points(ob, NAMES, neutral)
    c = bpy.data.movieclips.load(str(tmp_path / "frame_0001.png"))
    assert tuple(c.size) == (W, H) and c.frame_duration == F
    px = to_pixels(pos)
    assert (px > 0).all() and (px[..., 0] < W).all() and (px[..., 1] < H).all()
    clipmod.write_clip_tracks(c, Track(names=NAMES, positions=px, rate=30.0, first_frame=1, units="px", up_axis="Y"))
    ob.facelbs_mapping.depth_2d = "SURFACE"
    activate(ob)
    assert bpy.ops.facelbs.import_clip(clip=c.name, align="AUTO", reduce_keys=False) == {"FINISHED"}
    got = pipeline.sample_markers(ob)
    size = float(np.ptp(pos, axis=(0, 1)).max())
    # Movie-clip markers are float32 fractions of the frame: ~1e-7 of a pixel scale.
    assert rel(got[..., [0, 2]], pos[..., [0, 2]], size) < 2e-6
    assert rel(got[..., 1], pos[..., 1], size) < 2e-5
    assert surface_distance(bvh, got).max() < 1e-5
    assert ob.facelbs.take == c.name and ob.facelbs.key_frame_start == 1.0


def test_gaps_stay_gaps_and_unseen_markers_are_reported(scene, tmp_path):
    ob = make_head(scene)
    neutral, pos, bvh = generic_take(ob)
    add_feature_points(ob, NAMES, neutral)
    px = to_pixels(pos)
    px[:15, 4] = np.nan  # missing at the neutral frame (longer than the gap filler's reach)
    px[20:33, 5] = np.nan  # an inner gap
    names = NAMES + ["Ghost"]
    px = np.concatenate([px, np.full((F, 1, 2), np.nan)], axis=1)
    got = import_2d(tmp_path, ob, names, px, depth="SURFACE")
    s = ob.facelbs
    assert [m.name for m in s.markers] == names
    gaps = pipeline.gap_mask(ob)
    assert gaps[:15, 4].all() and not gaps[15:, 4].any()
    assert gaps[20:33, 5].all() and gaps[:, -1].all()
    ok = ~np.isnan(px[..., 0])
    size = float(np.ptp(pos, axis=(0, 1)).max())
    seen = ok[:, :-1].copy()
    seen[:, 4] = False
    assert rel(got[:, :-1][seen], pos[seen], size) < 1e-5
    # Marker 4's neutral pixel is its first sample (frame 15), which lands on its feature point;
    # its motion is the take's relative to that frame.
    np.testing.assert_allclose(got[15, 4, [0, 2]], neutral[4, [0, 2]], atol=1e-6)
    d = got[15:, 4, [0, 2]] - got[15, 4, [0, 2]]
    np.testing.assert_allclose(d, pos[15:, 4, [0, 2]] - pos[15, 4, [0, 2]], atol=1e-6)
    tr = Track(names=names, positions=px, rate=30.0)
    r = retarget2d.lift_details(ob, tr, 0)
    assert np.isnan(r.positions[:15, 4]).all() and np.isnan(r.positions[:, -1]).all()
    assert r.lifted == NAMES
    assert any("no samples" in n and "Ghost" in n for n in r.notes)


def test_bake_moves_the_face(scene, tmp_path):
    ob = make_head(scene)
    neutral, pos, _bvh = generic_take(ob)
    add_feature_points(ob, NAMES, neutral)
    import_2d(tmp_path, ob, NAMES, to_pixels(pos), depth="SURFACE")
    activate(ob)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    rest = pipeline.rest_positions(ob)
    frames = pipeline.bake_frames(ob)
    k = int(np.argmax(np.abs(pos - pos[0]).sum(axis=(1, 2))))
    at_rest = evaluated_coords(ob, frames[0])
    moved = evaluated_coords(ob, frames[k])
    np.testing.assert_allclose(at_rest, rest, atol=1e-6)
    disp = np.linalg.norm(moved - rest, axis=1)
    assert disp.max() > 0.05
    # The slider's feature point vertex moves with the slider, depth included.
    fp = retarget2d.existing_feature_points(ob)[NAMES[SLIDER]]
    vi = int(np.argmin(np.linalg.norm(rest - fp, axis=1)))
    np.testing.assert_allclose(moved[vi] - rest[vi], pos[k, SLIDER] - pos[0, SLIDER], atol=1e-4)


def test_align_none_keeps_the_plain_front_plane(scene, tmp_path):
    ob = make_head(scene)
    _neutral, pos, _bvh = generic_take(ob)
    px = to_pixels(pos)
    csv = write_wide_csv(tmp_path / "plain.csv", NAMES, px, rate=30.0)
    assert bpy.ops.facelbs.import_track(filepath=str(csv), align="NONE", reduce_keys=False) == {"FINISHED"}
    got = pipeline.sample_markers(ob)
    np.testing.assert_allclose(got[..., 0], px[..., 0], rtol=1e-6)
    np.testing.assert_allclose(got[..., 2], px[..., 1], rtol=1e-6)


# ---------------------------------------------------------------- options and bad input


def test_settings_come_from_the_face(scene):
    ob = make_head(scene)
    opt = retarget2d.settings(ob)
    assert opt == {"depth": "SURFACE", "view_axis": "-Y", "y_down": False, "mapping": {}, "stable": None}
    pg = ob.facelbs_mapping
    pg.depth_2d, pg.view_axis, pg.y_down, pg.stable = "ZERO", "+Z", True, "A, B"
    p = pg.pairs.add()
    p.marker, p.feature_point = "LBrow", "Brow_L_In"
    pg.pairs.add().marker = "Unmapped"
    assert retarget2d.settings(ob) == {
        "depth": "ZERO",
        "view_axis": "+Z",
        "y_down": True,
        "mapping": {"LBrow": "Brow_L_In"},
        "stable": "A, B",
    }


def test_other_view_axis(scene):
    """A face looking along +X (rotated head): the front plane is (Y, Z) and depth runs along X."""
    ob = make_head(scene)
    me = ob.data
    v = pipeline.rest_positions(ob)
    # Rotate the mesh about Z by +90 degrees: -Y (front) becomes +X.
    rv = np.stack([-v[:, 1], v[:, 0], v[:, 2]], 1)
    me.vertices.foreach_set("co", rv.astype(np.float32).ravel())
    me.update()
    bvh = bvh_of(ob)
    neutral = []
    for x, z in NEUTRAL_XZ:
        loc, *_ = bvh.ray_cast(Vector((5.0, x, z)), Vector((-1.0, 0.0, 0.0)))
        neutral.append(tuple(loc))
    neutral = np.array(neutral)
    pos = surface_take(bvh, neutral, slider=None)
    u, vv, _w = project2d.front_basis("+X")
    px = np.stack([pos @ u, pos @ vv], -1) * 200 + 300
    tr = Track(names=NAMES, positions=px, rate=30.0)
    got, _ = retarget2d.lift(ob, tr, 0, depth="SURFACE", view_axis="+X", feature_points=dict(zip(NAMES, neutral)))
    size = float(np.ptp(pos, axis=(0, 1)).max())
    assert rel(got, pos, size) < 1e-5


def test_mesh_without_faces_falls_back_to_zero_depth(scene):
    v, _polys = head_verts()
    me = bpy.data.meshes.new("Cloud")
    me.from_pydata([tuple(p) for p in v], [], [])
    ob = bpy.data.objects.new("Cloud", me)
    scene.collection.objects.link(ob)
    activate(ob)
    src = make_head(scene, "Ref")
    neutral, pos, _bvh = generic_take(src)
    tr = Track(names=NAMES, positions=to_pixels(pos), rate=30.0)
    got, notes = retarget2d.lift(ob, tr, 0, depth="SURFACE", feature_points=dict(zip(NAMES, neutral)))
    assert any("no faces" in n for n in notes)
    size = float(np.ptp(pos, axis=(0, 1)).max())
    assert rel(got[..., [0, 2]], pos[..., [0, 2]], size) < 1e-9
    np.testing.assert_allclose(got[..., 1], np.broadcast_to(neutral[:, 1], got.shape[:2]))
    # Without feature points either, the box fit snaps them to the front vertices.
    r = retarget2d.lift_details(ob, tr, 0, feature_points={})
    rest = pipeline.rest_positions(ob)
    assert all(np.linalg.norm(rest - p, axis=1).min() < 1e-12 for p in r.feature_points)


def test_bad_input_is_refused(scene, tmp_path):
    ob = make_head(scene)
    neutral, pos, _bvh = generic_take(ob)
    px = to_pixels(pos)
    tr = Track(names=NAMES, positions=px, rate=30.0)
    with pytest.raises(FaceLBSError, match="needs a 2D track"):
        retarget2d.lift(ob, Track(names=NAMES, positions=pos, rate=30.0), 0)
    with pytest.raises(FaceLBSError, match="depth must be one of SURFACE, ZERO"):
        retarget2d.lift(ob, tr, 0, depth="DEEP")
    with pytest.raises(FaceLBSError, match="front axis"):
        retarget2d.lift(ob, tr, 0, view_axis="Q")
    with pytest.raises(FaceLBSError, match="outside the take"):
        retarget2d.lift(ob, tr, F)
    with pytest.raises(FaceLBSError, match="at least 2 markers"):
        retarget2d.lift(ob, Track(names=["A"], positions=px[:, :1], rate=30.0), 0)
    with pytest.raises(FaceLBSError, match="both map to"):
        retarget2d.lift(ob, tr, 0, mapping={NAMES[0]: "X", NAMES[1]: "X"})
    # Too few stable markers in the take: a note, no stabilization.
    _p, notes = retarget2d.lift(ob, tr, 0, stable="M00, Nope")
    assert any("Nope" in n for n in notes) and any("needs 2 or more stable markers" in n for n in notes)
    # Through the operator: one clear error, nothing imported.
    ob.facelbs_mapping.depth_2d = "SURFACE"
    p = ob.facelbs_mapping.pairs.add()
    p.marker, p.feature_point = NAMES[1], NAMES[0]
    q = ob.facelbs_mapping.pairs.add()
    q.marker, q.feature_point = NAMES[2], NAMES[0]
    csv = write_wide_csv(tmp_path / "clash.csv", NAMES, px, rate=30.0)
    activate(ob)
    with pytest.raises(RuntimeError, match="clash.csv.*both map to feature point 'M00'"):
        bpy.ops.facelbs.import_track(filepath=str(csv), align="AUTO", reduce_keys=False)
    assert not ob.facelbs.has_track and not pipeline.marker_empties(ob)
