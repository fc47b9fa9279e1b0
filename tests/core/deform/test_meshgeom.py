"""meshgeom: exact closest points and ray casting against brute force, OBJ reading."""

import numpy as np
import pytest

from addon.core.deform import meshgeom as mg
from addon.core.errors import FaceLBSError


def brute_closest(points, verts, tris):
    """Distance from each point to the mesh: every point against every triangle."""
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    n, k = len(tris), len(points)
    q = mg.closest_on_triangles(
        np.repeat(points, n, axis=0), np.tile(a, (k, 1)), np.tile(b, (k, 1)), np.tile(c, (k, 1))
    )
    d = np.linalg.norm(q - np.repeat(points, n, axis=0), axis=1).reshape(k, n)
    return d.min(axis=1), d.argmin(axis=1)


def brute_point_triangle(p, a, b, c, samples=400):
    """Independent check of one point-triangle distance: densely sampled triangle, then local refinement."""
    u, v = np.meshgrid(np.linspace(0, 1, samples), np.linspace(0, 1, samples))
    keep = u + v <= 1
    pts = a + u[keep, None] * (b - a) + v[keep, None] * (c - a)
    return np.linalg.norm(pts - p, axis=1).min()


def brute_rays(origins, directions, verts, tris):
    """Distance to the first hit of each ray: each ray against every triangle (Moller-Trumbore, numpy)."""
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    e1, e2 = b - a, c - a
    out = np.full(len(origins), np.inf)
    for i, (o, d) in enumerate(zip(origins, directions)):
        d = d / np.linalg.norm(d)
        pv = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, pv)
        with np.errstate(divide="ignore", invalid="ignore"):
            tv = o - a
            u = np.einsum("ij,ij->i", tv, pv) / det
            qv = np.cross(tv, e1)
            v = qv @ d / det
            s = np.einsum("ij,ij->i", e2, qv) / det
            ok = (np.abs(det) > 1e-14) & (u >= 0) & (v >= 0) & (u + v <= 1) & (s >= 0)
        if ok.any():
            out[i] = s[ok].min()
    return out


def grid_mesh(n=12, size=2.0):
    x, y = np.meshgrid(np.linspace(-size, size, n), np.linspace(-size, size, n), indexing="ij")
    z = 0.3 * np.sin(x) * np.cos(y)
    verts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    tris = np.concatenate([np.stack([a, a + n, a + n + 1], 1), np.stack([a, a + n + 1, a + 1], 1)])
    return verts, tris


def test_closest_on_triangles_matches_dense_sampling():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b, c = rng.normal(size=(3, 3))
        p = rng.normal(size=3) * 2
        q = mg.closest_on_triangles(p[None], a[None], b[None], c[None])[0]
        d = np.linalg.norm(q - p)
        ref = brute_point_triangle(p, a, b, c)
        # Sampling overestimates by at most the sample spacing; the exact answer is never larger.
        assert d <= ref + 1e-12
        assert ref - d < 0.02 * max(np.linalg.norm(b - a), np.linalg.norm(c - a))
        # q lies on the triangle: barycentric coordinates in [0, 1].
        m = np.stack([b - a, c - a], axis=1)
        uv = np.linalg.lstsq(m, q - a, rcond=None)[0]
        assert uv.min() >= -1e-9 and uv.sum() <= 1 + 1e-9
        np.testing.assert_allclose(a + m @ uv, q, atol=1e-9)


def test_closest_points_exact_on_random_soup_with_big_triangles():
    # Small random triangles plus a few huge ones: the nearest vertices are often on small
    # triangles while the closest surface point is inside a big one.
    rng = np.random.default_rng(1)
    small = rng.uniform(-1, 1, (600, 3))
    big = np.array([[-6, -6, 0], [6, -6, 0], [0, 6, 0], [-6, 0, -3], [6, 0, -3], [0, 0, 6.0]])
    verts = np.vstack([small, big])
    tris = np.vstack([rng.integers(0, 600, (400, 3)), 600 + np.array([[0, 1, 2], [3, 4, 5]])])
    # A degenerate (zero-area) triangle and a needle.
    verts = np.vstack([verts, [[3, 3, 3], [3, 3, 3], [4, 3, 3]], [[-3, 2, 1], [-2, 2, 1], [-1, 2, 1]]])
    tris = np.vstack([tris, [[606, 607, 608], [609, 610, 611]]])
    pts = rng.uniform(-4, 4, (500, 3))
    closest, tri, dist = mg.closest_points(pts, verts, tris)
    ref_d, _ = brute_closest(pts, verts, tris)
    np.testing.assert_allclose(dist, ref_d, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(closest - pts, axis=1), dist, atol=1e-12)
    # The reported triangle really contains the reported point at that distance.
    t = tris[tri]
    q = mg.closest_on_triangles(pts, verts[t[:, 0]], verts[t[:, 1]], verts[t[:, 2]])
    np.testing.assert_allclose(q, closest, atol=1e-12)
    # Some answers do come from the big triangles (the case the exact pass exists for).
    assert np.isin(tri, [400, 401]).sum() > 50
    # Without the exact pass those would be wrong for many points.
    _, _, d_fast = mg.closest_points(pts, verts, tris, index=mg.MeshIndex(verts, tris), exact=False)
    assert (d_fast > ref_d + 1e-9).sum() > 10


def test_closest_points_on_a_surface_mesh():
    verts, tris = grid_mesh()
    idx = mg.MeshIndex(verts, tris)
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(-2.5, 2.5, (300, 2)), rng.uniform(-1, 1, 300)])
    c, tri, d = idx.closest_points(pts)
    ref_d, _ = brute_closest(pts, verts, tris)
    np.testing.assert_allclose(d, ref_d, atol=1e-12)
    # Points on the surface are at distance 0 and map to themselves.
    bary = rng.dirichlet([1, 1, 1], 50)
    t = rng.integers(0, len(tris), 50)
    on = np.einsum("kj,kji->ki", bary, verts[tris[t]])
    c2, _, d2 = idx.closest_points(on)
    assert d2.max() < 1e-12
    np.testing.assert_allclose(c2, on, atol=1e-12)


def test_point_cloud_falls_back_to_nearest_vertex():
    rng = np.random.default_rng(3)
    verts = rng.normal(size=(200, 3))
    pts = rng.normal(size=(40, 3))
    c, tri, d = mg.closest_points(pts, verts, np.zeros((0, 3), dtype=int))
    ref = np.linalg.norm(pts[:, None] - verts[None], axis=2)
    np.testing.assert_allclose(d, ref.min(axis=1), atol=1e-12)
    np.testing.assert_array_equal(c, verts[ref.argmin(axis=1)])
    assert (tri == -1).all()


def test_ray_cast_matches_brute_force():
    rng = np.random.default_rng(4)
    verts = rng.uniform(-1, 1, (300, 3))
    tris = rng.integers(0, 300, (250, 3))
    origins = rng.uniform(-3, 3, (150, 3))
    # Half the rays aimed inside a triangle (so many hit), half random.
    aim = np.einsum("kj,kji->ki", rng.dirichlet([2, 2, 2], 75), verts[tris[rng.integers(0, 250, 75)]])
    dirs = np.vstack([aim - origins[:75], rng.normal(size=(75, 3))])
    pts, hit, tri, dist = mg.ray_cast(origins, dirs, verts, tris)
    ref = brute_rays(origins, dirs, verts, tris)
    assert hit.sum() > 40
    np.testing.assert_array_equal(hit, np.isfinite(ref))
    np.testing.assert_allclose(dist[hit], ref[hit], atol=1e-9)
    unit = dirs / np.linalg.norm(dirs, axis=1)[:, None]
    np.testing.assert_allclose(pts[hit], origins[hit] + dist[hit, None] * unit[hit], atol=1e-12)
    assert np.isnan(pts[~hit]).all() and (tri[~hit] == -1).all() and np.isinf(dist[~hit]).all()
    # The hit point lies on the reported triangle.
    t = tris[tri[hit]]
    q = mg.closest_on_triangles(pts[hit], verts[t[:, 0]], verts[t[:, 1]], verts[t[:, 2]])
    assert np.linalg.norm(q - pts[hit], axis=1).max() < 1e-9


def test_ray_cast_on_a_big_mesh_max_dist_and_sides():
    verts, tris = grid_mesh(n=120, size=3.0)  # 28,322 triangles
    idx = mg.MeshIndex(verts, tris)
    rng = np.random.default_rng(5)
    xy = rng.uniform(-2.9, 2.9, (60, 2))
    above = np.column_stack([xy, np.full(60, 5.0)])
    down = np.tile([0.0, 0.0, -1.0], (60, 1))
    pts, hit, tri, dist = idx.ray_cast(above, down)
    assert hit.all()
    # Straight down onto z = f(x, y): the hit is within the mesh's linear interpolation error of f.
    np.testing.assert_allclose(pts[:, :2], xy, atol=1e-12)
    np.testing.assert_allclose(pts[:, 2], 0.3 * np.sin(xy[:, 0]) * np.cos(xy[:, 1]), atol=2e-3)
    # Exact against brute force, also for slanted rays.
    np.testing.assert_allclose(dist, brute_rays(above, down, verts, tris), atol=1e-9)
    slant = down + np.column_stack([rng.uniform(-0.5, 0.5, (60, 2)), np.zeros(60)])
    _, hit_s, _, dist_s = idx.ray_cast(above, slant)
    ref = brute_rays(above, slant, verts, tris)
    np.testing.assert_array_equal(hit_s, np.isfinite(ref))
    np.testing.assert_allclose(dist_s[hit_s], ref[hit_s], atol=1e-9)
    # max_dist: too short to reach the surface.
    _, hit2, _, _ = idx.ray_cast(above, down, max_dist=4.0)
    assert not hit2.any()
    # Rays pointing away never hit; a ray starting below sees the back side.
    assert not idx.ray_cast(above, -down)[1].any()
    below = above - [0, 0, 10.0]
    assert idx.ray_cast(below, -down)[1].all()
    # Grid triangles wind counter-clockwise seen from +z: from below they are back faces.
    assert not idx.ray_cast(below, -down, two_sided=False)[1].any()
    assert idx.ray_cast(above, down, two_sided=False)[1].all()


def test_many_parallel_rays_match_brute_force():
    # 256+ rays along one direction go through the shadow grid instead of the sphere tree.
    rng = np.random.default_rng(6)
    small = rng.uniform(-1, 1, (400, 3))
    big = np.array([[-4, -4, -0.5], [4, -4, -0.5], [0, 4, 0.5]])
    verts = np.vstack([small, big])
    tris = np.vstack([rng.integers(0, 400, (300, 3)), [[400, 401, 402]]])
    d = np.array([0.3, -0.2, -1.0])
    origins = np.column_stack([rng.uniform(-5, 5, (400, 2)), np.full(400, 6.0)])
    dirs = np.tile(d, (400, 1))
    idx = mg.MeshIndex(verts, tris)
    pts, hit, tri, dist = idx.ray_cast(origins, dirs)
    ref = brute_rays(origins, dirs, verts, tris)
    assert 50 < hit.sum() < 400  # some rays miss the big triangle's shadow
    np.testing.assert_array_equal(hit, np.isfinite(ref))
    np.testing.assert_allclose(dist[hit], ref[hit], atol=1e-9)
    # The sphere tree (fewer rays at a time) gives the same answers.
    parts = [idx.ray_cast(origins[s : s + 100], dirs[s : s + 100]) for s in range(0, 400, 100)]
    np.testing.assert_array_equal(np.concatenate([p[2] for p in parts]), tri)
    # Front faces only: the grid path honours the winding too.
    _, hit1, _, dist1 = idx.ray_cast(origins, dirs, two_sided=False)
    parts = [idx.ray_cast(origins[s : s + 100], dirs[s : s + 100], two_sided=False) for s in range(0, 400, 100)]
    np.testing.assert_array_equal(np.concatenate([p[1] for p in parts]), hit1)
    np.testing.assert_array_equal(np.concatenate([p[3] for p in parts]), dist1)
    # Skipping back faces only ever finds a hit farther along (or none); here some rays see one.
    assert np.all(dist1[hit] >= dist[hit]) and np.sum(dist1[hit] > dist[hit] + 1e-9) > 5


def test_ray_through_a_shared_edge_hits():
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    # Along the diagonal shared by both triangles.
    o = np.array([[0.3, 0.3, 1.0], [0.0, 0.0, 1.0], [0.5, 0.5, -1.0]])
    d = np.array([[0, 0, -1.0], [0, 0, -1.0], [0, 0, 1.0]])
    pts, hit, tri, dist = mg.ray_cast(o, d, verts, tris)
    assert hit.all()
    np.testing.assert_allclose(dist, [1.0, 1.0, 1.0])


def test_bad_input_errors():
    verts, tris = grid_mesh(n=4)
    with pytest.raises(FaceLBSError, match="refers to vertex"):
        mg.MeshIndex(verts, tris + 100)
    with pytest.raises(FaceLBSError, match=r"\(n, 3\)"):
        mg.MeshIndex(verts[:, :2], tris)
    idx = mg.MeshIndex(verts, tris)
    with pytest.raises(FaceLBSError, match="finite"):
        idx.closest_points([[np.nan, 0, 0]])
    with pytest.raises(FaceLBSError, match="zero direction"):
        idx.ray_cast([[0, 0, 1.0]], [[0, 0, 0.0]])
    with pytest.raises(FaceLBSError, match="2 ray origins but 1"):
        idx.ray_cast(np.zeros((2, 3)), np.ones((1, 3)))


def test_load_obj(tmp_path):
    p = tmp_path / "quad.obj"
    p.write_text(
        "# a quad, a triangle with negative indices, texture/normal forms\n"
        "o thing\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\n"
        "f 1/1/1 2/1/1 3/1/1 4/1/1\nv 0 0 1\nf -1 1//1 2\n"
    )
    verts, tris = mg.load_obj(p)
    assert verts.shape == (5, 3)
    np.testing.assert_array_equal(tris, [[0, 1, 2], [0, 2, 3], [4, 0, 1]])
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n")
    with pytest.raises(FaceLBSError, match=r"bad.obj, line 4, column 4: vertex index 7 is out of range"):
        mg.load_obj(bad)
    bad.write_text("v 0 0 zero\n")
    with pytest.raises(FaceLBSError, match="line 1"):
        mg.load_obj(bad)
    with pytest.raises(FaceLBSError, match="cannot open"):
        mg.load_obj(tmp_path / "missing.obj")


def test_load_real_meshes(shared_data):
    verts, tris = mg.load_obj(shared_data / "meshes" / "mediapipe_canonical_face_model.obj")
    assert verts.shape == (468, 3) and tris.shape == (898, 3)
    # It looks along +Z with +Y up: the nose tip (vertex 1) is the front-most point, the chin
    # (152) the lowest, and the outward normals face +Z on average.
    assert np.argmax(verts[:, 2]) in (1, 4) and np.argmin(verts[:, 1]) == 152
    assert mg.vertex_normals(verts, tris).mean(axis=0)[2] > 0.5
    verts, tris = mg.load_obj(shared_data / "meshes" / "ictfacekit_generic_neutral_mesh.obj")
    assert verts.shape == (26719, 3)
    assert len(tris) > 50000  # mostly quads, triangulated
