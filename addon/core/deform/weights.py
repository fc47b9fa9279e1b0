"""fp-NN clustering and the per-cluster falloff weights of the seed paper.

Pamungkas, Suyoto, Gunanto, "Linear Deformation on 3D Face Model for Facial
Animation": every vertex joins the cluster of its nearest feature point; inside
a cluster the weight on axis a is w_a = 1 - n_a / n_max,a with n_a = |v_a - c_a|.

Beyond the paper: method GEODESIC measures "nearest" over the mesh
surface, so parts not connected to a feature point get no cluster; falloff
SMOOTH gives every marker a seam-free weight over the surface, smooth down to
the scale of a vertex (surface_weights.py), one dense column per marker;
SHEPARD is that partition without the diffusion (what SMOOTH was before it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import FaceLBSError

FALLOFFS = ("PAPER_AXIS", "LINEAR", "SMOOTH", "SHEPARD")
SURFACE_FALLOFFS = ("SMOOTH", "SHEPARD")  # one dense weight per marker over the surface
METHODS = ("EUCLIDEAN", "GEODESIC")
AXES = "XYZ"
GROUP_PREFIX = "FP."

# Rows of the vertex-by-centroid distance matrix computed at once: bounds the
# temporary to ~64 MB whatever the mesh size.
_CHUNK = 1 << 19


def group_names(marker: str, falloff: str) -> list:
    """Vertex-group names of one marker: FP.<m> (LINEAR, SMOOTH) or FP.<m>.X/.Y/.Z (PAPER_AXIS)."""
    if falloff == "PAPER_AXIS":
        return [f"{GROUP_PREFIX}{marker}.{a}" for a in AXES]
    return [f"{GROUP_PREFIX}{marker}"]


def _as_points(a, name):
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise FaceLBSError(f"{name} must be an (n, 3) array, got shape {a.shape}")
    return a


def _nearest(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Index into ``targets`` of the nearest target of each point (chunked brute force)."""
    out = np.empty(len(points), dtype=np.int64)
    step = max(1, _CHUNK // max(1, len(targets)))
    t2 = np.einsum("ij,ij->i", targets, targets)
    for s in range(0, len(points), step):
        p = points[s : s + step]
        # |p - t|^2 = |p|^2 - 2 p.t + |t|^2; |p|^2 is constant per row.
        d = t2[None, :] - 2.0 * (p @ targets.T)
        out[s : s + step] = np.argmin(d, axis=1)
    return out


def nearest_vertices(verts, points, mask=None) -> np.ndarray:
    """Index of the mesh vertex (inside ``mask`` if given) nearest each point."""
    verts = _as_points(verts, "vertices")
    points = _as_points(points, "points")
    cand = np.arange(len(verts)) if mask is None else np.flatnonzero(mask)
    if len(cand) == 0:
        raise FaceLBSError("no vertices to place feature points on (is the mask group empty?)")
    # Few points, many vertices: loop over the points' axis implicitly by
    # transposing the problem (each point against all candidate vertices).
    sub = verts[cand]
    d = np.einsum("ij,ij->i", sub, sub)[None, :] - 2.0 * (points @ sub.T)
    return cand[np.argmin(d, axis=1)]


def fp_nn_labels(verts, centroids, mask=None) -> np.ndarray:
    """Cluster label (index of nearest centroid) per vertex; -1 outside ``mask``."""
    verts = _as_points(verts, "vertices")
    centroids = _as_points(centroids, "feature points")
    if len(centroids) == 0:
        raise FaceLBSError("no feature points to cluster around")
    labels = np.full(len(verts), -1, dtype=np.int64)
    idx = np.arange(len(verts)) if mask is None else np.flatnonzero(mask)
    labels[idx] = _nearest(verts[idx], centroids)
    return labels


def _cluster_max(values: np.ndarray, labels: np.ndarray, m: int) -> np.ndarray:
    """Per-cluster maximum of ``values`` (n, k) over members; 0 for empty clusters."""
    out = np.zeros((m,) + values.shape[1:], dtype=values.dtype)
    inside = labels >= 0
    np.maximum.at(out, labels[inside], values[inside])
    return out


def _falloff(n: np.ndarray, nmax_of_member: np.ndarray) -> np.ndarray:
    # A cluster with n_max == 0 on an axis (one member, or all members level
    # with the centroid) gets weight 1 there, as the paper's limit.
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(nmax_of_member > 0, 1.0 - n / nmax_of_member, 1.0)
    return np.clip(w, 0.0, 1.0)


def _cluster_falloff(verts, centroids, labels, distance, cols) -> np.ndarray:
    """(n, cols) falloff 1 - d / max d in each vertex's own cluster, d = distance(v - c) (m, cols)."""
    verts = _as_points(verts, "vertices")
    centroids = _as_points(centroids, "feature points")
    labels = np.asarray(labels)
    w = np.zeros((len(verts), cols))
    inside = labels >= 0
    n = distance(verts[inside] - centroids[labels[inside]])
    nmax = _cluster_max(n, labels[inside], len(centroids))
    w[inside] = _falloff(n, nmax[labels[inside]])
    return w


def paper_axis_weights(verts, centroids, labels) -> np.ndarray:
    """(n, 3) weight of each vertex in its own cluster, per axis (paper eq. 2/11)."""
    return _cluster_falloff(verts, centroids, labels, np.abs, 3)


def linear_weights(verts, centroids, labels) -> np.ndarray:
    """(n, 1) isotropic weight 1 - |v - c| / max |v - c| in the vertex's cluster."""
    return _cluster_falloff(verts, centroids, labels, lambda d: np.linalg.norm(d, axis=1)[:, None], 1)


@dataclass
class ClusterWeights:
    """Result of clustering: labels and each vertex's weight in its own cluster.

    weights has one column per axis (PAPER_AXIS, 3) or one column (LINEAR, SMOOTH, SHEPARD).
    centroid_index: the vertex each feature point snapped to (weight 1 there).
    full: SMOOTH and SHEPARD only, the (n, m) weight of every vertex for every
    marker (a vertex has weight from several markers); labels is then the marker
    of largest weight (-1 where no marker has any) and weights that largest weight.
    field: SMOOTH only, the surface_weights.MarkerField the weights were made from.
    """

    labels: np.ndarray
    weights: np.ndarray
    centroid_index: np.ndarray
    falloff: str
    full: np.ndarray | None = None
    method: str = "EUCLIDEAN"
    field: object = None

    def group_values(self, j: int, c: int) -> np.ndarray:
        """Dense weights of cluster j, column c (zeros outside the cluster; SMOOTH: marker j's weights)."""
        if self.full is not None:
            return self.full[:, j].copy()
        return np.where(self.labels == j, self.weights[:, c], 0.0)

    def dense(self) -> np.ndarray:
        """(n, m, 3) weight of every vertex for every marker and axis."""
        if self.full is not None:
            return np.repeat(self.full[:, :, None], 3, axis=2)
        n, m = len(self.labels), len(self.centroid_index)
        out = np.zeros((n, m, 3))
        inside = np.flatnonzero(self.labels >= 0)
        w = self.weights if self.weights.shape[1] == 3 else np.repeat(self.weights, 3, axis=1)
        out[inside, self.labels[inside]] = w[inside]
        return out


def geodesic_linear_weights(dist, labels) -> np.ndarray:
    """(n, 1) weight 1 - d / max d in the vertex's cluster, d the distance over the surface."""
    labels = np.asarray(labels)
    w = np.zeros((len(labels), 1))
    inside = labels >= 0
    m = int(labels.max()) + 1 if inside.any() else 0
    d = np.asarray(dist, dtype=np.float64)[inside][:, None]
    nmax = _cluster_max(d, labels[inside], m)
    w[inside] = _falloff(d, nmax[labels[inside]])
    return w


def _need_connectivity(what, edges, tris):
    if edges is None and tris is None:
        raise FaceLBSError(f"{what} needs the mesh connectivity (edges or triangles); none was given")


def build_clusters(
    verts, feature_points, falloff="PAPER_AXIS", method="EUCLIDEAN", mask=None, edges=None, tris=None
) -> ClusterWeights:
    """Snap feature points to their nearest vertices, cluster, and weight.

    The centroids are mesh vertices, so the paper's "the centroid itself gets
    weight 1" holds exactly and the feature point stays readable from the
    groups (the vertex of weight 1).

    edges (e, 2) / tris (t, 3): the mesh connectivity (vertex indices), needed
    by method GEODESIC and falloffs SMOOTH and SHEPARD. Distances over the
    surface never leave ``mask``. SMOOTH or SHEPARD with EUCLIDEAN use
    straight-line distance, still zero on parts not connected to the marker.
    """
    if falloff not in FALLOFFS:
        raise FaceLBSError(f"unknown falloff {falloff!r}; expected one of {', '.join(FALLOFFS)}")
    if method not in METHODS:
        raise FaceLBSError(f"unknown clustering method {method!r}; expected one of {', '.join(METHODS)}")
    verts = _as_points(verts, "vertices")
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (len(verts),):
            raise FaceLBSError(f"mask has shape {mask.shape}, expected ({len(verts)},) for the mesh's vertices")
    cidx = nearest_vertices(verts, feature_points, mask)
    centroids = verts[cidx]
    m = len(cidx)
    surface = falloff in SURFACE_FALLOFFS
    if surface or method == "GEODESIC":
        _need_connectivity(f"the {falloff} falloff" if surface else f"{method} clustering", edges, tris)
        from . import surface_weights as sw

        graph = sw.mesh_graph(verts, edges, tris, mask)
    if surface:
        dist, radius = sw.marker_distances(verts, graph, cidx, method=method)
        field = None
        if falloff == "SMOOTH":  # distances run over the triangles' diagonals too; the diffusion over the edges
            shading = sw.mesh_graph(verts, edges, None if edges is not None else tris, mask)
            field = sw.MarkerField(shading, cidx, dist, radius)
        full = sw.diffused_weights(field) if field is not None else sw.smooth_weights(dist, radius, cidx)
        best = np.argmax(full, axis=1)
        top = full[np.arange(len(verts)), best]
        labels = np.where(top > 0, best, -1).astype(np.int64)
        labels[cidx] = np.arange(m)
        top = full[np.arange(len(verts)), np.maximum(labels, 0)] * (labels >= 0)
        return ClusterWeights(labels=labels, weights=top[:, None], centroid_index=cidx, falloff=falloff, full=full,
                              method=method, field=field)  # fmt: skip
    if method == "GEODESIC":
        dist, labels = sw.nearest_source(graph, cidx)
        if mask is not None:
            labels[~mask] = -1
    else:
        labels = fp_nn_labels(verts, centroids, mask)
    # Two feature points on one vertex: the second would own no vertex at all.
    labels[cidx] = np.arange(m)
    if falloff == "PAPER_AXIS":
        w = paper_axis_weights(verts, centroids, labels)
    elif method == "GEODESIC":
        d = np.where(labels >= 0, dist, 0.0)
        d[cidx] = 0.0
        w = geodesic_linear_weights(d, labels)
    else:
        w = linear_weights(verts, centroids, labels)
    return ClusterWeights(labels=labels, weights=w, centroid_index=cidx, falloff=falloff, method=method)
