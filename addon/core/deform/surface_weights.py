"""Distances over the mesh surface and seam-free per-marker weights.

Pure numpy + scipy (scipy imported lazily inside the functions), never bpy.

Geodesic distance is the shortest path along mesh edges (Dijkstra,
scipy.sparse.csgraph): continuous over the surface, and infinite on parts the
marker cannot reach (eyes, teeth, or the other lip when the lips are not
connected there), so those parts get no weight from it.

SMOOTH weights are a compactly supported, interpolating partition of unity
(Franke-Little / modified Shepard, here over surface distance):

    R_j   = distance from marker j to its k-th nearest other marker (k = 6)
    r_j   = d_j(v) / R_j
    psi_j = (1 - r_j)_+ / d_j(v)^2
    W_j   = psi_j / sum_k psi_k            (1 at marker j, 0 at every other marker)
    g(v)  = smoothstep((1 - min_j r_j) / (1 - TAU))   ("rest": 1 inside the marker net)
    w_j   = g(v) * W_j

so every w_j is continuous, in [0, 1], zero beyond R_j (local), exactly 1 at its
own feature point, and the weights sum to g(v) <= 1: to 1 where a marker is
within half its radius, fading to 0 outside the marker net. These are the
SHEPARD weights (what SMOOTH was before the diffusion below).

SMOOTH weights (diffused_weights) start from the same partition W_j without
that fade, let the rest fade by the distance to the nearest marker in units of
the markers' own spacing S (full up to S, none beyond 2 S: the inner lips and
the sparse cheeks stay inside the net), then diffuse every column over the
mesh's edges, (I + rho^2 L) w = w0 with L their graph Laplacian (rho = 2 edge
rings), and make it exact at the feature points again with round bumps there
(smooth_through). The diffusion takes out what the Shepard form leaves at the
scale of a vertex (the zigzag of edge-path distances, the kink at a support's
edge): the weights stay in [0, 1], sum to at most 1, are exactly 1 / 0 at the
feature points, local, and never cross a gap the surface has no edges over.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..errors import FaceLBSError

NEIGHBOURS = 6  # support radius: distance to the k-th nearest other marker
POWER = 2.0  # inverse-distance exponent: weight ~ 1 - c d^2 near the own marker
TAU = 0.5  # full weight where some marker is within TAU of its radius
_LIMIT_FACTOR = 2.5  # first Dijkstra limit: this times the Euclidean k-th neighbour distance
# SMOOTH: full weight up to FADE[0] marker spacings from the nearest marker, none beyond FADE[1].
FADE = (1.0, 2.0)
RINGS = 2.0  # the diffusion's reach in edge rings (rho): vertex-scale noise goes, the face's shape stays
# Below this a diffused weight is 0: a group covers its marker's neighbourhood, not the whole island.
FLOOR = 1e-3
REACH = 6  # rings a column may grow by in the diffusion (3 rho): its tail shrinks 0.6x a ring from near 0
BUMP_RINGS = 3.0  # the reach of the bumps that make the diffused weights exact at the feature points
_CG_TOL = 1e-7  # relative residual of the diffusion's solve (weights are stored as float32)


def _as_index_array(a, cols, n, what):
    a = np.asarray(a)
    if a.size == 0:
        return np.zeros((0, cols), dtype=np.int64)
    if a.ndim != 2 or a.shape[1] != cols:
        raise FaceLBSError(f"{what} must be a (k, {cols}) array of vertex indices, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.integer):
        if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
            raise FaceLBSError(f"{what} must hold whole vertex indices")
    a = a.astype(np.int64)
    bad = (a < 0) | (a >= n)
    if bad.any():
        i = int(np.flatnonzero(bad.any(axis=1))[0])
        raise FaceLBSError(f"{what} row {i} refers to vertex {a[i].tolist()}; the mesh has {n} vertices")
    return a


def mesh_edges(n_verts, edges=None, tris=None) -> np.ndarray:
    """Unique undirected edges (e, 2), i < j, from explicit edges and/or triangles (or any polygons' fans)."""
    parts = []
    if edges is not None:
        parts.append(_as_index_array(edges, 2, n_verts, "edges"))
    if tris is not None:
        t = _as_index_array(tris, 3, n_verts, "triangles")
        parts += [t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]
    if not parts:
        raise FaceLBSError("the mesh connectivity (edges or triangles) is needed for surface distances")
    e = np.concatenate(parts)
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]
    if len(e) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    # One int64 key per edge: np.unique on it is much faster than on rows.
    key = np.unique(e[:, 0] * np.int64(n_verts) + e[:, 1])
    return np.stack([key // n_verts, key % n_verts], axis=1)


def mesh_graph(verts, edges=None, tris=None, mask=None) -> object:
    """Symmetric CSR matrix of edge lengths; edges leaving ``mask`` are dropped (paths stay inside it)."""
    import scipy.sparse as sp

    verts = np.asarray(verts, dtype=np.float64)
    n = len(verts)
    e = mesh_edges(n, edges, tris)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        e = e[mask[e[:, 0]] & mask[e[:, 1]]]
    length = np.linalg.norm(verts[e[:, 0]] - verts[e[:, 1]], axis=1)
    # A zero-length edge (welded-looking duplicate vertices) would vanish from
    # the sparse matrix and cut the surface apart: keep it as a tiny length.
    length = np.maximum(length, 1e-12 * max(1.0, float(np.ptp(verts)) if n else 1.0))
    g = sp.coo_matrix((length, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    return (g + g.T).tocsr()


def nearest_source(graph, sources) -> tuple:
    """(distance, label) of every vertex to its nearest source over the graph; label -1 where unreachable.

    label is the position in ``sources``; a vertex listed twice belongs to its last position.
    """
    from scipy.sparse import csgraph

    sources = np.asarray(sources, dtype=np.int64)
    n = graph.shape[0]
    dist, _pred, src = csgraph.dijkstra(
        graph, directed=False, indices=np.unique(sources), min_only=True, return_predecessors=True
    )
    pos = np.full(n, -1, dtype=np.int64)
    pos[sources] = np.arange(len(sources))
    label = np.where(src >= 0, pos[np.maximum(src, 0)], -1)
    return dist, label


def _unique_owner(sources):
    """Boolean per source: it is the last one on its vertex (the one that owns it)."""
    sources = np.asarray(sources, dtype=np.int64)
    last = {int(s): j for j, s in enumerate(sources)}
    keep = np.zeros(len(sources), dtype=bool)
    keep[list(last.values())] = True
    return keep


def component_labels(graph) -> np.ndarray:
    from scipy.sparse import csgraph

    return csgraph.connected_components(graph, directed=False)[1]


def marker_distances(verts, graph, sources, method="GEODESIC", neighbours=NEIGHBOURS) -> np.ndarray:
    """(dist (n, m), radius (m,)) for the SMOOTH weights.

    dist[:, j] is the distance from marker j over the surface (GEODESIC) or in
    space (EUCLIDEAN, still infinite on parts not connected to the marker);
    entries beyond the marker's radius may be inf (never needed). radius[j] is
    the distance to marker j's ``neighbours``-th nearest other reachable
    marker (inf when no other marker can be reached). Duplicate sources (two
    markers snapped to one vertex) are computed once; the earlier ones get an
    all-inf column.
    """
    from scipy.sparse import csgraph

    verts = np.asarray(verts, dtype=np.float64)
    sources = np.asarray(sources, dtype=np.int64)
    n, m = len(verts), len(sources)
    keep = _unique_owner(sources)
    comp = component_labels(graph)
    dist = np.full((n, m), np.inf)
    radius = np.full(m, np.inf)
    idx = np.flatnonzero(keep)
    src = sources[idx]
    same = comp[src][:, None] == comp[src][None, :]
    if method == "EUCLIDEAN":
        for j in idx:
            d = np.linalg.norm(verts - verts[sources[j]], axis=1)
            dist[:, j] = np.where(comp == comp[sources[j]], d, np.inf)
    else:
        # The Euclidean k-th neighbour bounds the geodesic one from below; a
        # generous multiple of it usually reaches k markers at once.
        eu = np.linalg.norm(verts[src][:, None] - verts[src][None], axis=2)
        eu = np.where(same, eu, np.inf)
        np.fill_diagonal(eu, np.inf)
        k_eu = np.sort(eu, axis=1)[:, min(neighbours, len(idx)) - 1] if len(idx) > 1 else np.full(1, np.inf)
        for col, j in enumerate(idx):
            lim = _LIMIT_FACTOR * k_eu[col]
            d = csgraph.dijkstra(
                graph, directed=False, indices=int(sources[j]), limit=lim if np.isfinite(lim) else np.inf
            )
            reached = np.count_nonzero(np.isfinite(d[src])) - 1
            want = min(neighbours, int(same[col].sum()) - 1)
            if reached < want:
                d = csgraph.dijkstra(graph, directed=False, indices=int(sources[j]))
            dist[:, j] = d
    mm = dist[src][:, idx]
    np.fill_diagonal(mm, np.inf)
    mm = np.sort(mm, axis=1)
    for col, j in enumerate(idx):
        row = mm[col][np.isfinite(mm[col])]
        if len(row):
            radius[j] = row[min(neighbours, len(row)) - 1]
    return dist, radius


def smooth_weights(dist, radius, sources, power=POWER, tau=TAU) -> np.ndarray:
    """(n, m) SHEPARD weights from marker distances and support radii (see the module doc); tau 1: no
    rest fade."""
    dist = np.asarray(dist, dtype=np.float64)
    radius = np.asarray(radius, dtype=np.float64)
    sources = np.asarray(sources, dtype=np.int64)
    n, m = dist.shape
    keep = _unique_owner(sources)
    finite = np.isfinite(dist) & keep[None, :]
    zero = finite & (dist <= 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(finite, dist / radius[None, :], np.inf)
        r = np.where(finite & ~np.isfinite(radius)[None, :], 0.0, r)  # a lone marker covers its part
        psi = np.where((r < 1.0) & ~zero, (1.0 - r) / np.where(zero, 1.0, dist) ** power, 0.0)
    total = psi.sum(axis=1, keepdims=True)
    w = np.divide(psi, total, out=np.zeros_like(psi), where=total > 0)
    # On a marker (distance 0): that marker alone, the limit of psi_j -> inf.
    at = zero.any(axis=1)
    if at.any():
        z = zero[at].astype(np.float64)
        w[at] = z / z.sum(axis=1, keepdims=True)
    if tau < 1.0:  # tau 1: no rest fade (the partition alone)
        cover = 1.0 - r.min(axis=1) if m else np.zeros(n)
        w *= smoothstep(cover / (1.0 - tau))[:, None]
    # The feature points themselves: exactly their own marker.
    own = np.flatnonzero(keep)
    w[sources[own]] = 0.0
    w[sources[own], own] = 1.0
    return w


def surface_weights(verts, sources, edges=None, tris=None, mask=None, method="GEODESIC") -> np.ndarray:
    """(n, m) SHEPARD weights of markers at vertex indices ``sources`` (the whole pipeline)."""
    graph = mesh_graph(verts, edges, tris, mask)
    dist, radius = marker_distances(verts, graph, sources, method=method)
    return smooth_weights(dist, radius, sources)


def smoothstep(s) -> np.ndarray:
    """3 s^2 - 2 s^3 of s clipped to [0, 1]: 0 and 1 with zero slope at the ends."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def partition(dist, radius, sources, power=POWER) -> np.ndarray:
    """(n, m) the Shepard weights W_j without a rest fade: they sum to 1 wherever some marker's support
    reaches (0 beyond every support), exactly 1 / 0 at the feature points."""
    return smooth_weights(dist, radius, sources, power=power, tau=1.0)


def marker_spacing(dist, sources) -> float:
    """The median over the markers of the distance to the nearest other reachable marker (inf: none)."""
    sources = np.asarray(sources, dtype=np.int64)
    keep = _unique_owner(sources)
    mm = np.asarray(dist, dtype=np.float64)[sources][:, keep][keep]
    np.fill_diagonal(mm, np.inf)
    near = mm.min(axis=1) if mm.size else np.zeros(0)
    near = near[np.isfinite(near)]
    return float(np.median(near)) if len(near) else np.inf


def rest_fade(dist, spacing, fade=FADE) -> np.ndarray:
    """(n,) 1 within fade[0] spacings of the nearest marker, 0 beyond fade[1], smooth between (one
    marker alone: 1 on all it reaches)."""
    near = np.min(np.asarray(dist, dtype=np.float64), axis=1) if np.ndim(dist) == 2 and dist.shape[1] else None
    if near is None:
        return np.zeros(len(dist))
    if not np.isfinite(spacing):
        return np.isfinite(near).astype(np.float64)
    inner, outer = fade[0] * spacing, fade[1] * spacing
    return smoothstep((outer - near) / (outer - inner))


def _adjacency(graph):
    import scipy.sparse as sp

    a = sp.csr_matrix(graph, copy=True)
    a.data[:] = 1.0
    return a


def diffuse(values, graph, held, rings=RINGS, reach=REACH) -> np.ndarray:
    """values (n, k) diffused over the graph's edges, (I + rings^2 L) x = values with L the graph
    Laplacian, the rows ``held`` (vertex indices) kept as they are. Each column is solved on where it
    is non-zero grown by ``reach`` edge rings (0 beyond: the diffusion's own tail has died out there,
    and the column stays local); vertices without edges keep their values. All the columns' systems
    side by side in one conjugate-gradient solve (I + rho^2 L is well conditioned: a few dozen steps)."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import LinearOperator, cg

    x = np.array(values, dtype=np.float64, copy=True)
    one = x.ndim == 1
    if one:
        x = x[:, None]
    adj = _adjacency(graph)
    deg = np.asarray(adj.sum(axis=1)).ravel()
    free = deg > 0
    free[np.asarray(held, dtype=np.int64)] = False
    if rings <= 0 or not free.any():
        return x[:, 0] if one else x
    lam = float(rings) ** 2
    grown = x != 0.0 if np.isfinite(reach) else np.ones(x.shape, dtype=bool)  # inf: the whole surface
    for _ in range(int(reach) if np.isfinite(reach) else 0):
        grown |= (adj @ grown.astype(np.float32)) > 0
    grown &= free[:, None]
    rows, cols = np.nonzero(grown.T)  # column-major: each column's unknowns together
    if not len(rows):
        return x[:, 0] if one else x
    at = np.full(grown.shape, -1, dtype=np.int64)
    at[cols, rows] = np.arange(len(rows))
    # The held rows enter the free ones' equations as a fixed right-hand side.
    b = x[cols, rows] + lam * (adj @ np.where(free[:, None], 0.0, x))[cols, rows]
    a = adj[cols].tocoo()  # each unknown's neighbours: (unknown, vertex)
    nb = at[a.col, rows[a.row]]
    keep = nb >= 0
    diag = 1.0 + lam * deg[cols]
    off = sp.csr_matrix((-lam * a.data[keep], (a.row[keep], nb[keep])), shape=(len(rows), len(rows)))
    system = off + sp.diags(diag)
    jacobi = LinearOperator(system.shape, matvec=lambda v: v / diag, dtype=np.float64)
    x[cols, rows], _info = cg(system, b, x0=x[cols, rows], rtol=_CG_TOL, M=jacobi, maxiter=500)
    return x[:, 0] if one else x


def settle(w, sources, floor=FLOOR, total=None) -> np.ndarray:
    """Weights (n, m) made what a group may hold: in [0, 1], 0 below ``floor``, each row summing to
    ``total`` (n,) if given (what the dropped ones held goes to the others) and to at most 1, and the
    feature points exactly their own marker (sources: each marker's vertex)."""
    w = np.clip(np.asarray(w, dtype=np.float64), 0.0, 1.0)
    w[w < floor] = 0.0
    have = w.sum(axis=1, keepdims=True)
    want = np.minimum(have, 1.0) if total is None else np.clip(np.asarray(total, dtype=np.float64)[:, None], 0.0, 1.0)
    w = np.divide(w * want, have, out=w, where=have > 0)
    sources = np.asarray(sources, dtype=np.int64)
    own = np.flatnonzero(_unique_owner(sources))
    w[sources[own]] = 0.0
    w[sources[own], own] = 1.0
    return w


@dataclass
class MarkerField:
    """What the SMOOTH weights are made from, kept for other fields over the same markers (the jaw's
    share of the skin): the graph of the mesh's own edges the diffusion runs over (mesh_graph without
    the triangles' diagonals: smooth along the edges a face is shaded over), the markers' vertices
    (m,), their distances (n, m) and support radii (m,) (marker_distances)."""

    graph: object
    sources: np.ndarray
    dist: np.ndarray
    radius: np.ndarray

    @property
    def spacing(self) -> float:
        return marker_spacing(self.dist, self.sources)

    @property
    def owners(self) -> np.ndarray:
        """The markers that own their vertex (two on one vertex: the last)."""
        return _unique_owner(self.sources)

    @cached_property
    def bumps(self) -> np.ndarray:
        """(n, owners) the round bumps at the owners' feature points (bumps), made once for every field."""
        return bumps(self.graph, self.sources[self.owners])

    def fade(self, fade=FADE) -> np.ndarray:
        return rest_fade(self.dist, self.spacing, fade)

    def interpolate(self, values, fade=FADE, rings=RINGS) -> np.ndarray:
        """(n, k) per-marker values (m, k) spread over the surface as the SMOOTH weights spread a marker's
        motion (the partition, the rest fade ``fade``, the diffusion), exact at the feature points."""
        values = np.asarray(values, dtype=np.float64).reshape(len(self.sources), -1)
        x = (partition(self.dist, self.radius, self.sources) @ values) * self.fade(fade)[:, None]
        keep = self.owners
        return smooth_through(x, self.graph, self.sources[keep], values[keep], rings, at=self.bumps)


def bumps(graph, points) -> np.ndarray:
    """(n, p) a smooth bump at each of the vertices ``points``: its impulse diffused twice over BUMP_RINGS
    rings (round-topped: a single diffusion's response to a point is a cone)."""
    points = np.asarray(points, dtype=np.int64)
    out = np.zeros((graph.shape[0], len(points)))
    out[points, np.arange(len(points))] = 1.0
    for _ in range(2):
        out = diffuse(out, graph, points[:0], BUMP_RINGS)
    return out


def smooth_through(values, graph, points, targets, rings=RINGS, reach=REACH, at=None) -> np.ndarray:
    """values (n, k) diffused over the graph (diffuse, nothing held), then made exactly ``targets`` (p, k)
    at the vertices ``points`` (p,) by a smooth bump at each (bumps; ``at``: those bumps, if made
    already). Holding the points in the diffusion instead would leave a spike at each."""
    points = np.asarray(points, dtype=np.int64)
    x = diffuse(values, graph, points[:0], rings, reach)
    one = x.ndim == 1
    x = x.reshape(len(x), -1)
    if not len(points):
        return x[:, 0] if one else x
    at = bumps(graph, points) if at is None else at
    miss = np.asarray(targets, dtype=np.float64).reshape(len(points), -1) - x[points]
    x += at @ np.linalg.solve(at[points], miss)
    return x[:, 0] if one else x


def diffused_weights(field: MarkerField, rings=RINGS, fade=FADE) -> np.ndarray:
    """(n, m) SMOOTH weights (see the module doc) of a MarkerField."""
    src, keep = field.sources, field.owners
    w0 = settle(partition(field.dist, field.radius, src) * field.fade(fade)[:, None], src, floor=0.0)
    own = np.zeros((len(src), len(src)))
    own[np.flatnonzero(keep), np.flatnonzero(keep)] = 1.0
    w = smooth_through(w0, field.graph, src[keep], own[keep], rings, at=field.bumps)
    # Their sum smoothed on its own, over the whole surface: the rows keep it (a partition of unity inside
    # the net stays one, whatever each column's reach and the clipping took).
    total = smooth_through(w0.sum(axis=1), field.graph, src[keep], np.ones(int(keep.sum())), rings, np.inf,
                           at=field.bumps)  # fmt: skip
    return settle(w, src, total=total)


def smooth_painted(w, graph, held, own, others=None, rings=RINGS, floor=FLOOR) -> np.ndarray:
    """Painted weights w (n, k) smoothed as SMOOTH smooths its own (smooth_through: no weight crosses a gap
    or leaves the graph's vertices): the feature points ``held`` (h,) exactly 1 in their own group and 0
    in the others (own (k,): each group's feature point, -1 none), each group grown by a few rings at
    most, then in [0, 1], 0 below ``floor``, and summing with ``others`` (n,), the weights of the groups
    left as they are, to at most 1 (those win: only the smoothed ones give way)."""
    w = np.array(w, dtype=np.float64, copy=True).reshape(len(w), -1)
    held = np.asarray(held, dtype=np.int64)
    own = np.asarray(own, dtype=np.int64)
    target = (held[:, None] == own[None, :]).astype(np.float64)  # (h, k): 1 at a group's own feature point
    x = np.clip(smooth_through(w, graph, held, target, rings), 0.0, 1.0)
    x[x < floor] = 0.0
    room = 1.0 - (np.zeros(len(x)) if others is None else np.clip(np.asarray(others, dtype=np.float64), 0.0, 1.0))
    have = x.sum(axis=1)
    over = have > room
    x[over] *= (room[over] / have[over])[:, None]
    x[held] = target
    return x
