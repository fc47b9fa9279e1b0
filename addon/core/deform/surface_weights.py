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
within half its radius, fading to 0 outside the marker net. The parameters
were chosen on synthetic fields (geodesic bumps, a jaw rotation) and a mirrored
smile over many marker placements, and are the same for every mesh and target.
"""

from __future__ import annotations

import numpy as np

from ..errors import FaceLBSError

NEIGHBOURS = 6  # support radius: distance to the k-th nearest other marker
POWER = 2.0  # inverse-distance exponent: weight ~ 1 - c d^2 near the own marker
TAU = 0.5  # full weight where some marker is within TAU of its radius
_LIMIT_FACTOR = 2.5  # first Dijkstra limit: this times the Euclidean k-th neighbour distance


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
    """(n, m) SMOOTH weights from marker distances and support radii (see the module doc)."""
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
    cover = 1.0 - r.min(axis=1) if m else np.zeros(n)
    s = np.clip(cover / (1.0 - tau), 0.0, 1.0)
    w *= (s * s * (3.0 - 2.0 * s))[:, None]
    # The feature points themselves: exactly their own marker.
    own = np.flatnonzero(keep)
    w[sources[own]] = 0.0
    w[sources[own], own] = 1.0
    return w


def surface_weights(verts, sources, edges=None, tris=None, mask=None, method="GEODESIC") -> np.ndarray:
    """(n, m) SMOOTH weights of markers at vertex indices ``sources`` (the whole pipeline)."""
    graph = mesh_graph(verts, edges, tris, mask)
    dist, radius = marker_distances(verts, graph, sources, method=method)
    return smooth_weights(dist, radius, sources)
