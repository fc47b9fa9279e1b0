"""The shape-key solve on ICT-FaceKit's head and 47 expression keys (../shared/data): takes made from
sparse smooth weights, seen through 33 markers on the face skin, are solved back into weights."""

from __future__ import annotations

import numpy as np
import pytest

from addon.core.capture import sample
from addon.core.deform.shapes import solve_shapes
from addon.core.errors import FaceLBSError

SKIN = 9409  # the face skin is vertices 0-9408 (the data README)


@pytest.fixture
def ict(shared_data):
    shared = shared_data
    z = np.load(shared / "meshes" / "ictfacekit_expressions47.npz")
    with open(shared / "meshes" / "ictfacekit_generic_neutral_mesh.obj") as f:
        verts = np.array([ln.split()[1:4] for ln in f if ln.startswith("v ")], dtype=np.float64)
    skin = verts[:SKIN]
    at = sample.place_markers(skin, front_axis="Z", up_axis="Y")
    idx = np.array([np.argmin(np.linalg.norm(skin - p, axis=1)) for p in at])
    D = z["deltas"].astype(np.float64)[:, :SKIN]
    return [str(n) for n in z["names"]], D, idx, float(np.linalg.norm(np.ptp(skin, axis=0)))


def sparse_take(rng, keys, K, F=600, every=12.0, widths=(12, 30)):
    """(F, K) weights in [0, 1]: a smooth bump of a random key starting every ``every`` frames (3-10 keys at
    a time), ``widths`` frames wide (standard deviation)."""
    W = np.zeros((F, K))
    t = np.arange(F)
    for c in np.arange(0.0, F, every):
        k = rng.choice(keys)
        width = rng.uniform(*widths)
        W[:, k] += rng.uniform(0.3, 1.0) * np.exp(-0.5 * ((t - c - rng.uniform(0, every)) / width) ** 2)
    return np.clip(W, 0.0, 1.0)


def face_error(W, Wt, D):
    """RMS of the whole skin's error over the RMS of its motion (every 10th frame)."""
    est, true = np.einsum("fk,kvc->fvc", W[::10], D), np.einsum("fk,kvc->fvc", Wt[::10], D)
    return float(np.sqrt(((est - true) ** 2).sum() / (true**2).sum()))


def check_weights(r, Wt, seen, data):
    assert r.weights.min() >= 0.0 and r.weights.max() <= 1.0
    assert np.median(np.abs(r.weights[:, seen] - Wt[:, seen])) <= 0.05
    np.testing.assert_allclose(r.fit + r.residual, data, atol=1e-9)  # what LBS would carry on top


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sparse_takes_are_solved_back_into_their_weights(ict, seed):
    names, D, idx, size = ict
    B = D[:, idx]
    first = solve_shapes(np.zeros((2, len(idx), 3)), B, names, size)
    # The keys the markers cannot see are named: eye rotations and pupils move no skin marker.
    assert {"PupilDilate_L", "eyeLookDown_R"} <= set(first.left_out)
    seen = np.flatnonzero(first.used)
    assert len(seen) >= 30
    rng = np.random.default_rng(seed)
    Wt = sparse_take(rng, seen, len(names))
    dF = np.einsum("fk,kmc->fmc", Wt, B)
    clean = solve_shapes(dF, B, names, size)
    check_weights(clean, Wt, seen, dF)
    assert face_error(clean.weights, Wt, D) <= 0.02  # 0.4-0.8 % measured
    assert np.median(clean.error) <= 1e-4 * size
    assert clean.curvature < 1.0  # a clean take gets next to no curvature penalty
    # Marker noise of 0.1 % of the face size: each marker's 3D error has that RMS (0.058 % per axis).
    noisy = dF + rng.normal(0.0, 0.001 * size / np.sqrt(3), dF.shape)
    r = solve_shapes(noisy, B, names, size)
    check_weights(r, Wt, seen, noisy)
    assert r.curvature >= 10.0  # chosen from the noise (GCV): 56 measured
    assert face_error(r.weights, Wt, D) <= 0.02  # 1.0-1.84 % measured
    # Louder, 0.1 % along each axis: 1.5-2.8 % measured; a fixed curvature of 0 fits the noise (4.4-7.6 %).
    louder = dF + rng.normal(0.0, 0.001 * size, dF.shape)
    r = solve_shapes(louder, B, names, size)
    check_weights(r, Wt, seen, louder)
    assert face_error(r.weights, Wt, D) <= 0.035
    fixed = solve_shapes(louder, B, names, size, curvature=0.0)
    assert fixed.curvature == 0.0 and face_error(fixed.weights, Wt, D) >= 2.0 * face_error(r.weights, Wt, D)


@pytest.mark.parametrize("seed", [0, 1])
def test_fast_expressions_stay_sharp(ict, seed):
    """Expressions 6-14 frames wide: the chosen curvature is small enough not to flatten them."""
    names, D, idx, size = ict
    B = D[:, idx]
    seen = np.flatnonzero(solve_shapes(np.zeros((2, len(idx), 3)), B, names, size).used)
    rng = np.random.default_rng(10 + seed)
    Wt = sparse_take(rng, seen, len(names), every=8.0, widths=(6, 14))
    dF = np.einsum("fk,kmc->fmc", Wt, B)
    r = solve_shapes(dF, B, names, size)
    check_weights(r, Wt, seen, dF)
    assert face_error(r.weights, Wt, D) <= 0.02  # 0.6 % measured
    noisy = dF + rng.normal(0.0, 0.001 * size / np.sqrt(3), dF.shape)
    r = solve_shapes(noisy, B, names, size)
    check_weights(r, Wt, seen, noisy)
    assert 1.0 <= r.curvature <= 30.0  # less than a slow take's (56) for the same noise: 5.6-10 measured
    assert face_error(r.weights, Wt, D) <= 0.035  # 1.9-2.6 % measured


def test_asked_keys_and_bad_input(ict):
    names, D, idx, size = ict
    B = D[:, idx]
    r = solve_shapes(np.zeros((3, len(idx), 3)), B, names, size, keys=["jawLeft", "PupilDilate_L"])
    assert r.used.sum() == 2 and any("PupilDilate_L" in n for n in r.notes)
    with pytest.raises(FaceLBSError, match="no shape key"):
        solve_shapes(np.zeros((3, len(idx), 3)), B, names, size, keys=["jawOpen"])
    with pytest.raises(FaceLBSError, match=r"\(F, M, 3\)"):
        solve_shapes(np.zeros((3, 5, 3)), B, names, size)


def test_the_coarse_levels_only_start_the_solve(ict, monkeypatch):
    """A long take is warm-started from its block means at a quarter and a sixteenth of the frames; the
    answer is the one-level solve's (both stop at the same tolerance)."""
    from addon.core.deform import shapes

    names, D, idx, size = ict
    B = D[:, idx]
    seen = np.flatnonzero(solve_shapes(np.zeros((2, len(idx), 3)), B, names, size).used)
    rng = np.random.default_rng(7)
    Wt = sparse_take(rng, seen, len(names), F=2400)
    dF = np.einsum("fk,kmc->fmc", Wt, B)
    noisy = dF + rng.normal(0.0, 0.001 * size / np.sqrt(3), dF.shape)
    for data in (dF, noisy):
        levels = solve_shapes(data, B, names, size, curvature=30.0)
        with monkeypatch.context() as m:
            m.setattr(shapes, "_COARSEST", 10**9)
            one = solve_shapes(data, B, names, size, curvature=30.0)
        assert np.abs(levels.weights - one.weights).max() <= 0.01
        assert np.median(np.abs(levels.weights - one.weights)) <= 1e-4


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fourteen_keys_at_once_are_recovered_on_the_whole_face(ict, seed):
    # 14 keys active over 240 frames, Gaussian bumps of 0.4-1.0 over 15-40 frames: with exact markers the
    # solve recovers the face (the sparsity, like the curvature, follows the take's noise: a clean take is
    # fitted, not shrunk); no key that moves a marker by more than 0.5 % of the face size is left out.
    names, D, idx, size = ict
    B = D[:, idx]
    reach = np.linalg.norm(B, axis=2).max(axis=1)
    seen = np.flatnonzero(reach > 0.005 * size)
    rng = np.random.default_rng(seed)
    F, t = 240, np.arange(240)
    Wt = np.zeros((F, len(names)))
    for k in rng.choice(seen, 14, replace=False):
        c, width = rng.uniform(20, F - 20), rng.uniform(15, 40) / 2.355
        Wt[:, k] = rng.uniform(0.4, 1.0) * np.exp(-0.5 * ((t - c) / width) ** 2)
    dF = np.einsum("fk,kmc->fmc", Wt, B)
    r = solve_shapes(dF, B, names, size)
    assert set(np.flatnonzero(r.used)) == set(seen) and not any(
        reach[names.index(n)] > 0.005 * size for n in r.left_out
    )
    assert face_error(r.weights, Wt, D) <= 0.005  # 0.10-0.14 % measured (0.3-0.6 % with the sparsity fixed)
    noisy = dF + rng.normal(0.0, 0.001 * size / np.sqrt(3), dF.shape)
    assert face_error(solve_shapes(noisy, B, names, size).weights, Wt, D) <= 0.04  # 2.1-2.6 % measured (goal 2 %)
