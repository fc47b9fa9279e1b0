"""GEODESIC clustering and SMOOTH weights: range, sum, continuity, locality, unreachable parts."""

import numpy as np
import pytest

from addon.core.deform import lbs, surface_weights, weights
from addon.core.errors import FaceLBSError


def grid(k, size=1.0, slit=None):
    """A k x k vertex grid in the XY plane (quads as edges). slit=(row, c0, c1): no edges between
    row and row+1 for columns c0..c1, a cut like a closed mouth."""
    u = np.linspace(0.0, size, k)
    x, y = np.meshgrid(u, u)  # vertex (r, c) = index r * k + c, y = row
    verts = np.stack([x.ravel(), y.ravel(), np.zeros(k * k)], axis=1)
    q = np.arange(k * k).reshape(k, k)
    horiz = np.stack([q[:, :-1].ravel(), q[:, 1:].ravel()], axis=1)
    vert = np.stack([q[:-1].ravel(), q[1:].ravel()], axis=1)
    if slit is not None:
        row, c0, c1 = slit
        cut = np.zeros((k - 1, k), dtype=bool)
        cut[row, c0 : c1 + 1] = True
        vert = vert[~cut.ravel()]
    return verts, np.concatenate([horiz, vert]), q


def with_island(verts, edges, offset=(0.0, 0.0, 0.2)):
    """Append a disconnected copy of a small 3x3 patch (an 'eyeball') floating over the grid."""
    k = 3
    u = np.linspace(0.4, 0.6, k)
    x, y = np.meshgrid(u, u)
    isl = np.stack([x.ravel(), y.ravel(), np.zeros(k * k)], axis=1) + offset
    q = np.arange(k * k).reshape(k, k) + len(verts)
    e = np.concatenate(
        [np.stack([q[:, :-1].ravel(), q[:, 1:].ravel()], 1), np.stack([q[:-1].ravel(), q[1:].ravel()], 1)]
    )
    return np.concatenate([verts, isl]), np.concatenate([edges, e]), q.ravel()


def markers(q, cells):
    return np.array([q[r, c] for r, c in cells])


CELLS = [
    (5, 5),
    (5, 20),
    (5, 35),
    (20, 5),
    (20, 20),
    (20, 35),
    (35, 5),
    (35, 20),
    (35, 35),
    (12, 12),
    (28, 28),
    (12, 28),
    (28, 12),
]


@pytest.fixture(scope="module")
def smooth_grid():
    verts, edges, q = grid(41)
    verts, edges, island = with_island(verts, edges)
    mk = markers(q, CELLS)
    cw = weights.build_clusters(verts, verts[mk], falloff="SMOOTH", method="GEODESIC", edges=edges)
    return verts, edges, q, island, mk, cw


def test_range_sum_and_own_feature_point(smooth_grid):
    verts, edges, q, island, mk, cw = smooth_grid
    w = cw.full
    assert w.shape == (len(verts), len(mk))
    assert w.min() >= 0.0 and w.max() <= 1.0
    assert w.sum(axis=1).max() <= 1.0 + 1e-12
    np.testing.assert_array_equal(w[mk], np.eye(len(mk)))  # exactly 1 at its own, 0 at the others
    np.testing.assert_array_equal(cw.centroid_index, mk)
    np.testing.assert_array_equal(cw.labels[mk], np.arange(len(mk)))
    # Inside the marker net the weights are a partition of unity: a rigid move is reproduced.
    inner = q[8:33, 8:33].ravel()
    np.testing.assert_allclose(w[inner].sum(axis=1), 1.0, atol=1e-12)
    # Weights really blend: midway between two markers both have weight.
    mid = q[5, 12]
    assert w[mid, 0] > 0.2 and w[mid, 1] > 0.2


def test_continuity_no_seams(smooth_grid):
    # Lipschitz-continuous weights: the largest jump over an edge shrinks with the edge
    # length (a seam would not). Same markers on a grid twice as fine.
    verts, edges, q, island, mk, cw = smooth_grid
    jump = np.abs(cw.full[edges[:, 0]] - cw.full[edges[:, 1]]).max()
    v2, e2, q2 = grid(81)
    mk2 = markers(q2, [(2 * r, 2 * c) for r, c in CELLS])
    cw2 = weights.build_clusters(v2, v2[mk2], falloff="SMOOTH", method="GEODESIC", edges=e2)
    jump2 = np.abs(cw2.full[e2[:, 0]] - cw2.full[e2[:, 1]]).max()
    assert jump < 0.3
    assert jump2 < 0.65 * jump
    # The paper's hard clusters jump by about a full weight at cluster borders.
    paper = weights.build_clusters(verts, verts[mk], falloff="LINEAR").dense()[:, :, 0]
    assert np.abs(paper[edges[:, 0]] - paper[edges[:, 1]]).max() > 2 * jump


def test_locality(smooth_grid):
    verts, edges, q, island, mk, cw = smooth_grid
    w0 = cw.full[:, 0]  # the marker at (5, 5)
    assert w0[q[35, 35]] == 0.0 and w0[q[40, 40]] == 0.0
    far = verts[:, 0] + verts[:, 1] > 1.2  # the far half of the "face"
    assert np.all(w0[far] == 0.0)
    support = np.flatnonzero(w0 > 0)
    assert 0 < len(support) < 0.5 * len(verts)


def test_unreachable_parts_get_nothing(smooth_grid):
    verts, edges, q, island, mk, cw = smooth_grid
    assert np.all(cw.full[island] == 0.0)
    assert np.all(cw.labels[island] == -1)
    # A marker on the island moves the island only (and all of it).
    mk2 = np.append(mk, island[4])
    cw2 = weights.build_clusters(verts, verts[mk2], falloff="SMOOTH", method="GEODESIC", edges=edges)
    np.testing.assert_allclose(cw2.full[island, -1], 1.0)
    assert np.all(cw2.full[: len(verts) - len(island), -1] == 0.0)
    # Hard geodesic clusters: the island has no cluster either.
    hard = weights.build_clusters(verts, verts[mk], falloff="PAPER_AXIS", method="GEODESIC", edges=edges)
    assert np.all(hard.labels[island] == -1) and np.all(hard.dense()[island] == 0.0)


def test_slit_separates_lips():
    # A closed "mouth": the rows 19 and 20 touch but are not connected for columns 5..35.
    verts, edges, q = grid(41, slit=(19, 5, 35))
    lower, upper = q[18, 20], q[23, 20]
    mk = np.array([lower, upper, q[5, 5], q[35, 35], q[5, 35], q[35, 5], q[20, 0], q[20, 40]])
    probe = q[20, 20]  # just above the slit: Euclidean-nearer to the lower marker
    assert np.linalg.norm(verts[probe] - verts[lower]) < np.linalg.norm(verts[probe] - verts[upper])
    geo = weights.build_clusters(verts, verts[mk], falloff="SMOOTH", method="GEODESIC", edges=edges)
    euc = weights.build_clusters(verts, verts[mk], falloff="SMOOTH", method="EUCLIDEAN", edges=edges)
    # Connected only around the slit's ends: next to nothing from the other side.
    assert geo.full[probe, 0] < 0.01 and geo.full[probe, 1] > 0.5
    assert euc.full[probe, 0] > 0.15
    hard = weights.build_clusters(verts, verts[mk], falloff="LINEAR", method="GEODESIC", edges=edges)
    assert hard.labels[probe] == 1
    assert weights.build_clusters(verts, verts[mk], falloff="LINEAR").labels[probe] == 0


def test_mask_still_applies():
    verts, edges, q = grid(31)
    mask = verts[:, 0] < 0.7
    mk = markers(q, [(5, 5), (15, 5), (25, 5), (5, 15), (15, 15), (25, 15)])
    for falloff in ("SMOOTH", "LINEAR", "PAPER_AXIS"):
        cw = weights.build_clusters(verts, verts[mk], falloff=falloff, method="GEODESIC", edges=edges, mask=mask)
        assert np.all(cw.dense()[~mask] == 0.0), falloff
        assert np.all(cw.labels[~mask] == -1), falloff
    # A feature point outside the mask snaps inside it.
    cw = weights.build_clusters(verts, [[0.9, 0.5, 0.0]], falloff="SMOOTH", method="GEODESIC", edges=edges, mask=mask)
    assert mask[cw.centroid_index[0]]


def test_cluster_weights_interface(smooth_grid):
    verts, edges, q, island, mk, cw = smooth_grid
    assert "SMOOTH" in weights.FALLOFFS and "GEODESIC" in weights.METHODS
    assert weights.group_names("Jaw", "SMOOTH") == ["FP.Jaw"]
    np.testing.assert_array_equal(cw.group_values(3, 0), cw.full[:, 3])
    d = cw.dense()
    assert d.shape == (len(verts), len(mk), 3)
    rng = np.random.default_rng(0)
    dF = rng.normal(size=(len(mk), 3))
    np.testing.assert_allclose(lbs.offsets(d, dF), cw.full @ dF, atol=1e-12)
    inside = cw.labels >= 0
    np.testing.assert_allclose(cw.weights[inside, 0], cw.full[inside].max(axis=1))
    # The old interface still works unchanged.
    old = weights.build_clusters(verts, verts[mk], falloff="LINEAR")
    assert old.full is None and old.weights.shape == (len(verts), 1)


def test_triangles_as_connectivity():
    verts, edges, q = grid(21)
    quads = np.stack([q[:-1, :-1], q[:-1, 1:], q[1:, 1:], q[1:, :-1]], axis=-1).reshape(-1, 4)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    mk = markers(q, [(3, 3), (3, 17), (17, 3), (17, 17), (10, 10)])
    cw = weights.build_clusters(verts, verts[mk], falloff="SMOOTH", method="GEODESIC", tris=tris)
    np.testing.assert_array_equal(cw.full[mk], np.eye(5))
    assert cw.full.sum(axis=1).max() <= 1.0 + 1e-12


def test_duplicate_feature_points():
    verts, edges, q = grid(21)
    mk = markers(q, [(3, 3), (3, 3), (17, 17), (10, 10)])
    cw = weights.build_clusters(verts, verts[mk], falloff="SMOOTH", method="GEODESIC", edges=edges)
    assert np.all(cw.full[:, 0] == 0.0)  # the second one on the vertex owns it, as in fp-NN
    assert cw.full[q[3, 3], 1] == 1.0
    assert np.isfinite(cw.full).all() and cw.full.sum(axis=1).max() <= 1.0 + 1e-12


def test_errors():
    verts, edges, q = grid(11)
    fp = verts[[0, 60]]
    with pytest.raises(FaceLBSError, match="connectivity"):
        weights.build_clusters(verts, fp, falloff="SMOOTH")
    with pytest.raises(FaceLBSError, match="connectivity"):
        weights.build_clusters(verts, fp, method="GEODESIC")
    with pytest.raises(FaceLBSError, match=r"refers to vertex \[5, 121\]"):
        weights.build_clusters(verts, fp, falloff="SMOOTH", edges=np.array([[0, 1], [5, 121]]))
    with pytest.raises(FaceLBSError, match="edges must be"):
        weights.build_clusters(verts, fp, method="GEODESIC", edges=np.zeros((3, 3), dtype=int))
    with pytest.raises(FaceLBSError, match="unknown clustering method"):
        weights.build_clusters(verts, fp, method="HEAT", edges=edges)
    with pytest.raises(FaceLBSError, match="mask has shape"):
        weights.build_clusters(verts, fp, falloff="SMOOTH", edges=edges, mask=np.ones(5, bool))


def test_smooth_weights_formula():
    # Two markers on a line graph: the weights follow psi_j = (1 - d/R)_+ / d^2, normalised.
    n = 11
    verts = np.stack([np.linspace(0, 1, n), np.zeros(n), np.zeros(n)], axis=1)
    edges = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    g = surface_weights.mesh_graph(verts, edges)
    dist, radius = surface_weights.marker_distances(verts, g, np.array([0, 10]))
    np.testing.assert_allclose(radius, [1.0, 1.0])
    w = surface_weights.smooth_weights(dist, radius, np.array([0, 10]))
    x = verts[1:10, 0]
    p0, p1 = (1 - x) / x**2, x / (1 - x) ** 2
    np.testing.assert_allclose(w[1:10, 0], p0 / (p0 + p1), atol=1e-12)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)


def jittered_grid(k, amount=0.3, seed=0):
    """grid(k) with every vertex moved by up to ``amount`` of a cell in the plane: edge paths zigzag."""
    verts, edges, q = grid(k)
    step = 1.0 / (k - 1)
    verts = verts + np.random.default_rng(seed).uniform(-amount, amount, size=verts.shape) * step * [1, 1, 0]
    return verts, edges, q


def laplacian_p99(w, edges):
    """p99 over vertices and columns of |w - mean of its neighbours|."""
    n = len(w)
    total, count = np.zeros_like(w), np.zeros(n)
    for a, b in ((0, 1), (1, 0)):
        np.add.at(total, edges[:, a], w[edges[:, b]])
        np.add.at(count, edges[:, a], 1.0)
    return float(np.percentile(np.abs(w - total / count[:, None]), 99))


@pytest.mark.parametrize("seed", [0, 1])
def test_smooth_has_no_vertex_scale_noise(seed):
    # Edge-path distances zigzag over an irregular mesh and the Shepard weights inherit it, with a kink at
    # each support's edge; the diffusion takes both out and keeps the weights' shape.
    verts, edges, q = jittered_grid(61, seed=seed)
    mk = markers(q, [(r, c) for r in (8, 23, 38, 52) for c in (8, 23, 38, 52)])
    smooth = weights.build_clusters(verts, verts[mk], falloff="SMOOTH", method="GEODESIC", edges=edges).full
    shepard = weights.build_clusters(verts, verts[mk], falloff="SHEPARD", method="GEODESIC", edges=edges).full
    assert laplacian_p99(smooth, edges) < 0.5 * laplacian_p99(shepard, edges)
    inner = q[10:51, 10:51].ravel()
    assert np.abs(smooth[inner] - shepard[inner]).max() < 0.25  # the same weights, less noise
    assert smooth.min() >= 0.0 and smooth.max() <= 1.0 and smooth.sum(axis=1).max() <= 1.0 + 1e-12
    np.testing.assert_array_equal(smooth[mk], np.eye(len(mk)))
    np.testing.assert_allclose(smooth[inner].sum(axis=1), 1.0, atol=1e-9)  # a partition of unity inside


def test_rest_fade_by_marker_spacing():
    # Full weight within one marker spacing of the nearest marker, none beyond two.
    verts, edges, q = grid(81)
    mk = markers(q, [(r, c) for r in (30, 40, 50) for c in (30, 40, 50)])  # spacing 10 cells
    cw = weights.build_clusters(verts, verts[mk], falloff="SMOOTH", method="GEODESIC", edges=edges)
    total = cw.full.sum(axis=1)
    # The net: the weights sum to 1 but for what the diffusion brings in from the fade 10 rings away.
    assert total[q[30:51, 30:51]].min() > 0.995 and total.max() <= 1.0 + 1e-12
    assert total[q[40, 57]] > 0.9  # 7 cells from (40, 50): inside, a little of the fade diffused in
    assert total[q[40, 75]] == 0.0 and total[q[5, 5]] == 0.0  # 25 cells and more: at rest
    assert 0.05 < total[q[40, 65]] < 0.95  # 15 cells: fading
    assert cw.field.spacing == pytest.approx(10 / 80, rel=1e-6)


def test_diffuse_solves_the_system_with_held_rows():
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    verts, edges, q = grid(15)
    g = surface_weights.mesh_graph(verts, edges)
    rng = np.random.default_rng(3)
    x0 = rng.uniform(size=(len(verts), 2))
    held = np.array([q[7, 7], q[2, 12]])
    got = surface_weights.diffuse(x0, g, held, rings=2.0, reach=np.inf)
    adj = (g > 0).astype(float)
    lap = sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj
    a = (sp.eye(len(verts)) + 4.0 * lap).tocsr()
    free = np.setdiff1d(np.arange(len(verts)), held)
    want = x0.copy()
    rhs = x0[free] - a[free][:, held] @ x0[held]
    want[free] = spsolve(a[free][:, free].tocsc(), rhs)
    np.testing.assert_allclose(got, want, atol=1e-6)
    np.testing.assert_array_equal(got[held], x0[held])


def test_interpolate_is_exact_at_the_markers():
    verts, edges, q = grid(41)
    mk = markers(q, CELLS)
    cw = weights.build_clusters(verts, verts[mk], falloff="SMOOTH", method="GEODESIC", edges=edges)
    vals = np.linspace(0.0, 1.0, len(mk))
    got = cw.field.interpolate(vals)[:, 0]
    np.testing.assert_allclose(got[mk], vals, atol=1e-12)
    assert got.min() > -0.05 and got.max() < 1.05  # the bumps that make it exact may overshoot a little


def test_smooth_painted_keeps_the_constraints():
    # Noisy strokes on two groups of a slit grid: smoothed, the feature points held, the other group's
    # weight left as it is and winning where the sum would pass 1, nothing across the slit.
    verts, edges, q = grid(41, slit=(19, 5, 35))
    g = surface_weights.mesh_graph(verts, edges)
    fp = np.array([q[10, 20], q[28, 20], q[10, 5]])
    rng = np.random.default_rng(5)
    lower = (np.arange(len(verts)) // 41 <= 19) * rng.uniform(0.3, 1.0, len(verts))  # strokes below the slit
    painted = np.stack([lower, np.zeros(len(verts))], axis=1)
    painted[q[28, 18:23], 1] = 0.9  # a dab above it
    others = np.full(len(verts), 0.5)
    out = surface_weights.smooth_painted(painted, g, held=fp, own=fp[:2], others=others)
    assert laplacian_p99(out[:, :1], edges) < 0.5 * laplacian_p99(painted[:, :1], edges)
    np.testing.assert_array_equal(out[fp], [[1, 0], [0, 1], [0, 0]])
    free = np.setdiff1d(np.arange(len(verts)), fp)
    assert out.min() >= 0 and (out[free].sum(axis=1) + others[free]).max() <= 1.0 + 1e-12
    assert out[q[20, 20], 0] == 0.0  # just above the slit: the lower strokes do not cross it
    far = np.ones(len(verts), bool)
    reach = 2 * surface_weights.REACH + 1  # the diffusion's reach, and the bump's at its feature point
    far[q[28 - reach : 28 + reach + 1, 18 - reach : 23 + reach + 1].ravel()] = False
    assert np.all(out[far, 1] == 0.0) and out[~far, 1].max() > 0.5  # the dab grew a few rings at most
