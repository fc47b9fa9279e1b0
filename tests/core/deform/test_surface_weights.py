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
    assert geo.full[probe, 0] < 1e-3 and geo.full[probe, 1] > 0.5
    assert euc.full[probe, 0] > 0.3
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
