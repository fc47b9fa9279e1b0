"""fp-NN clustering, paper weights and LBS, checked against the seed paper and first principles."""

import numpy as np
import pytest

from addon.core.deform import lbs, weights
from addon.core.errors import FaceLBSError

# The paper's worked example (Pamungkas et al., tables of section 4).
C = np.array([-0.0150, 0.2096, 0.1195])
A = np.array([-0.0281, 0.2096, 0.1170])
B = np.array([-0.0146, 0.2084, 0.1192])
DF = np.array([0.0100, 0.0060, 0.0078])
A_W, A_NEW = np.array([0.507, 0.999, 0.818]), np.array([-0.0230, 0.2157, 0.1234])
B_W, B_NEW = np.array([0.983, 0.976, 0.981]), np.array([-0.0047, 0.2143, 0.1269])


def scalar_paper_weight(v, c, members):
    """The paper's eq. 2 written out per axis, independently of the library."""
    w = []
    for a in range(3):
        nmax = max(abs(m[a] - c[a]) for m in members)
        w.append(1.0 if nmax == 0 else 1.0 - abs(v[a] - c[a]) / nmax)
    return np.array(w)


def paper_cluster():
    # The paper does not list the cluster's farthest member; pick the one that
    # gives member A the published x and z weights (n_max = n / (1 - w)).
    nmax = np.abs(A - C) / (1 - A_W)
    nmax[1] = 0.0012 / (1 - B_W[1])  # y: from member B (A sits level with C on y)
    far = C + np.array([nmax[0], -nmax[1], nmax[2]])
    other = np.array([10.0, 10.0, 10.0])  # a second feature point, far away, with its own vertex
    verts = np.array([C, A, B, far, other, other + [0.01, 0, 0]])
    return verts, np.array([C, other])


def test_paper_weights_from_first_principles():
    verts, fps = paper_cluster()
    cw = weights.build_clusters(verts, fps, falloff="PAPER_AXIS")
    assert list(cw.labels) == [0, 0, 0, 0, 1, 1]
    assert list(cw.centroid_index) == [0, 4]
    members = verts[:4]
    for i in range(4):
        np.testing.assert_allclose(cw.weights[i], scalar_paper_weight(verts[i], C, members), atol=1e-12)
    np.testing.assert_allclose(cw.weights[0], 1.0)  # the centroid itself
    # The published weights, to the paper's printed precision.
    np.testing.assert_allclose(cw.weights[1], A_W, atol=1.5e-3)
    np.testing.assert_allclose(cw.weights[2], B_W, atol=5e-3)


def test_paper_new_coordinates():
    # v' = v + w * dF with the published weights gives the published coordinates.
    np.testing.assert_allclose(A + A_W * DF, A_NEW, atol=1.5e-4)
    np.testing.assert_allclose(B + B_W * DF, B_NEW, atol=1.5e-4)
    # And through the library's LBS on the computed weights.
    verts, fps = paper_cluster()
    cw = weights.build_clusters(verts, fps, falloff="PAPER_AXIS")
    moved = lbs.deform(verts, cw.dense(), np.array([DF, [0, 0, 0]]))
    np.testing.assert_allclose(moved[1], A + cw.weights[1] * DF, atol=1e-12)
    np.testing.assert_allclose(moved[1], A_NEW, atol=2e-4)
    np.testing.assert_allclose(moved[2], B_NEW, atol=2e-4)
    np.testing.assert_allclose(moved[0], C + DF, atol=1e-12)  # the centroid follows its marker exactly


def test_fp_nn_matches_brute_force_and_mask():
    rng = np.random.default_rng(3)
    verts = rng.normal(size=(2000, 3))
    fps = rng.normal(size=(17, 3))
    labels = weights.fp_nn_labels(verts, fps)
    d = np.linalg.norm(verts[:, None] - fps[None], axis=2)
    np.testing.assert_array_equal(labels, d.argmin(axis=1))
    mask = verts[:, 0] > 0
    lm = weights.fp_nn_labels(verts, fps, mask)
    assert (lm[~mask] == -1).all()
    np.testing.assert_array_equal(lm[mask], labels[mask])


def test_weight_properties_and_single_member_axis():
    rng = np.random.default_rng(5)
    verts = rng.uniform(-1, 1, size=(5000, 3))
    fps = rng.uniform(-1, 1, size=(12, 3))
    for falloff in ("PAPER_AXIS", "LINEAR"):
        cw = weights.build_clusters(verts, fps, falloff=falloff)
        assert cw.weights.min() >= 0 and cw.weights.max() <= 1
        np.testing.assert_allclose(cw.weights[cw.centroid_index], 1.0)
        # each cluster's farthest member on an axis has weight 0 there
        for j in range(len(fps)):
            m = cw.labels == j
            assert np.isclose(cw.weights[m].min(axis=0), 0.0).all()
        dense = cw.dense()
        assert dense.shape == (5000, 12, 3)
        # one cluster per vertex: at most one non-zero marker per vertex and axis
        assert ((dense > 0).sum(axis=1) <= 1).all()
    # a cluster of one vertex (n_max = 0) gets weight 1 on every axis
    verts = np.array([[0.0, 0, 0], [5, 5, 5], [5.1, 5, 5]])
    cw = weights.build_clusters(verts, [[0, 0, 0], [5, 5, 5]], falloff="PAPER_AXIS")
    np.testing.assert_allclose(cw.weights[0], 1.0)
    np.testing.assert_allclose(cw.weights[2], [0.0, 1.0, 1.0])


def test_linear_weights_isotropic():
    verts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 4]])
    cw = weights.build_clusters(verts, [[0, 0, 0]], falloff="LINEAR")
    np.testing.assert_allclose(cw.weights[:, 0], [1.0, 0.75, 0.5, 0.0])
    assert cw.dense().shape == (4, 1, 3)


def test_mask_keeps_vertices_out():
    verts = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.05, 0, 0]])
    mask = np.array([True, True, True, False])
    cw = weights.build_clusters(verts, [[0.06, 0, 0]], mask=mask)
    assert cw.centroid_index[0] in (0, 1)  # the masked-out vertex 3 is nearest but not allowed
    assert cw.labels[3] == -1 and (cw.dense()[3] == 0).all()


def test_two_feature_points_on_one_vertex_both_keep_their_centroid():
    verts = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    cw = weights.build_clusters(verts, [[0.0, 0, 0], [0.01, 0, 0], [2, 0, 0]])
    assert len(set(cw.labels[cw.centroid_index])) >= 2


def test_lbs_equals_explicit_sum_and_key_decomposition_is_exact():
    rng = np.random.default_rng(7)
    n, m, f = 300, 9, 40
    verts = rng.normal(size=(n, 3))
    w = rng.uniform(0, 1, size=(n, m, 3))
    pos = rng.normal(size=(f, m, 3))
    dF = lbs.marker_offsets(pos, 4)
    np.testing.assert_allclose(dF[4], 0.0)
    ref = np.zeros((f, n, 3))
    for t in range(f):
        for j in range(m):
            ref[t] += w[:, j, :] * dF[t, j][None, :]
    np.testing.assert_allclose(lbs.offsets(w, dF), ref, atol=1e-12)
    np.testing.assert_allclose(lbs.deform(verts, w, dF[7]), verts + ref[7], atol=1e-12)
    # shape-key form: key (j, a) holds w_ja * s_ja, its value is dF_ja / s_ja in [-1, 1]
    s = lbs.axis_key_scales(dF)
    vals = dF / s[None]
    assert np.abs(vals).max() <= 1 + 1e-12
    recon = np.einsum("nma,fma->fna", w * s[None], vals)
    np.testing.assert_allclose(recon, ref, atol=1e-12)
    # isotropic weights broadcast over the axes
    w1 = w[:, :, :1]
    np.testing.assert_allclose(lbs.offsets(w1, dF[3]), np.einsum("nm,ma->na", w1[:, :, 0], dF[3]))


def test_neutral_array_and_errors():
    pos = np.zeros((3, 2, 3))
    pos[2] = 1
    np.testing.assert_allclose(lbs.marker_offsets(pos, np.ones((2, 3)))[0], -1)
    with pytest.raises(FaceLBSError, match="neutral frame 5"):
        lbs.marker_offsets(pos, 5)
    with pytest.raises(FaceLBSError, match="falloff"):
        weights.build_clusters(np.zeros((3, 3)), np.zeros((1, 3)), falloff="NOPE")
    with pytest.raises(FaceLBSError, match="mask"):
        weights.build_clusters(np.zeros((3, 3)), np.zeros((1, 3)), mask=np.zeros(3, bool))
    assert lbs.axis_key_scales(np.zeros((4, 2, 3))).tolist() == [[1.0] * 3] * 2
