"""The take's marker samples kept beside their reduced curves. The import keys each marker empty on fewer
samples than it has (within the tolerance: the curves are there to see and edit); the samples themselves go
onto the empty too (a float32 custom property, with a print of each curve as the import wrote it), and the
bake and the solve read them for every axis whose curve is still as written, so a reduction at import
adds nothing to what they make. An axis the animator has edited is read from its curve."""

from __future__ import annotations

import numpy as np

from . import anim

SAMPLES_PROP = "facelbs_samples"  # custom prop on a marker empty: (F * 3,) float32, its samples, NaN in gaps
PRINTS_PROP = "facelbs_curve_prints"  # custom prop on a marker empty: (3 * 4,) each axis curve's print
_NO_CURVE = (-1.0, 0.0, 0.0, 0.0)


def curve_print(frames, values) -> tuple:
    """Four numbers that change with any change of a curve's keys (float32, as Blender keeps them)."""
    f = np.asarray(frames, dtype=np.float32).astype(np.float64)
    v = np.asarray(values, dtype=np.float32).astype(np.float64)
    return (float(len(f)), float(f.sum()), float(v.sum()), float(v @ np.sin(np.arange(len(v)))))


def keep(e, positions) -> None:
    """The samples (F, 3) of the marker empty ``e`` kept on it, with its location curves as they are now."""
    e[SAMPLES_PROP] = np.ascontiguousarray(positions, dtype=np.float32).ravel()
    prints = []
    for a in range(3):
        cur = anim.read_fcurve(e, "location", a)
        prints += list(curve_print(*cur) if cur is not None else _NO_CURVE)
    e[PRINTS_PROP] = np.asarray(prints, dtype=np.float64)


def kept_of(e, n_frames) -> tuple | None:
    """(samples (n_frames, 3), prints (3, 4)) kept on the marker empty ``e``, or None (none, or not this take's
    length): read once a marker, for kept() to check each axis against."""
    if SAMPLES_PROP not in e or PRINTS_PROP not in e:
        return None
    flat = np.asarray(e[SAMPLES_PROP], dtype=np.float64)
    prints = np.asarray(e[PRINTS_PROP], dtype=np.float64)
    if flat.size != 3 * n_frames or prints.size != 12:
        return None
    return flat.reshape(n_frames, 3), prints.reshape(3, 4)


def kept(own, a, curve) -> np.ndarray | None:
    """(n_frames,) axis a of the kept samples ``own`` (kept_of) if that axis' curve (frames, values) is still
    as the import wrote it, else None. Gaps are bridged as the curve bridges them (linear between the
    samples around, held at the ends)."""
    if own is None or curve is None or tuple(own[1][a]) != curve_print(*curve):
        return None
    y = own[0][:, a]
    ok = np.isfinite(y)
    if not ok.any():
        return None
    if ok.all():
        return y
    k = np.arange(len(y))
    return np.interp(k, k[ok], y[ok])
