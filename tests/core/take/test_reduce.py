"""Key reduction: the curve through the kept samples stays within the tolerance of every sample,
rests become exactly 0, and a smooth curve keeps few keys."""

from __future__ import annotations

import numpy as np
import pytest

from addon.core.errors import FaceLBSError
from addon.core.take.reduce import reduce_keys


def played(x, r, c):
    """The curve Blender plays (linear between the kept keys) at every frame of x."""
    k = r.kept[:, c]
    return np.interp(x, x[k], r.values[k, c])


@pytest.mark.parametrize("seed", range(12))
def test_error_is_bounded_at_every_sample(seed):
    rng = np.random.default_rng(seed)
    F, C = int(rng.integers(2, 400)), int(rng.integers(1, 6))
    x = np.cumsum(rng.uniform(0.2, 2.0, F))
    y = np.cumsum(rng.normal(0, 1, (F, C)), axis=0) * rng.uniform(0.01, 1)
    y[rng.random((F, C)) < 0.05] = np.nan
    tol = rng.uniform(0, 0.5, C)
    r = reduce_keys(x, y, tol, rest=bool(seed % 2))
    for c in range(C):
        ok = np.isfinite(y[:, c])
        if ok.sum() == 0:
            continue
        err = np.abs(played(x, r, c) - y[:, c])[ok]
        assert err.max() <= tol[c] + 1e-9
        assert r.error[c] == pytest.approx(err.max(), abs=1e-9)
        rows = np.flatnonzero(ok)
        assert r.kept[rows[0], c] and r.kept[rows[-1], c]  # the ends
        # The samples next to a missing one are kept: the curve across a gap is the same line.
        edge = rows[(np.diff(rows, prepend=-5) > 1) | (np.diff(rows, append=F + 5) > 1)]
        assert r.kept[edge, c].all()
    assert not (r.kept & np.isnan(y)).any()


def test_a_line_keeps_its_ends_and_a_smooth_curve_few_keys():
    x = np.arange(600.0)
    line = reduce_keys(x, (0.3 * x - 2)[:, None], 1e-3)
    # Its ends, and the frames where the sweep's stretches of 256 frames meet.
    assert line.kept[:, 0].sum() == 2 + (600 - 1) // 256 and line.error[0] < 1e-9
    # A slow 60 Hz sway held to half a per cent of its size: about one sample in fifteen (the chord of
    # a sine errs by A w^2 h^2 / 8: h = 0.32 s here).
    smooth = np.sin(2 * np.pi * 0.1 * x / 60.0)[:, None]
    r = reduce_keys(x, smooth, 0.005)
    assert 0.03 < r.fraction < 0.1 and r.error[0] <= 0.005
    # Zero tolerance keeps what a line through its neighbours does not give exactly.
    assert reduce_keys(x, smooth, 0.0).fraction > 0.9


def test_rests_become_exactly_zero():
    rng = np.random.default_rng(3)
    x = np.arange(300.0)
    y = np.sin(x / 20.0)[:, None].copy()
    y[100:180, 0] = rng.uniform(-0.01, 0.01, 80)  # at rest: within the tolerance of 0
    y[250:252, 0] = 0.005  # too short to be a rest
    r = reduce_keys(x, y, 0.02, rest=True)
    p = played(x, r, 0)
    assert np.all(p[100:180] == 0.0)  # exactly: Blender skips a key whose value is 0
    assert r.kept[100, 0] and r.kept[179, 0]
    assert np.abs(p - y[:, 0]).max() <= 0.02 + 1e-12
    assert not np.all(p[250:252] == 0.0)
    # Without rest=True the same stretch need not be 0.
    assert not np.all(played(x, reduce_keys(x, y, 0.02), 0)[100:180] == 0.0)


def test_bad_input_is_a_clear_error():
    with pytest.raises(FaceLBSError, match="tolerance"):
        reduce_keys(np.arange(3.0), np.zeros((3, 1)), -1.0)
    with pytest.raises(FaceLBSError, match="increasing"):
        reduce_keys(np.array([0.0, 2.0, 1.0]), np.zeros((3, 1)), 0.1)
    with pytest.raises(FaceLBSError, match=r"\(F,\)"):
        reduce_keys(np.arange(3.0), np.zeros(3), 0.1)
