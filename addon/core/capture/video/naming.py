"""Names for the neutral frame's markers: M01, M02, ... in reading order (top to bottom, left to
right), or, with a layout (names at neutral 2D positions, or a preset name), the names of the layout
points they match by the best similarity fit.
"""

from __future__ import annotations

import math

import numpy as np

from ...errors import FaceLBSError
from ..readers.common import OptionError


def reading_order(xy) -> np.ndarray:
    """Indices of points (x right, y DOWN) in reading order: rows top to bottom, each left to right.

    A row is the points within half the median nearest-neighbour distance below its first point.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    n = len(xy)
    if n < 2:
        return np.arange(n)
    d = np.sqrt(((xy[:, None] - xy[None]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    tol = 0.5 * float(np.median(d.min(1)))
    by_y = np.argsort(xy[:, 1], kind="stable")
    rows, row, top = [], [], None
    for i in by_y:
        if row and xy[i, 1] - top > tol:
            rows.append(row)
            row = []
        if not row:
            top = xy[i, 1]
        row.append(i)
    rows.append(row)
    return np.array([i for r in rows for i in sorted(r, key=lambda i: (xy[i, 0], xy[i, 1]))], dtype=np.int64)


def layout_points(layout) -> tuple:
    """(names, (M, 2) positions, x right and y UP) of a layout.

    layout: a dict {name: (x, y)}, a list of (name, (x, y)) or (name, x, y), the name of one of
    sample.LAYOUTS ('HUMAN', 'SUZANNE': the 33-marker face), or of a mapping preset whose
    feature points are those 33 (e.g. 'optitrack_face_33': the preset's marker names, at the
    HUMAN positions). Positions are the neutral face as the camera sees it, in any scale
    and offset: x to the image's right (the actor's left), y up.
    """
    from .. import sample

    if isinstance(layout, str):
        key = layout.strip()
        if key.upper() in sample.LAYOUTS:
            pts = sample.LAYOUTS[key.upper()]
            return list(pts), np.array([pts[n] for n in pts], dtype=np.float64)
        from .. import mapping

        doc = mapping.load_preset(key)
        human = sample.LAYOUTS["HUMAN"]
        m = mapping.mapping_of(doc)
        missing = [t for t in m.values() if t not in human]
        if missing:
            raise FaceLBSError(
                f"mapping preset {key!r} has no 2D positions for {missing[0]!r} (only the "
                f"33-marker face's are known): give layout as (name, (x, y)) pairs"
            )
        names = list(m)
        return names, np.array([human[m[n]] for n in names], dtype=np.float64)
    items = list(layout.items()) if isinstance(layout, dict) else list(layout)
    names, pts = [], []
    for it in items:
        try:
            if len(it) == 2:
                name, (x, y) = it
            else:
                name, x, y = it
            x, y = float(x), float(y)
        except (TypeError, ValueError):
            raise OptionError(f"a layout entry is (name, (x, y)) or (name, x, y), got {it!r}") from None
        if not isinstance(name, str) or not name.strip() or not (math.isfinite(x) and math.isfinite(y)):
            raise OptionError(f"a layout entry needs a non-empty name and finite x, y, got {it!r}")
        names.append(name)
        pts.append((x, y))
    if len(set(names)) != len(names):
        dup = next(n for i, n in enumerate(names) if n in names[:i])
        raise OptionError(f"the layout names {dup!r} twice")
    if len(names) < 2:
        raise OptionError("a layout needs at least 2 points")
    return names, np.array(pts, dtype=np.float64)


def match_layout(xy_up, layout_xy, *, iterations=30):
    """Layout index for each point (-1: none), points (K, 2) and layout (M, 2) both y up.

    Both sets are centred on their medians and scaled by their median radius (a stray point or
    a missing one barely moves them); then, repeatedly, an optimal assignment in which a layout
    point may also stay unpaired (at the cost of half its spacing to its nearest neighbour,
    squared, so a missing dot does not push its neighbours along), and the similarity fitted to
    the pairs, until the assignment stays.
    """
    from scipy.optimize import linear_sum_assignment

    from ...transforms import fit_similarity_2d

    P = np.asarray(xy_up, dtype=np.float64)
    L = np.asarray(layout_xy, dtype=np.float64)
    K, M = len(P), len(L)

    def norm(a):
        c = a - np.median(a, axis=0)
        return c / max(float(np.median(np.sqrt((c * c).sum(1)))), 1e-12)

    Pn = norm(P)
    T = norm(L)
    pairs = None
    for it in range(iterations):
        dl = np.sqrt(((T[:, None] - T[None]) ** 2).sum(-1))
        np.fill_diagonal(dl, np.inf)
        tol = (1.0 if it < 3 else 0.5) * dl.min(1)  # looser while the fit is rough
        d2 = ((T[:, None] - Pn[None]) ** 2).sum(-1)
        cost = np.full((M, K + M), 1e18)
        cost[:, :K] = np.where(d2 <= (tol * tol)[:, None], d2, 1e18)
        cost[np.arange(M), K + np.arange(M)] = tol * tol
        r, c = linear_sum_assignment(cost)
        real = c < K
        r, c = r[real], c[real]
        new = (tuple(r.tolist()), tuple(c.tolist()))
        if new == pairs and it >= 3:
            break
        pairs = new
        if len(r) >= 2:
            T = fit_similarity_2d(L[r], Pn[c]).apply(L)
    out = np.full(K, -1, dtype=np.int64)
    r, c = np.array(pairs[0], dtype=np.int64), np.array(pairs[1], dtype=np.int64)
    out[c] = r
    return out


def name_markers(neutral_up, neutral_cv, layout):
    """(order of the neutral markers, their names, warnings)."""
    n = len(neutral_cv)
    width = max(2, len(str(n)))
    auto = [f"M{i + 1:0{width}d}" for i in range(n)]
    order = reading_order(neutral_cv)
    if layout is None:
        return order, auto, []
    names, pts = layout_points(layout)
    which = match_layout(neutral_up, pts)
    warnings = []
    named = [(which[j], j) for j in range(n) if which[j] >= 0]
    named.sort()
    rest = [j for j in order if which[j] < 0]
    taken = {names[i] for i, _ in named}
    spare = iter(m for m in auto if m not in taken)
    out_order = [j for _, j in named] + rest
    out_names = [names[i] for i, _ in named] + [next(spare) for _ in rest]
    if rest:
        warnings.append(
            f"{len(rest)} marker(s) on the neutral frame match no layout point: named "
            f"{', '.join(out_names[len(named) :])}"
        )
    unused = [names[i] for i in range(len(names)) if i not in {i for i, _ in named}]
    if unused:
        shown = ", ".join(unused[:8]) + (", ..." if len(unused) > 8 else "")
        warnings.append(f"{len(unused)} layout point(s) have no marker on the neutral frame: {shown}")
    return np.array(out_order, dtype=np.int64), out_names, warnings
